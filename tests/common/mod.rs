//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The real data beside the checkout (`../shared/data`), or `$RELOCD_SHARED_DATA`. Absent on a
/// user's machine: callers then print a visible skip notice and return.
pub fn shared_data() -> Option<PathBuf> {
    let dir = std::env::var_os("RELOCD_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    dir.is_dir().then_some(dir)
}

/// Prints the notice for a test that cannot run without `../shared/data`. It writes to the
/// process's stderr directly, past the test harness's output capture, so the notice shows in a
/// plain `cargo test` run.
pub fn skip_without_shared(what: &str) {
    use std::io::Write;
    // One write of the whole line, so parallel tests do not interleave inside it.
    let line = format!(
        "SKIPPED: {what} needs ../shared/data (real EuRoC/VPR data), which is not beside this checkout\n"
    );
    let _ = std::io::stderr().lock().write_all(line.as_bytes());
}

/// The project's virtualenv Python (made by setup.sh), which carries pymavlink, onnx and numpy.
pub fn venv_python() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python")
}

/// A free local UDP/TCP port (bound then released; good enough on a test machine).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap_or(0)
}

/// A binary that cargo builds beside the test executables (examples live in `examples/`).
pub fn example_bin(name: &str) -> PathBuf {
    let mut dir = std::env::current_exe().unwrap_or_default();
    dir.pop();
    if dir.ends_with("deps") {
        dir.pop();
    }
    let bin = dir.join("examples").join(name);
    assert!(
        bin.is_file(),
        "{} is missing: plain `cargo test --release` builds the examples; with --test, run `cargo build --release --examples` first",
        bin.display()
    );
    bin
}
