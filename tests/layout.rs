//! The layering of `docs/architecture.md`: the daemon and its stages import none of the tooling
//! (SITL, evaluation, benchmarks, datasets, the command line). Doc links are not imports.

use std::path::{Path, PathBuf};

/// The daemon and the stages it runs, with what they may never import.
const FLIGHT_CODE: &[&str] = &[
    "params",
    "ipc.rs",
    "install.rs",
    "trajectory.rs",
    "util",
    "place",
    "geometry",
    "pose_graph",
    "fc_link",
    "map_store",
    "daemon",
    "ros2",
    "record",
];
const TOOLING: &[&str] = &["sitl", "eval", "bench", "dataset", "cli"];

fn rust_files(path: &Path, out: &mut Vec<PathBuf>) {
    if path.is_dir() {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        entries.sort();
        for p in entries {
            rust_files(&p, out);
        }
    } else if path.extension().is_some_and(|x| x == "rs") {
        out.push(path.to_path_buf());
    }
}

#[test]
fn flight_code_imports_no_tooling() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    for m in FLIGHT_CODE {
        rust_files(&src.join(m), &mut files);
    }
    assert!(files.len() > 30, "only {} files found", files.len());
    let mut offences = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        for (n, line) in text.lines().enumerate() {
            let code = line.trim_start();
            if code.starts_with("//") {
                continue;
            }
            for t in TOOLING {
                if code.contains(&format!("crate::{t}::")) || code.contains(&format!("crate::{t};"))
                {
                    offences.push(format!("{}:{}: {}", f.display(), n + 1, line.trim()));
                }
            }
        }
    }
    assert!(
        offences.is_empty(),
        "flight code imports tooling:\n{}",
        offences.join("\n")
    );
}
