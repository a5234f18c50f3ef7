//! The real daemon binary and its real peers: `relocd run` with its own state folder, the
//! pymavlink flight-controller stand-in (`sitl/fc_standin.py`), and a VIO publisher in the
//! test's process over iceoryx2.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use relocd_core::ipc::{self, VioSample};
use serde_json::Value;

pub struct Daemon {
    pub child: Child,
}

impl Daemon {
    /// Starts `relocd run` and waits until its input services are open; its state folder is
    /// `state` beside the params file.
    pub fn start(params: &Path) -> Daemon {
        Self::start_with(params, &[])
    }

    /// As [`Daemon::start`], with more `relocd run` arguments.
    pub fn start_with(params: &Path, extra: &[&str]) -> Daemon {
        let state = params.with_file_name("state");
        let mut child = Command::new(env!("CARGO_BIN_EXE_relocd"))
            .args(["run", "--params", params.to_str().expect("path")])
            .arg("--state-dir")
            .arg(&state)
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start relocd");
        let stderr = child.stderr.take().expect("stderr");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("[relocd] {line}");
                if line.contains("relocd running") {
                    let _ = tx.send(());
                }
            }
        });
        rx.recv_timeout(Duration::from_secs(20))
            .expect("relocd did not start");
        Daemon { child }
    }

    /// SIGTERM, then the JSON summary the daemon prints on exit.
    pub fn stop(self) -> Value {
        let pid = self.child.id().to_string();
        assert!(
            Command::new("kill")
                .args(["-TERM", &pid])
                .status()
                .expect("kill")
                .success()
        );
        let out = self.child.wait_with_output().expect("relocd exit");
        assert!(out.status.success(), "relocd exited with {}", out.status);
        let stdout = String::from_utf8_lossy(&out.stdout);
        serde_json::from_str(stdout.lines().last().expect("summary line")).expect("summary JSON")
    }

    pub fn stop_after(self, d: Duration) -> Value {
        std::thread::sleep(d);
        self.stop()
    }

    pub fn is_running(&mut self) -> bool {
        self.child.try_wait().ok().flatten().is_none()
    }
}

pub struct Standin {
    pub child: Child,
    pub lines: mpsc::Receiver<String>,
}

impl Standin {
    /// Starts the stand-in and waits until its end of the link is open.
    pub fn start(url: &str, duration_s: f64, actions: &str) -> Standin {
        Self::start_with(url, duration_s, actions, &[])
    }

    /// As [`Standin::start`], with more stand-in arguments (`--sign KEY`).
    pub fn start_with(url: &str, duration_s: f64, actions: &str, extra: &[&str]) -> Standin {
        let mut child = Command::new(super::venv_python())
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/sitl/fc_standin.py"))
            .args([url, &duration_s.to_string(), actions])
            .args(extra)
            .stdout(Stdio::piped())
            .spawn()
            .expect("start the pymavlink stand-in (run ./setup.sh first)");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let ready = lines
            .recv_timeout(Duration::from_secs(20))
            .expect("stand-in did not start");
        assert!(ready.contains("READY"), "unexpected first line {ready}");
        Standin { child, lines }
    }

    pub fn messages(mut self) -> Vec<Value> {
        let _ = self.child.wait();
        self.lines
            .iter()
            .filter_map(|l| serde_json::from_str(&l).ok())
            .collect()
    }
}

pub fn of_type<'a>(msgs: &'a [Value], t: &str) -> Vec<&'a Value> {
    msgs.iter().filter(|m| m["msg"] == t).collect()
}

/// For each pose received after `after_s`: its `time_usec` minus relocd's own clock at its
/// arrival, in ns. relocd's clock is read off its TIMESYNC requests (`ts1` is that clock when
/// sent): their `ts1` minus the stand-in's monotonic arrival time is the clocks' offset (the
/// smallest, the one with the least delay). Poses are stamped in that clock, as PX4's and
/// ArduPilot's receivers expect.
pub fn own_clock_error_ns(msgs: &[Value], poses: &[&Value], after_s: f64) -> Vec<f64> {
    let offset = msgs
        .iter()
        .filter(|m| m["msg"] == "TIMESYNC" && m["tc1"] == 0 && m["src"][1] == 197)
        .filter_map(|m| Some(m["ts1"].as_f64()? - m["mono_ns"].as_f64()?))
        .reduce(f64::max);
    let Some(offset) = offset else {
        return Vec::new();
    };
    poses
        .iter()
        .filter(|m| m["t"].as_f64().unwrap_or(0.0) > after_s)
        .map(|m| {
            let usec = m["usec"]
                .as_f64()
                .or(m["time_usec"].as_f64())
                .unwrap_or(0.0);
            usec * 1e3 - (m["mono_ns"].as_f64().unwrap_or(0.0) + offset)
        })
        .collect()
}

pub fn write_params(dir: &Path, service: &str, connection: &str, extra: &str) -> PathBuf {
    let path = dir.join("params.yaml");
    let yaml = format!(
        "ipc:\n  vio_service: \"{service}/vio\"\n  keyframe_service: \"{service}/kf\"\nmavlink:\n  connection: \"{connection}\"\n{extra}"
    );
    std::fs::write(&path, yaml).expect("write params");
    path
}

/// A test's temporary folder (kept alive by the caller), a free loopback port, its own
/// iceoryx2 service names, and a params file whose MAVLink connection is `scheme` to that port.
pub fn rig(test: &str, scheme: &str, extra: &str) -> (tempfile::TempDir, u16, String, PathBuf) {
    let dir = tempfile::tempdir().expect("tmp");
    let port = super::free_port();
    let service = service_name(test);
    let params = write_params(
        dir.path(),
        &service,
        &format!("{scheme}:127.0.0.1:{port}"),
        extra,
    );
    (dir, port, service, params)
}

pub fn sample(i: u64, session: u32, position: [f64; 3]) -> VioSample {
    VioSample {
        timestamp_ns: 1_000_000_000 + i * 20_000_000,
        session_id: session,
        tracked_features: 120,
        position_world_m: position,
        orientation_world_body_xyzw: [0.0, 0.0, 0.0, 1.0],
        velocity_world_mps: [0.5, 0.0, 0.0],
        pose_covariance_diag: [0.01, 0.02, 0.03, 0.001, 0.002, 0.003],
    }
}

/// Publishes samples at `rate_hz` from this process, as a VIO node would.
/// 6 s of tracking samples at 50 Hz at one place, published from a thread of its own.
pub fn feed_steady(service: &str) -> std::thread::JoinHandle<()> {
    let service = service.to_string();
    std::thread::spawn(move || {
        publish(
            &service,
            (0..300).map(|i| sample(i, 1, [1.0, 2.0, 3.0])),
            50.0,
        )
    })
}

/// Publishes `samples` as a VIO that does not wake the daemon (it polls for them).
pub fn publish(service: &str, samples: impl IntoIterator<Item = VioSample>, rate_hz: f64) {
    publish_with(service, samples, rate_hz, false)
}

/// Publishes `samples`, waking the daemon after each (`ipc::Waker`) where `wake` says so.
pub fn publish_with(
    service: &str,
    samples: impl IntoIterator<Item = VioSample>,
    rate_hz: f64,
    wake: bool,
) {
    let node = ipc::node().expect("node");
    let vio_service = format!("{service}/vio");
    let publisher = ipc::vio_service(&node, &vio_service)
        .expect("service")
        .publisher_builder()
        .create()
        .expect("publisher");
    let waker = wake.then(|| ipc::Waker::new(&node, &vio_service).expect("waker"));
    for s in samples {
        publisher
            .loan_uninit()
            .expect("loan")
            .write_payload(s)
            .send()
            .expect("send");
        if let Some(w) = &waker {
            w.wake();
        }
        std::thread::sleep(Duration::from_secs_f64(1.0 / rate_hz));
    }
}

pub fn service_name(test: &str) -> String {
    format!("relocd/test/{test}/{}", std::process::id())
}

/// The parameters a daemon started on `params` would run with: the file with the overrides
/// file of its state folder layered over it.
pub fn params_after(params: &Path) -> relocd_core::params::Params {
    let overrides = params.with_file_name("state").join("param_overrides.yaml");
    let mut p = relocd_core::params::Params::load(params).expect("params");
    let o = relocd_core::params::overrides::Overrides::load(&overrides).expect("overrides");
    p.apply(&o.entries(), "overrides").expect("apply");
    p
}
