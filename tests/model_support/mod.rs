//! Running the Python model tooling from the integration tests.
// Each test binary uses a subset of these helpers.
#![allow(dead_code)]

use std::path::PathBuf;

/// The project's Python (made by setup.sh), which carries the model tooling.
pub fn venv_python() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python")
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
