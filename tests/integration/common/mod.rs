//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod link_rig;

use std::path::{Path, PathBuf};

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

/// Whether this process may run a thread under SCHED_FIFO (root, CAP_SYS_NICE or an
/// RLIMIT_RTPRIO), tried on a thread of its own; otherwise prints a visible skip notice for
/// `what`, as [`skip_without_shared`] does.
pub fn fifo_allowed(what: &str) -> bool {
    use std::io::Write;
    let allowed = std::thread::spawn(|| relocd_core::util::process::set_pose_priority(1, "probe"))
        .join()
        .is_ok_and(|r| r.is_ok());
    if !allowed {
        let line = format!(
            "SKIPPED: {what} needs SCHED_FIFO (root or CAP_SYS_NICE), which this process may not use\n"
        );
        let _ = std::io::stderr().lock().write_all(line.as_bytes());
    }
    allowed
}

/// Each thread of process `pid` as (name, Linux scheduling policy, real-time priority), read
/// from `/proc/PID/task/*/comm` and fields 41 and 40 of its `stat`.
pub fn thread_policies(pid: u32) -> Vec<(String, u32, u32)> {
    let mut out = Vec::new();
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).expect("/proc task list");
    for task in tasks.map_while(Result::ok) {
        let (Ok(name), Ok(stat)) = (
            std::fs::read_to_string(task.path().join("comm")),
            std::fs::read_to_string(task.path().join("stat")),
        ) else {
            continue; // the thread ended meanwhile
        };
        // Fields after the parenthesised name: the 3rd field of the line is the first here.
        let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let field = |n: usize| {
            fields
                .get(n - 3)
                .and_then(|f| f.parse().ok())
                .expect("stat")
        };
        out.push((name.trim().to_string(), field(41), field(40)));
    }
    out
}

/// Cores of this machine that tests may keep busy at once, in tenths: [`cpu`] hands them out,
/// so that replays, renders and model runs do not oversubscribe the cores while the tests that
/// mostly wait (links, timeouts, the service manager) run beside them on more test threads
/// (`.cargo/config.toml` sets `RUST_TEST_THREADS`).
struct CpuSlots {
    state: std::sync::Mutex<CpuState>,
    freed: std::sync::Condvar,
}

struct CpuState {
    busy_tenths: u32,
    /// Requests not yet granted, oldest first: (ticket, tenths).
    waiting: Vec<(u64, u32)>,
    next_ticket: u64,
}

static CPU_SLOTS: CpuSlots = CpuSlots {
    state: std::sync::Mutex::new(CpuState {
        busy_tenths: 0,
        waiting: Vec::new(),
        next_ticket: 0,
    }),
    freed: std::sync::Condvar::new(),
};

fn capacity_tenths() -> u32 {
    10 * std::thread::available_parallelism().map_or(2, |n| n.get() as u32)
}

/// Cores held by a test until it is dropped (also when the test panics). On drop it writes how
/// long it waited for them and held them to the harness's stderr (past the output capture), so
/// that a CI log shows which test a slow run spent its time in.
pub struct CpuGuard {
    tenths: u32,
    asked: std::time::Instant,
    granted: std::time::Instant,
}

impl Drop for CpuGuard {
    fn drop(&mut self) {
        {
            let mut s = CPU_SLOTS.state.lock().unwrap_or_else(|p| p.into_inner());
            s.busy_tenths -= self.tenths;
        }
        CPU_SLOTS.freed.notify_all();
        let line = format!(
            "cpu: {}: {:.1} cores held {:.0} s after waiting {:.0} s\n",
            std::thread::current().name().unwrap_or("?"),
            f64::from(self.tenths) / 10.0,
            self.granted.elapsed().as_secs_f64(),
            (self.granted - self.asked).as_secs_f64()
        );
        let _ = std::io::Write::write_all(&mut std::io::stderr(), line.as_bytes());
    }
}

/// Waits until `cores` of the machine's cores are free and holds them: a test that keeps about
/// that many cores busy (its own work and the processes it starts: user + system CPU time over
/// wall time, from `/usr/bin/time` on the test alone, its renders not cached) takes them first.
/// A test on the wall clock asks for more, room for its bursts. More than the machine has is
/// taken as all of it.
///
/// The oldest request that fits goes first, so a long run that asked early is not passed over
/// again and again by the smaller ones behind it. A request that does not fit yet holds nobody
/// back: it goes when enough is free, at the latest as the run drains.
pub fn cpu(cores: f64) -> CpuGuard {
    let asked = std::time::Instant::now();
    let want = ((cores * 10.0).round() as u32).clamp(1, capacity_tenths());
    let mut s = CPU_SLOTS.state.lock().unwrap_or_else(|p| p.into_inner());
    let ticket = s.next_ticket;
    s.next_ticket += 1;
    s.waiting.push((ticket, want));
    loop {
        let free = capacity_tenths() - s.busy_tenths;
        let first_fit = s.waiting.iter().find(|&&(_, w)| w <= free).map(|&(t, _)| t);
        if first_fit == Some(ticket) {
            break;
        }
        s = CPU_SLOTS.freed.wait(s).unwrap_or_else(|p| p.into_inner());
    }
    s.waiting.retain(|&(t, _)| t != ticket);
    s.busy_tenths += want;
    drop(s);
    // The next oldest request may fit in what is left.
    CPU_SLOTS.freed.notify_all();
    CpuGuard {
        tenths: want,
        asked,
        granted: std::time::Instant::now(),
    }
}

/// `relocd sitl MISSION --json --out OUT` (plus `extra`) from the checkout; its JSON report.
pub fn sitl_report(mission: &str, out: &Path, extra: &[&str]) -> serde_json::Value {
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_relocd"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["sitl", mission, "--json"])
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .expect("run relocd sitl");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    if !output.status.success() {
        // The error (stderr's last lines) first: a CI log may show only the start of a failure.
        let lines: Vec<&str> = stderr.lines().collect();
        let error = lines[lines.len().saturating_sub(5)..].join("\n");
        panic!(
            "relocd sitl {mission} {extra:?} failed ({}): {error}\n--- stdout\n{stdout}\n--- stderr\n{stderr}",
            output.status
        );
    }
    let (summary, json) = stdout
        .trim_end()
        .rsplit_once('\n')
        .expect("a summary and a JSON line");
    // The summary only (the progress went to stderr, the report is in OUT/report.json), so
    // that a failing assertion's message is near the top of the test's output.
    eprintln!("{summary}");
    serde_json::from_str(json).expect("JSON report")
}

/// The default mission replayed once per test process, deterministically over iceoryx2, and
/// its output folder: the tests that compare against it read this one run instead of flying
/// their own. (Its determinism is checked by flying it a second time, in `sitl_e2e.rs`.) The
/// first caller flies it holding its share of [`cpu`], so no caller may hold a [`CpuGuard`].
pub fn default_mission() -> &'static (PathBuf, serde_json::Value) {
    static RUN: std::sync::OnceLock<(PathBuf, serde_json::Value)> = std::sync::OnceLock::new();
    RUN.get_or_init(|| {
        let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
        // Folders of earlier test processes that have ended.
        for e in std::fs::read_dir(&tmp).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(pid) = name.strip_prefix("default-mission-")
                && !Path::new("/proc").join(pid).exists()
            {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
        let out = tmp.join(format!("default-mission-{}", std::process::id()));
        let _cpu = cpu(0.7);
        let report = sitl_report("missions/default.yaml", &out, &[]);
        (out, report)
    })
}
