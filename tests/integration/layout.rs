//! The layering of `docs/architecture.md`, where the compiler cannot see it: which crates each
//! layer may link. The compiler already refuses a name from a crate that is not a dependency;
//! this guards the manifests, so that a new dependency cannot quietly bring OpenCV into the
//! core or the tooling into the daemon.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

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
        // PX4's EKF2 is the SITL's autopilot model: tooling, never the daemon.
        ("relocd-flight", &["relocd-tools", "ekf2"][..]),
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
    assert!(closure(&graph, "relocd-tools").contains("ekf2"));
}

/// The workspace's source crates: (crate name as written in paths, its `src` folder).
const SOURCE_CRATES: &[(&str, &str)] = &[
    ("relocd_core", "crates/relocd-core/src"),
    ("relocd_flight", "crates/relocd-flight/src"),
    ("relocd_tools", "crates/relocd-tools/src"),
    ("relocd", "src"),
];

type ModPath = Vec<String>;

/// Every `.rs` file under `dir` with its module path (`[crate, a, b]` for `a/b.rs` or
/// `a/b/mod.rs`), and whether it is a module's root file (`mod.rs`, `lib.rs`, `main.rs`).
fn module_files(krate: &str, src: &Path, dir: &Path, out: &mut Vec<(ModPath, PathBuf, bool)>) {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            module_files(krate, src, &p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            let rel = p.strip_prefix(src).expect("under src").with_extension("");
            let mut path: ModPath = vec![krate.to_string()];
            path.extend(rel.iter().map(|c| c.to_string_lossy().into_owned()));
            let root = matches!(
                path.last().map(String::as_str),
                Some("mod" | "lib" | "main")
            );
            if root {
                path.pop();
            }
            out.push((path, p, root));
        }
    }
}

/// The file's code without comments, strings' contents and its `#[cfg(test)]` module.
fn code_of(text: &str) -> String {
    let text = text.split("#[cfg(test)]").next().unwrap_or("");
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        let mut in_str = false;
        let mut chars = line.chars().peekable();
        while let Some(c) = chars.next() {
            if !in_str && c == '/' && chars.peek() == Some(&'/') {
                break;
            }
            if c == '"' {
                in_str = !in_str;
                out.push(c);
            } else if !in_str {
                out.push(c);
            }
        }
        out.push('\n');
    }
    out
}

/// Every path the code names: `a::b::c` sequences, with `use` groups (`a::{b, c::d}`) expanded.
fn paths_in(code: &str) -> Vec<Vec<String>> {
    let tokens: Vec<String> = {
        let mut t = Vec::new();
        let mut cur = String::new();
        let mut chars = code.chars().peekable();
        while let Some(c) = chars.next() {
            if c.is_alphanumeric() || c == '_' {
                cur.push(c);
                continue;
            }
            if !cur.is_empty() {
                t.push(std::mem::take(&mut cur));
            }
            if c == ':' && chars.peek() == Some(&':') {
                chars.next();
                t.push("::".to_string());
            } else if "{},;*".contains(c) {
                t.push(c.to_string());
            } else if !c.is_whitespace() {
                t.push(" ".to_string());
            }
        }
        t
    };
    // A path from token `i` under `prefix`; returns the next index.
    fn walk(t: &[String], mut i: usize, prefix: Vec<String>, out: &mut Vec<Vec<String>>) -> usize {
        let mut path = prefix;
        loop {
            match t.get(i).map(String::as_str) {
                Some("{") => {
                    i += 1;
                    loop {
                        match t.get(i).map(String::as_str) {
                            Some("}") => return i + 1,
                            Some(",") => i += 1,
                            None => return i,
                            _ => i = walk(t, i, path.clone(), out),
                        }
                    }
                }
                Some(w) if w.chars().all(|c| c.is_alphanumeric() || c == '_') => {
                    path.push(w.to_string());
                    i += 1;
                    if t.get(i).map(String::as_str) == Some("::") {
                        i += 1;
                        continue;
                    }
                    out.push(path);
                    return i;
                }
                _ => {
                    out.push(path);
                    return i;
                }
            }
        }
    }
    let mut out = Vec::new();
    let mut i = 0;
    while i < tokens.len() {
        let starts_path = tokens[i].chars().all(|c| c.is_alphanumeric() || c == '_')
            && tokens.get(i + 1).map(String::as_str) == Some("::")
            && (i == 0 || tokens[i - 1] != "::");
        if starts_path {
            i = walk(&tokens, i, Vec::new(), &mut out);
        } else {
            i += 1;
        }
    }
    out
}

#[test]
fn no_source_file_imports_a_file_that_imports_it_back() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    for (krate, src) in SOURCE_CRATES {
        module_files(krate, &root.join(src), &root.join(src), &mut files);
    }
    assert!(files.len() > 90, "only {} files found", files.len());
    let index: HashMap<&ModPath, usize> =
        files.iter().enumerate().map(|(i, f)| (&f.0, i)).collect();
    // The file that holds the longest module prefix of `path`.
    let resolve = |path: &[String]| {
        (1..=path.len())
            .rev()
            .find_map(|n| index.get(&path[..n].to_vec()).copied())
    };
    // Edges between files. A module's root file declares its children; what it names of them
    // is structure, not an import, so only edges from children and across modules count.
    let mut edges: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); files.len()];
    for (i, (module, file, is_root)) in files.iter().enumerate() {
        let code = code_of(&std::fs::read_to_string(file).expect("source file"));
        for p in paths_in(&code) {
            let (head, rest) = p.split_first().expect("non-empty");
            let mut base: ModPath = match head.as_str() {
                "crate" => vec![module[0].clone()],
                "self" => module.clone(),
                "super" => module[..module.len() - 1].to_vec(),
                h if SOURCE_CRATES.iter().any(|(k, _)| *k == h) => vec![h.to_string()],
                // A child module named from its parent's root file (`child::Item`).
                h if *is_root => [module.clone(), vec![h.to_string()]].concat(),
                _ => continue,
            };
            let mut rest = rest;
            while rest.first().is_some_and(|s| s == "super") {
                base.pop();
                rest = &rest[1..];
            }
            base.extend(rest.iter().cloned());
            let Some(j) = resolve(&base) else { continue };
            let structural = *is_root && files[j].0.starts_with(module);
            if j != i && !structural {
                edges[i].insert(j);
            }
        }
    }
    // A cycle: a file reached again from itself.
    let mut cycles = Vec::new();
    for start in 0..files.len() {
        let mut seen = BTreeSet::new();
        let mut todo: Vec<(usize, Vec<usize>)> = vec![(start, vec![start])];
        while let Some((at, trail)) = todo.pop() {
            for &next in &edges[at] {
                if next == start {
                    let names: Vec<String> = trail
                        .iter()
                        .map(|&k| files[k].1.display().to_string())
                        .collect();
                    cycles.push(names.join(" -> "));
                } else if seen.insert(next) {
                    todo.push((next, [trail.clone(), vec![next]].concat()));
                }
            }
        }
    }
    let edge_count: usize = edges.iter().map(BTreeSet::len).sum();
    assert!(
        edge_count > 200,
        "only {edge_count} imports found: the parser misses paths"
    );
    assert!(cycles.is_empty(), "import cycles:\n{}", cycles.join("\n"));
}
