//! The layering of `docs/architecture.md`, where the compiler cannot see it: which crates each
//! layer may link. The compiler already refuses a name from a crate that is not a dependency;
//! this guards the manifests, so that a new dependency cannot quietly bring OpenCV into the
//! core or the tooling into the daemon.

use std::collections::{BTreeSet, HashMap};

use serde_json::Value;

/// The resolved graph of normal (non-dev, non-build) dependencies: package name -> names.
fn normal_dependencies() -> HashMap<String, Vec<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
    let out = std::process::Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--locked", "--offline"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("run cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: Value = serde_json::from_slice(&out.stdout).expect("metadata JSON");
    let name_of: HashMap<&str, &str> = meta["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| {
            (
                p["id"].as_str().expect("id"),
                p["name"].as_str().expect("name"),
            )
        })
        .collect();
    let mut graph = HashMap::new();
    for node in meta["resolve"]["nodes"].as_array().expect("resolve nodes") {
        let deps = node["deps"]
            .as_array()
            .expect("deps")
            .iter()
            .filter(|d| {
                d["dep_kinds"]
                    .as_array()
                    .expect("dep_kinds")
                    .iter()
                    .any(|k| k["kind"].is_null())
            })
            .map(|d| name_of[d["pkg"].as_str().expect("pkg")].to_string())
            .collect();
        graph.insert(name_of[node["id"].as_str().expect("id")].to_string(), deps);
    }
    graph
}

/// Every package `root` links, itself excluded.
fn closure(graph: &HashMap<String, Vec<String>>, root: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut todo = graph[root].clone();
    while let Some(p) = todo.pop() {
        if seen.insert(p.clone()) {
            todo.extend(graph[&p].iter().cloned());
        }
    }
    seen
}

#[test]
fn each_layer_links_only_what_it_may() {
    let graph = normal_dependencies();
    let heavy = ["opencv", "ort", "rusqlite", "rustdds"];
    for (layer, forbidden) in [
        ("relocd-core", &["relocd-flight", "relocd-tools"][..]),
        ("relocd-fuzz", &["relocd-flight", "relocd-tools"][..]),
        ("relocd-flight", &["relocd-tools"][..]),
    ] {
        let linked = closure(&graph, layer);
        for f in forbidden {
            assert!(!linked.contains(*f), "{layer} links {f}");
        }
        if layer != "relocd-flight" {
            for h in heavy {
                assert!(!linked.contains(h), "{layer} links {h}: {linked:?}");
            }
        }
    }
    // The check sees the graph: the daemon does link what the core must not.
    let flight = closure(&graph, "relocd-flight");
    assert!(heavy.iter().all(|h| flight.contains(*h)), "{flight:?}");
}
