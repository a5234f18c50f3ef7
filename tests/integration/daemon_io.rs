//! The real daemon binary between a VIO publisher in this (separate) process over iceoryx2 and
//! a pymavlink flight-controller stand-in, over UDP, TCP and a serial pty pair.

use crate::common;

use common::link_rig::*;

use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use relocd_core::ipc::{self, KeyframeHeader, VioSample};
use serde_json::Value;

#[test]
fn udp_vision_position_estimate_frames_rate_heartbeat_and_reset_counter() {
    let (_dir, port, service, params) = rig("udp_vpe", "udpout", "");
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 6.0, "[]");
    let daemon = Daemon::start(&params);
    // Session 1 for 2 s, then the VIO re-initialises (session 2) for 2 s, all at 50 Hz. The
    // first publisher does not wake the daemon (it polls), the restarted one does.
    let started = Instant::now();
    publish(
        &service,
        (0..100).map(|i| sample(i, 1, [1.0, 2.0, 3.0])),
        50.0,
    );
    publish_with(
        &service,
        (100..200).map(|i| sample(i, 2, [1.0, 2.0, 3.0])),
        50.0,
        true,
    );
    let publish_s = started.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(1500));
    let summary = daemon.stop();
    let msgs = standin.messages();

    let vpe = of_type(&msgs, "VISION_POSITION_ESTIMATE");
    assert!(!vpe.is_empty(), "no VISION_POSITION_ESTIMATE received");
    for m in &vpe {
        assert_eq!(m["src"], serde_json::json!([1, 197]));
        let (x, y, z) = (
            m["x"].as_f64().unwrap_or(0.0),
            m["y"].as_f64().unwrap_or(0.0),
            m["z"].as_f64().unwrap_or(0.0),
        );
        assert!(
            (x - 2.0).abs() < 1e-6 && (y - 1.0).abs() < 1e-6 && (z + 3.0).abs() < 1e-6,
            "ENU (1,2,3) arrived as ({x},{y},{z})"
        );
        let yaw = m["yaw"].as_f64().unwrap_or(0.0);
        assert!(
            (yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-5,
            "facing east must be yaw 90°, got {yaw}"
        );
        assert!(
            m["roll"].as_f64().unwrap_or(1.0).abs() < 1e-6
                && m["pitch"].as_f64().unwrap_or(1.0).abs() < 1e-6
        );
        // Diagonal covariance, x/y swapped into NED.
        let cov = m["covariance"].as_array().expect("covariance");
        assert!(
            (cov[0].as_f64().unwrap_or(0.0) - 0.02).abs() < 1e-6
                && (cov[6].as_f64().unwrap_or(0.0) - 0.01).abs() < 1e-6
        );
    }
    // time_usec is relocd's own clock (the one its TIMESYNC requests carry), also once the
    // stand-in's answers gave it the autopilot's: the pose left within a few ms of its arrival.
    let own = own_clock_error_ns(&msgs, &vpe, 2.0);
    assert!(!own.is_empty());
    assert!(
        own.iter().all(|d| d.abs() < 30e6),
        "time_usec off relocd's own clock by {own:?} ns"
    );
    // reset_counter: 0 during session 1, 1 after the re-initialisation, and no other steps.
    let resets: Vec<u64> = vpe
        .iter()
        .map(|m| m["reset_counter"].as_u64().unwrap_or(99))
        .collect();
    let first_one = resets
        .iter()
        .position(|&r| r == 1)
        .expect("reset_counter never stepped");
    assert!(
        first_one > 0 && resets[..first_one].iter().all(|&r| r == 0),
        "{resets:?}"
    );
    assert!(
        resets[first_one..].iter().all(|&r| r == 1),
        "spurious step: {resets:?}"
    );
    // 50 Hz in, capped at 30 Hz out: every other sample, about 25 Hz.
    let rate = vpe.len() as f64 / publish_s;
    assert!(
        (18.0..=31.0).contains(&rate),
        "pose rate {rate:.1} Hz over {publish_s:.2} s"
    );

    let hb: Vec<_> = of_type(&msgs, "HEARTBEAT")
        .into_iter()
        .filter(|m| m["src"] == serde_json::json!([1, 197]))
        .collect();
    assert!(hb.len() >= 4, "{} heartbeats in ~6 s", hb.len());
    assert_eq!(hb[0]["type"], 18, "MAV_TYPE_ONBOARD_CONTROLLER");
    assert!(
        hb.iter().any(|m| m["system_status"] == 4),
        "MAV_STATE_ACTIVE while poses flow"
    );
    let texts: Vec<String> = of_type(&msgs, "STATUSTEXT")
        .iter()
        .map(|m| m["text"].as_str().unwrap_or("").to_string())
        .collect();
    assert!(
        texts.iter().any(|t| t.contains("VIO re-initialised")),
        "{texts:?}"
    );

    assert_eq!(summary["input"]["vio_accepted"], 200);
    assert_eq!(summary["input"]["reset_counter"], 1);
    assert_eq!(summary["input"]["vio_sessions"], 2);
    // Each of the second publisher's 100 samples woke the input thread once (none coalesce at
    // 20 ms apart, unless the thread was busy); the first one's never did.
    let wakeups = summary["input"]["wakeups"].as_u64().unwrap_or(0);
    assert!(
        (50..=100).contains(&wakeups),
        "{wakeups} wake-ups: {summary}"
    );
}

/// `ipc.pose_priority`: the VIO input thread, and only it, runs under SCHED_FIFO, and poses
/// still flow through it.
#[test]
fn the_vio_input_thread_alone_runs_under_sched_fifo_at_ipc_pose_priority() {
    if !common::fifo_allowed("the SCHED_FIFO check of `relocd run`") {
        return;
    }
    let (_dir, port, service, params) = rig("pose_priority", "udpout", "");
    let yaml = std::fs::read_to_string(&params).expect("params");
    std::fs::write(
        &params,
        yaml.replacen("ipc:\n", "ipc:\n  pose_priority: 5\n", 1),
    )
    .expect("params");
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 4.0, "[]");
    let daemon = Daemon::start(&params);
    let threads = common::thread_policies(daemon.child.id());
    publish_with(
        &service,
        (0..50).map(|i| sample(i, 1, [1.0, 2.0, 3.0])),
        50.0,
        true,
    );
    std::thread::sleep(Duration::from_millis(500));
    let summary = daemon.stop();
    let fifo: Vec<_> = threads
        .iter()
        .filter(|(_, policy, _)| *policy == libc::SCHED_FIFO as u32)
        .collect();
    assert_eq!(
        fifo,
        [&("vio-input".to_string(), libc::SCHED_FIFO as u32, 5)],
        "{threads:?}"
    );
    assert!(threads.len() > 2, "{threads:?}");
    assert_eq!(summary["input"]["vio_accepted"], 50, "{summary}");
    assert!(
        !of_type(&standin.messages(), "VISION_POSITION_ESTIMATE").is_empty(),
        "no pose reached the flight controller"
    );

    // Without CAP_SYS_NICE (dropped by util-linux's setpriv) and with no RLIMIT_RTPRIO, start-up
    // fails with one error that names the parameter and the fix, rather than running without.
    let refused = Command::new("setpriv")
        .args(["--inh-caps=-sys_nice", "--bounding-set=-sys_nice", "--"])
        .args(["prlimit", "--rtprio=0", "--"])
        .arg(env!("CARGO_BIN_EXE_relocd"))
        .args(["run", "--params"])
        .arg(&params)
        .output()
        .expect("setpriv (util-linux)");
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "{stderr}");
    assert!(
        stderr.contains("ipc.pose_priority 5: Linux refused SCHED_FIFO for the vio-input thread")
            && stderr.contains("CAP_SYS_NICE"),
        "{stderr}"
    );
}

#[test]
fn bad_input_is_dropped_and_counted_and_the_daemon_lives() {
    let (_dir, port, service, params) = rig("bad_input", "udpout", "");
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 4.0, "[]");
    let mut daemon = Daemon::start(&params);
    let good = |i| sample(i, 1, [0.0, 0.0, 1.0]);
    let mut nan = good(2);
    nan.position_world_m[1] = f64::NAN;
    let mut non_unit = good(3);
    non_unit.orientation_world_body_xyzw = [0.0, 0.0, 0.5, 0.5];
    let backwards = good(0); // older than sample 1
    let mut jump = good(4);
    jump.position_world_m = [100.0, 0.0, 1.0]; // 100 m in 60 ms
    let mut inf_velocity = good(5);
    inf_velocity.velocity_world_mps[2] = f64::INFINITY;
    publish(
        &service,
        [
            good(0),
            good(1),
            nan,
            non_unit,
            backwards,
            jump,
            inf_velocity,
            good(6),
            good(7),
        ],
        50.0,
    );

    // A keyframe whose header announces more bytes than it carries.
    let node = ipc::node().expect("node");
    let kf = ipc::keyframe_service(&node, &format!("{service}/kf")).expect("kf service");
    let publisher = kf
        .publisher_builder()
        .initial_max_slice_len(64)
        .create()
        .expect("kf publisher");
    let mut sample = publisher.loan_slice_uninit(64).expect("loan");
    *sample.user_header_mut() = KeyframeHeader {
        timestamp_ns: 1,
        session_id: 1,
        width: 752,
        height: 480,
        stride_bytes: 752,
        pixel_format: ipc::PIXEL_FORMAT_MONO8,
        tracked_features: 100,
        position_world_m: [0.0; 3],
        orientation_world_body_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
    sample.write_from_fn(|_| 0u8).send().expect("send kf");
    // A well-formed 752x480 EuRoC-size stereo keyframe through its own publisher.
    let len = 2 * 752 * 480;
    let publisher = kf
        .publisher_builder()
        .initial_max_slice_len(len)
        .create()
        .expect("kf publisher");
    let mut sample = publisher.loan_slice_uninit(len).expect("loan");
    *sample.user_header_mut() = KeyframeHeader {
        timestamp_ns: 2,
        session_id: 1,
        width: 752,
        height: 480,
        stride_bytes: 752,
        pixel_format: ipc::PIXEL_FORMAT_MONO8,
        tracked_features: 100,
        position_world_m: [0.0; 3],
        orientation_world_body_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
    sample
        .write_from_fn(|i| (i % 251) as u8)
        .send()
        .expect("send kf");
    std::thread::sleep(Duration::from_millis(500));
    assert!(daemon.is_running(), "bad input stopped the daemon");
    let summary = daemon.stop();
    let msgs = standin.messages();

    let dropped = &summary["input"]["dropped"];
    assert_eq!(dropped["non_finite"], 2, "{summary}");
    assert_eq!(dropped["non_unit_quaternion"], 1, "{summary}");
    assert_eq!(dropped["time_backwards"], 1, "{summary}");
    assert_eq!(dropped["absurd_jump"], 1, "{summary}");
    assert_eq!(dropped["image_size"], 1, "{summary}");
    assert_eq!(summary["input"]["vio_accepted"], 4);
    assert_eq!(summary["input"]["keyframes_received"], 2);
    assert_eq!(summary["input"]["keyframes_accepted"], 1);
    // Poses kept flowing after the bad ones, and none of them carried a bad value.
    let vpe = of_type(&msgs, "VISION_POSITION_ESTIMATE");
    assert!(!vpe.is_empty());
    assert!(
        vpe.iter()
            .all(|m| m["y"].as_f64().is_some_and(|y| y.abs() < 1e-9)
                && m["x"].as_f64().is_some_and(|x| x.abs() < 1e-9))
    );
}

#[test]
fn tcp_odometry_with_quality_and_estimator_type_and_reconnect() {
    let (_dir, port, service, params) = rig("tcp_odom", "tcpout", "  pose_message: \"odometry\"\n");
    // The daemon starts before the autopilot listens: it must retry, not give up.
    let daemon = Daemon::start(&params);
    std::thread::sleep(Duration::from_millis(500));
    // Long enough for a retry that the back-off put 1.6 s after a slow Python start.
    let first = Standin::start(&format!("tcpin:127.0.0.1:{port}"), 5.0, "[]");
    // The VIO runs until both autopilots are done: the daemon's re-connection back-off (up to
    // 1.6 s by then) and a slow Python start must not outlast it.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let feeder = {
        let (service, stop) = (service.clone(), stop.clone());
        std::thread::spawn(move || {
            let running = (0..).map_while(|i| {
                (!stop.load(std::sync::atomic::Ordering::Relaxed))
                    .then(|| sample(i, 1, [1.0, 2.0, 3.0]))
            });
            publish(&service, running, 50.0)
        })
    };
    let first_msgs = first.messages();
    // The autopilot goes away and comes back on the same port.
    let second = Standin::start(&format!("tcpin:127.0.0.1:{port}"), 4.0, "[]");
    let second_msgs = second.messages();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    feeder.join().expect("feeder");
    let summary = daemon.stop();

    for msgs in [&first_msgs, &second_msgs] {
        let odom = of_type(msgs, "ODOMETRY");
        assert!(odom.len() > 10, "only {} ODOMETRY messages", odom.len());
        let m = odom[0];
        assert_eq!(m["estimator_type"], 3, "MAV_ESTIMATOR_TYPE_VIO");
        // LOCAL_FRD: z down, heading the VIO's (not north); ArduPilot takes only this one.
        assert_eq!(m["frame_id"], 20, "MAV_FRAME_LOCAL_FRD");
        assert_eq!(m["child_frame_id"], 12, "MAV_FRAME_BODY_FRD");
        assert_eq!(m["quality"], 100);
        let q: Vec<f64> = m["q"]
            .as_array()
            .expect("q")
            .iter()
            .map(|v| v.as_f64().unwrap_or(0.0))
            .collect();
        // Yaw 90° about NED down: q = (cos 45°, 0, 0, sin 45°), w first.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!(
            (q[0] - h).abs() < 1e-5
                && q[1].abs() < 1e-6
                && q[2].abs() < 1e-6
                && (q[3] - h).abs() < 1e-5,
            "{q:?}"
        );
        // 0.5 m/s east is 0.5 m/s forward for a body facing east.
        assert!((m["vx"].as_f64().unwrap_or(0.0) - 0.5).abs() < 1e-6, "{m}");
        assert!((m["x"].as_f64().unwrap_or(0.0) - 2.0).abs() < 1e-6);
    }
    assert!(
        summary["link"]["connects"].as_u64().unwrap_or(0) >= 2,
        "{summary}"
    );
}

/// A socat pty pair; the two ends appear as symlinks `a` and `b`.
fn pty_pair(a: &Path, b: &Path) -> Child {
    let child = Command::new("socat")
        .arg(format!("pty,raw,echo=0,link={}", a.display()))
        .arg(format!("pty,raw,echo=0,link={}", b.display()))
        .spawn()
        .expect("socat (installed by setup.sh)");
    let deadline = Instant::now() + Duration::from_secs(5);
    while !(a.exists() && b.exists()) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    child
}

#[test]
fn serial_pty_pair_carries_poses_and_survives_the_device_vanishing() {
    let dir = tempfile::tempdir().expect("tmp");
    let (a, b) = (dir.path().join("ttyA"), dir.path().join("ttyB"));
    let mut socat = pty_pair(&a, &b);
    let service = service_name("serial");
    let params = write_params(
        dir.path(),
        &service,
        &format!("serial:{}:115200", a.display()),
        "",
    );
    let standin = Standin::start(&format!("serial:{}:115200", b.display()), 3.0, "[]");
    let daemon = Daemon::start(&params);
    // 6 s of samples across the unplug and re-plug below.
    let feeder = feed_steady(&service);
    let first = standin.messages();
    // The serial device vanishes (USB adapter unplugged) and comes back a second later.
    let _ = socat.kill();
    let _ = socat.wait();
    std::thread::sleep(Duration::from_millis(1000));
    let mut socat = pty_pair(&a, &b);
    let standin = Standin::start(&format!("serial:{}:115200", b.display()), 2.0, "[]");
    let second = standin.messages();
    feeder.join().expect("feeder");
    let summary = daemon.stop();
    let _ = socat.kill();
    let _ = socat.wait();
    for (phase, msgs) in [("before", &first), ("after re-plugging", &second)] {
        let vpe = of_type(msgs, "VISION_POSITION_ESTIMATE");
        assert!(
            vpe.len() > 20,
            "only {} poses over the serial link {phase}",
            vpe.len()
        );
        assert!((vpe[0]["x"].as_f64().unwrap_or(0.0) - 2.0).abs() < 1e-6);
    }
    assert!(
        summary["link"]["connects"].as_u64().unwrap_or(0) >= 2,
        "{summary}"
    );
}

#[test]
fn ground_station_parameters_list_read_set_reject_and_persist_apart_from_the_users_file() {
    let (dir, port, _, params) = rig("params", "udpout", "");
    // The user's file: comments, their own mode, reached through a symlink, and a connection
    // that the command line overrides.
    let user_text = format!(
        "# my drone\n{}# tuned by hand\n",
        std::fs::read_to_string(&params)
            .expect("params")
            .replace(&format!("127.0.0.1:{port}"), "127.0.0.1:9")
    );
    let real = dir.path().join("mine.yaml");
    std::fs::write(&real, &user_text).expect("write");
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&real, std::fs::Permissions::from_mode(0o600)).expect("chmod");
    }
    std::fs::remove_file(&params).expect("rm");
    std::os::unix::fs::symlink(&real, &params).expect("symlink");
    let count = relocd_core::params::Params::mav_params().count();
    let actions = r#"[
        {"at_s": 0.3, "do": "param_list"},
        {"at_s": 1.0, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.65},
        {"at_s": 1.5, "do": "param_set", "id": "PR_THRESHOLD", "value": 1.5},
        {"at_s": 2.0, "do": "param_set", "id": "VIO_KID_FEAT", "value": 25, "type": 6},
        {"at_s": 2.2, "do": "param_set", "id": "PG_MAX_ITER", "value": 20, "type": 6},
        {"at_s": 2.3, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.6, "type": 200},
        {"at_s": 2.5, "do": "param_read", "id": "PR_THRESHOLD"}
    ]"#;
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 4.0, actions);
    // The connection comes from the command line this time: it must not be stored anywhere.
    let url = format!("udpout:127.0.0.1:{port}");
    let daemon = Daemon::start_with(&params, &["--mavlink", &url]);
    let summary = daemon.stop_after(Duration::from_millis(3800));
    let msgs = standin.messages();

    let values = of_type(&msgs, "PARAM_VALUE");
    let listed: std::collections::BTreeSet<u64> = values
        .iter()
        .filter(|m| m["param_count"] == count)
        .filter_map(|m| m["param_index"].as_u64())
        .collect();
    assert_eq!(listed.len(), count, "list must give every index 0..{count}");
    let threshold: Vec<f64> = values
        .iter()
        .filter(|m| m["param_id"] == "PR_THRESHOLD")
        .map(|m| m["param_value"].as_f64().unwrap_or(-1.0))
        .collect();
    // list (0.8), accepted set (0.65), rejected set answered with the unchanged 0.65, the set
    // of an unknown param_type answered likewise, read (0.65).
    assert_eq!(threshold.len(), 5, "{threshold:?}");
    assert!((threshold[0] - 0.8).abs() < 1e-6);
    assert!(
        threshold[1..].iter().all(|v| (v - 0.65).abs() < 1e-6),
        "{threshold:?}"
    );
    let texts: Vec<&str> = of_type(&msgs, "STATUSTEXT")
        .iter()
        .filter_map(|m| m["text"].as_str())
        .collect();
    // Long texts arrive in 50-character chunks, in order.
    let joined = texts.concat();
    for expected in [
        "PR_THRESHOLD: 1.5 is outside",
        "PR_THRESHOLD: param_type 200 is no MAV_PARAM_TYPE",
        "PG_MAX_ITER stored; takes effect at restart",
    ] {
        assert!(joined.contains(expected), "{expected:?} not in {texts:?}");
    }
    assert_eq!(summary["link"]["params_set"], 3);
    assert_eq!(summary["link"]["params_rejected"], 2);

    // The user's file is untouched (bytes, mode, symlink); the changes are in the overrides.
    assert_eq!(
        std::fs::read_to_string(&real).ok().as_deref(),
        Some(user_text.as_str())
    );
    assert!(std::fs::symlink_metadata(&params).is_ok_and(|m| m.file_type().is_symlink()));
    let overrides = dir.path().join("state/param_overrides.yaml");
    let text = std::fs::read_to_string(&overrides).expect("overrides file");
    assert!(
        text.contains("threshold: 0.65") && text.contains("kidnap_min_feat: 25"),
        "{text}"
    );
    assert!(
        !text.contains("connection"),
        "only ground-station changes: {text}"
    );
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&real)
            .map(|m| m.permissions().mode() & 0o777)
            .ok();
        assert_eq!(mode, Some(0o600));
    }
    // `params list` says where each value comes from.
    let list = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(["params", "list", "--json", "--file"])
        .arg(&params)
        .arg("--state-dir")
        .arg(dir.path().join("state"))
        .output()
        .expect("params list");
    let rows: Value = serde_json::from_slice(&list.stdout).expect("list JSON");
    assert_eq!(
        rows["place_recognition.threshold"]["source"],
        "ground station"
    );
    assert_eq!(rows["mavlink.connection"]["source"], "file");
    assert_eq!(rows["pose_graph.max_iterations"]["live"], false);
    assert_eq!(rows["vio.max_speed_mps"]["source"], "default");

    // A restarted daemon has the new values.
    let standin = Standin::start(
        &format!("udpin:127.0.0.1:{port}"),
        2.0,
        r#"[{"at_s": 0.3, "do": "param_read", "id": "VIO_KID_FEAT"}]"#,
    );
    let daemon = Daemon::start_with(&params, &["--mavlink", &url]);
    let _ = daemon.stop_after(Duration::from_millis(1800));
    let msgs = standin.messages();
    let read: Vec<_> = of_type(&msgs, "PARAM_VALUE")
        .into_iter()
        .filter(|m| m["param_id"] == "VIO_KID_FEAT")
        .collect();
    assert_eq!(read.len(), 1);
    assert_eq!(read[0]["param_value"], 25.0);
}

#[test]
fn a_publisher_that_crashes_and_restarts_is_received_again() {
    let (_dir, _, service, params) = rig("restart", "udpout", "");
    let daemon = Daemon::start(&params);
    let vio = format!("{service}/vio");
    // The reference publisher dies by SIGKILL halfway (no clean-up of its iceoryx2 resources)...
    let mut first = Command::new(common::example_bin("vio_publisher"))
        .args([&vio, "1000", "100", "1"])
        .spawn()
        .expect("publisher");
    std::thread::sleep(Duration::from_millis(1000));
    first.kill().expect("SIGKILL the publisher");
    let _ = first.wait();
    // ...and comes back as a new process with a new session.
    std::thread::sleep(Duration::from_millis(300));
    let second = Command::new(common::example_bin("vio_publisher"))
        .args([&vio, "100", "100", "2"])
        .status()
        .expect("restarted publisher");
    assert!(second.success());
    let summary = daemon.stop();
    let accepted = summary["input"]["vio_accepted"].as_u64().unwrap_or(0);
    assert_eq!(summary["input"]["vio_sessions"], 2, "{summary}");
    assert!(
        accepted >= 150,
        "only {accepted} samples accepted across the restart: {summary}"
    );
}

fn with_features(mut s: VioSample, features: u32) -> VioSample {
    s.tracked_features = features;
    s
}

/// 1 s tracking, 1 s with the features collapsed (kidnapped after `vio.kidnap_hold_s` = 0.5 s),
/// then the VIO re-initialises (session 2) and tracks again for 1 s; 50 Hz throughout.
fn kidnap_flight() -> Vec<VioSample> {
    (0..150)
        .map(|i| {
            let (session, features) = match i {
                0..50 => (1, 120),
                50..100 => (1, 0),
                _ => (2, 120),
            };
            with_features(sample(i, session, [1.0, 2.0, 3.0]), features)
        })
        .collect()
}

/// Runs the daemon over UDP with `extra` mavlink parameters, publishes `samples` at 50 Hz, lets
/// it run `tail` longer, and returns its exit summary and what the stand-in received.
fn fly_over_udp(
    test: &str,
    extra: &str,
    samples: Vec<VioSample>,
    standin_s: f64,
    tail: Duration,
) -> (Value, Vec<Value>) {
    let (_dir, port, service, params) = rig(test, "udpout", extra);
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), standin_s, "[]");
    let daemon = Daemon::start(&params);
    publish(&service, samples, 50.0);
    std::thread::sleep(tail);
    let summary = daemon.stop();
    (summary, standin.messages())
}

#[test]
fn a_vio_that_restarts_while_tracking_is_counted_as_kidnapped() {
    // #37: through the ROS 2 bridge a kidnap arrives as a re-initialisation (a gap or a jump
    // starts a new session) with the features never collapsing; the summary said
    // "kidnaps": 0 after three of them.
    let flight: Vec<VioSample> = (0..150)
        .map(|i| sample(i, 1 + (i / 50) as u32, [1.0, 2.0, 3.0]))
        .collect();
    let (summary, _) = fly_over_udp(
        "restart_kidnaps",
        "",
        flight,
        4.0,
        Duration::from_millis(500),
    );
    let input = &summary["input"];
    assert_eq!(input["vio_sessions"], 3, "{input}");
    assert_eq!(input["kidnaps"], 2, "{input}");
    assert_eq!(input["kidnaps_by_vio_restart"], 2, "{input}");
    assert_eq!(input["kidnaps_by_feature_collapse"], 0, "{input}");
}

#[test]
fn kidnap_is_reported_and_no_pose_is_sent_while_kidnapped() {
    let (summary, msgs) = fly_over_udp(
        "kidnap_stop",
        "",
        kidnap_flight(),
        5.0,
        Duration::from_millis(1200),
    );

    assert_eq!(summary["input"]["kidnaps"], 1, "{summary}");
    // The collapse and the re-initialisation that ended it are one kidnap.
    assert_eq!(
        summary["input"]["kidnaps_by_feature_collapse"], 1,
        "{summary}"
    );
    assert_eq!(summary["input"]["kidnaps_by_vio_restart"], 0, "{summary}");
    // 0.5 s of low features before the kidnap is declared, then 0.5 s withheld.
    let withheld = summary["input"]["poses_withheld"].as_u64().unwrap_or(0);
    assert!(
        (20..=30).contains(&withheld),
        "{withheld} samples withheld: {summary}"
    );
    let texts: Vec<&str> = of_type(&msgs, "STATUSTEXT")
        .iter()
        .filter_map(|m| m["text"].as_str())
        .collect();
    assert!(
        texts.iter().any(|t| t.contains("kidnap detected")),
        "{texts:?}"
    );
    assert!(
        texts.iter().any(|t| t.contains("re-initialised")),
        "{texts:?}"
    );
    // Every event was queued for the link; the summary counts any that were not.
    assert_eq!(summary["link"]["events_dropped"], 0, "{summary}");
    assert!(
        summary["link"]["statustexts_sent"].as_u64().unwrap_or(0) >= 2,
        "{summary}"
    );
    let hb: Vec<_> = of_type(&msgs, "HEARTBEAT")
        .into_iter()
        .filter(|m| m["src"] == serde_json::json!([1, 197]))
        .collect();
    assert!(
        hb.iter().any(|m| m["system_status"] == 5),
        "no MAV_STATE_CRITICAL heartbeat while kidnapped"
    );
    // A gap in the poses while kidnapped, and the new world's poses after it with one step.
    let vpe = of_type(&msgs, "VISION_POSITION_ESTIMATE");
    let gaps: Vec<f64> = vpe
        .windows(2)
        .map(|w| w[1]["t"].as_f64().unwrap_or(0.0) - w[0]["t"].as_f64().unwrap_or(0.0))
        .collect();
    assert!(
        gaps.iter().any(|g| *g > 0.4),
        "no gap in the poses while kidnapped"
    );
    let resets: Vec<u64> = vpe
        .iter()
        .map(|m| m["reset_counter"].as_u64().unwrap_or(99))
        .collect();
    assert_eq!(resets.first(), Some(&0));
    assert_eq!(resets.last(), Some(&1), "{resets:?}");
}

#[test]
fn dead_reckon_policy_keeps_sending_with_worst_quality() {
    let (summary, msgs) = fly_over_udp(
        "kidnap_dr",
        "  pose_message: \"odometry\"\n  kidnap_output: \"dead_reckon\"\n",
        kidnap_flight(),
        4.5,
        Duration::from_millis(800),
    );
    assert_eq!(summary["input"]["poses_withheld"], 0, "{summary}");
    let quality: Vec<i64> = of_type(&msgs, "ODOMETRY")
        .iter()
        .map(|m| m["quality"].as_i64().unwrap_or(-5))
        .collect();
    assert!(
        quality.contains(&1),
        "no degraded pose while kidnapped: {quality:?}"
    );
    assert_eq!(quality.first(), Some(&100));
    assert_eq!(
        quality.last(),
        Some(&100),
        "full quality again after the re-initialisation"
    );
}

#[test]
fn a_corrupt_descriptor_model_fails_start_up_with_one_clear_error() {
    let dir = tempfile::tempdir().expect("tmp");
    let model = dir.path().join("broken.onnx");
    std::fs::write(&model, b"not an onnx model").expect("write");
    let params = write_params(
        dir.path(),
        &service_name("bad_model"),
        "udpout:127.0.0.1:9",
        &format!("descriptor:\n  model_path: \"{}\"\n", model.display()),
    );
    let out = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(["run", "--params", params.to_str().expect("path")])
        .arg("--state-dir")
        .arg(dir.path().join("state"))
        .output()
        .expect("run relocd");
    assert!(!out.status.success(), "relocd started with a corrupt model");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "{stderr}");
    assert!(
        errors[0].contains("broken.onnx") && errors[0].contains("descriptor"),
        "{stderr}"
    );
}

#[test]
fn an_unusable_calibration_or_link_string_fails_start_up_with_one_clear_error() {
    let dir = tempfile::tempdir().expect("tmp");
    let broken = dir.path().join("camchain.yaml");
    std::fs::write(&broken, "cam0: {intrinsics: [1, 2]}\n").expect("write");
    // A signing key others may read is refused, naming the fix.
    let open_key = dir.path().join("signing.key");
    std::fs::write(&open_key, "ab".repeat(32)).expect("write");
    for (name, connection, extra, expect) in [
        (
            "missing_calib",
            "udpout:127.0.0.1:9",
            "camera:\n  calibration: \"/nonexistent/mav0\"\n".to_string(),
            "/nonexistent/mav0",
        ),
        (
            "broken_calib",
            "udpout:127.0.0.1:9",
            format!("camera:\n  calibration: \"{}\"\n", broken.display()),
            "camchain.yaml",
        ),
        (
            "bad_link",
            "udp:127.0.0.1",
            String::new(),
            "mavlink.connection",
        ),
        (
            "readable_key",
            "udpout:127.0.0.1:9",
            format!("  signing_key_file: \"{}\"\n", open_key.display()),
            "chmod 600",
        ),
        (
            "bad_gcs_ids",
            "udpout:127.0.0.1:9",
            "  gcs_system_ids: \"255, 0\"\n".to_string(),
            "mavlink.gcs_system_ids",
        ),
    ] {
        let sub = dir.path().join(name);
        std::fs::create_dir_all(&sub).expect("dir");
        let params = write_params(&sub, &service_name(name), connection, &extra);
        let out = Command::new(env!("CARGO_BIN_EXE_relocd"))
            .args(["run", "--params", params.to_str().expect("path")])
            .arg("--state-dir")
            .arg(sub.join("state"))
            .output()
            .expect("run relocd");
        assert!(!out.status.success(), "{name}: relocd started");
        let stderr = String::from_utf8_lossy(&out.stderr);
        let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
        assert_eq!(errors.len(), 1, "{name}: {stderr}");
        // The error names the file or key (a parameters file's problems follow on their own
        // lines).
        assert!(stderr.contains(expect), "{name}: {stderr}");
    }
}

#[test]
fn a_vio_clock_restart_is_a_reinitialisation_and_a_stopped_vio_is_not_active() {
    let (_dir, port, service, params) = rig("clock", "udpout", "");
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 7.5, "[]");
    let daemon = Daemon::start(&params);
    // 2 s of samples, then the VIO re-initialises in the same session with its clock back at
    // the start (as a VIO process restarted without a new session id does), 2 s more, a stop
    // of 1.5 s, and 1 s of samples again.
    let first = (0..100).map(|i| sample(i, 1, [1.0, 2.0, 3.0]));
    let restarted = (0..100).map(|i| sample(i, 1, [5.0, 2.0, 3.0]));
    publish(&service, first.chain(restarted), 50.0);
    std::thread::sleep(Duration::from_millis(1500));
    publish(
        &service,
        (100..150).map(|i| sample(i, 1, [5.0, 2.0, 3.0])),
        50.0,
    );
    let summary = daemon.stop_after(Duration::from_millis(800));
    let msgs = standin.messages();
    let input = &summary["input"];
    assert_eq!(input["vio_clock_restarts"], 1, "{input}");
    assert_eq!(input["vio_accepted"], 250, "{input}");
    assert!(input["dropped"]["time_backwards"].is_null(), "{input}");
    let texts = of_type(&msgs, "STATUSTEXT")
        .iter()
        .filter_map(|m| m["text"].as_str())
        .collect::<Vec<_>>()
        .concat();
    assert!(texts.contains("clock restarted in session 1"), "{texts}");
    assert!(texts.contains("VIO stopped"), "{texts}");
    assert!(texts.contains("VIO poses again"), "{texts}");
    // The reset_counter steps at the re-initialisation.
    let vpe = of_type(&msgs, "VISION_POSITION_ESTIMATE");
    let counters: Vec<u64> = vpe
        .iter()
        .filter_map(|m| m["reset_counter"].as_u64())
        .collect();
    assert!(counters.windows(2).any(|w| w[1] > w[0]), "{counters:?}");
    // The heartbeat leaves ACTIVE (4) for CRITICAL (5) within 1 s of the last pose before the stop, and is
    // ACTIVE again once poses come back.
    let times: Vec<f64> = vpe.iter().filter_map(|m| m["t"].as_f64()).collect();
    let stop_at = times
        .windows(2)
        .find(|w| w[1] - w[0] > 1.0)
        .map(|w| w[0])
        .expect("no gap in the poses");
    let hb = of_type(&msgs, "HEARTBEAT");
    let critical_at = hb
        .iter()
        .filter(|m| m["system_status"] == 5)
        .filter_map(|m| m["t"].as_f64())
        .find(|t| *t > stop_at)
        .unwrap_or_else(|| {
            panic!(
                "no CRITICAL heartbeat after the VIO stopped at {stop_at}: {:?} {texts}",
                hb.iter()
                    .map(|m| (m["t"].as_f64(), m["system_status"].as_u64()))
                    .collect::<Vec<_>>()
            )
        });
    assert!(
        critical_at - stop_at <= 1.0,
        "CRITICAL {:.2} s after the last pose",
        critical_at - stop_at
    );
    assert!(
        hb.iter()
            .any(|m| m["system_status"] == 4 && m["t"].as_f64().unwrap_or(0.0) > critical_at + 0.1),
        "not ACTIVE again after the VIO resumed"
    );
    // The stop, and the end of the feed before the daemon stops.
    assert_eq!(summary["link"]["vio_stalls"], 2, "{}", summary["link"]);
}

#[test]
fn a_start_prints_only_relocd_s_own_log_lines() {
    // #37: every start printed iceoryx2's `0 [W] "Config::global_config()" | No config file
    // was loaded` lines, outside relocd's log.
    let (_dir, _port, _service, params) = rig("quiet_start", "udpout", "");
    let mut child = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(["run", "--params", params.to_str().expect("path")])
        .arg("--state-dir")
        .arg(params.with_file_name("state"))
        .env_remove("IOX2_LOG_LEVEL")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start relocd");
    let stderr = child.stderr.take().expect("stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        use std::io::BufRead;
        let mut lines = Vec::new();
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if line.contains("relocd running") {
                let _ = tx.send(());
            }
            lines.push(line);
        }
        lines
    });
    rx.recv_timeout(Duration::from_secs(20))
        .expect("relocd did not start");
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let _ = child.wait();
    let lines = reader.join().expect("stderr lines");
    let foreign: Vec<&String> = lines
        .iter()
        .filter(|l| l.contains("No config file was loaded") || l.contains("[W]"))
        .collect();
    assert!(foreign.is_empty(), "{foreign:?}");
}
