//! Running the Python model tooling from the integration tests.
// Each test binary uses a subset of these helpers.
#![allow(dead_code)]

use std::path::PathBuf;

/// The project's Python (made by setup.sh), which carries the model tooling.
pub fn venv_python() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python")
}

/// Runs a check script of the model tooling (`model/SCRIPT ARGS...`) and asserts it succeeded
/// and printed `checks` lines ending in " ok"; returns its output.
pub fn run_checks(script: &str, args: &[&str], checks: usize) -> String {
    let out = std::process::Command::new(venv_python())
        .arg(
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("model")
                .join(script),
        )
        .args(args)
        .output()
        .expect("run .venv/bin/python (run ./setup.sh first)");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{text}");
    assert!(out.status.success(), "model/{script} failed:\n{text}");
    assert_eq!(
        text.matches(" ok\n").count(),
        checks,
        "expected {checks} passing checks from model/{script}:\n{text}"
    );
    text
}

/// Builds the given networks (`model/build.py --kind`) into a fresh temporary folder.
pub fn build_models(kinds: &[&str]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("temporary folder");
    let mut cmd = std::process::Command::new(venv_python());
    cmd.arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("model/build.py"))
        .arg("--out")
        .arg(dir.path());
    for k in kinds {
        cmd.arg("--kind").arg(k);
    }
    let out = cmd
        .output()
        .expect("run .venv/bin/python (run ./setup.sh first)");
    assert!(
        out.status.success(),
        "model/build.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}
