//! The real daemon under a service manager's notification socket (what systemd does with
//! `Type=notify` and `WatchdogSec=`): READY=1 once started, WATCHDOG=1 while the VIO path
//! runs, none while it is stuck in a write that does not return (a FIFO in place of the
//! `reset_counter` file stands for a dying SD card), pings again once it returns, and STOPPING=1
//! with a clean exit on SIGTERM.

use crate::common;

use std::io::Read;
use std::os::unix::net::UnixDatagram;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::link_rig::{publish, rig, sample};

/// What the manager heard, each with its arrival time since `t0` (a thread of its own).
type Heard = std::sync::Arc<std::sync::Mutex<Vec<(f64, String)>>>;

fn listen(socket: UnixDatagram, t0: Instant) -> Heard {
    let heard: Heard = Default::default();
    let out = heard.clone();
    std::thread::spawn(move || {
        let mut buf = [0u8; 512];
        while let Ok(n) = socket.recv(&mut buf) {
            let m = String::from_utf8_lossy(&buf[..n]).into_owned();
            out.lock().unwrap().push((t0.elapsed().as_secs_f64(), m));
        }
    });
    heard
}

fn now_s(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64()
}

fn pings_between(heard: &Heard, from_s: f64, to_s: f64) -> usize {
    heard
        .lock()
        .unwrap()
        .iter()
        .filter(|(t, m)| *t >= from_s && *t < to_s && m == "WATCHDOG=1")
        .count()
}

#[test]
fn the_watchdog_is_pinged_only_while_the_vio_path_moves() {
    let (dir, _port, service, params) = rig("sd_notify", "udpout", "");
    let notify = dir.path().join("notify.sock");
    let manager = UnixDatagram::bind(&notify).unwrap();
    let state = dir.path().join("state");
    let t0 = Instant::now();
    let mut child = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(["run", "--params", params.to_str().unwrap(), "--state-dir"])
        .arg(&state)
        .env("NOTIFY_SOCKET", &notify)
        // 400 ms: pings every 200 ms.
        .env("WATCHDOG_USEC", "400000")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let heard = listen(manager, t0);
    let wait_for = |what: &str, within: Duration| {
        let until = Instant::now() + within;
        while Instant::now() < until {
            if let Some((t, _)) = heard
                .lock()
                .unwrap()
                .iter()
                .find(|(_, m)| m.starts_with(what))
            {
                return *t;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        panic!("no {what} within {within:?}: {:?}", heard.lock().unwrap());
    };
    let ready_s = wait_for("READY=1", Duration::from_secs(20));
    // 1.5 s of one VIO session.
    publish(
        &service,
        (0..75).map(|i| sample(i, 1, [1.0, 2.0, 3.0])),
        50.0,
    );
    let healthy = pings_between(&heard, ready_s, now_s(t0));
    assert!(
        healthy >= 5,
        "{healthy} pings in {:.1} s of a running daemon",
        now_s(t0) - ready_s
    );

    // The next reset_counter step (a new VIO session) writes its temporary file: a FIFO with no
    // reader makes that write wait, with the input thread in it.
    let fifo = state.join("reset_counter.tmp");
    assert!(
        Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    publish(
        &service,
        (75..80).map(|i| sample(i, 2, [1.0, 2.0, 3.0])),
        50.0,
    );
    let stuck_from = now_s(t0);
    std::thread::sleep(Duration::from_millis(1500));
    // One ping may already have been on its way when the thread got stuck.
    let while_stuck = pings_between(&heard, stuck_from + 0.25, now_s(t0));
    assert_eq!(
        while_stuck,
        0,
        "pings while the VIO path was stuck: {:?}",
        heard.lock().unwrap()
    );
    assert!(child.try_wait().unwrap().is_none(), "relocd ended");

    // The write returns once someone reads the FIFO: pings come back.
    let mut counter = String::new();
    std::fs::File::open(&fifo)
        .unwrap()
        .read_to_string(&mut counter)
        .unwrap();
    assert_eq!(counter.trim(), "1", "the step it was writing");
    let back_from = now_s(t0);
    std::thread::sleep(Duration::from_millis(800));
    assert!(
        pings_between(&heard, back_from, now_s(t0)) >= 2,
        "no pings after the VIO path came back: {:?}",
        heard.lock().unwrap()
    );

    assert!(
        Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status()
            .unwrap()
            .success()
    );
    let status = child.wait().unwrap();
    wait_for("STOPPING=1", Duration::from_secs(1));
    assert!(status.success(), "relocd exited with {status}");
    let mut out = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    let summary: serde_json::Value =
        serde_json::from_str(out.lines().last().expect("summary")).unwrap();
    assert_eq!(summary["input"]["vio_sessions"], 2);
}
