//! `relocd bridge ros2` against an independent DDS implementation: Eclipse Cyclone DDS (the
//! PyPI `cyclonedds` package, `sitl/ros2_publisher.py`) publishing ROS 2-typed messages on
//! `rt/` topics. Both sides are confined to loopback unicast, and each test checks that its
//! configuration allows no multicast. Needs ./setup.sh (.venv with cyclonedds, textures, model).

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use relocd_core::ipc;
use relocd_core::params::Params;
use relocd_tools::sitl::ros2_replay::cyclonedds_config;
use serde_json::Value;

use crate::common;

fn relocd() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_relocd"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// Fails unless a Cyclone DDS configuration keeps to loopback unicast.
fn assert_cyclone_unicast_only(xml: &str) {
    let squashed: String = xml.split_whitespace().collect();
    assert!(
        squashed.contains("<AllowMulticast>false</AllowMulticast>"),
        "multicast must be off: {xml}"
    );
    assert!(
        squashed.contains(r#"<NetworkInterfacename="lo"/>"#),
        "loopback only: {xml}"
    );
    assert!(
        squashed.contains(r#"<Peeraddress="127.0.0.1"/>"#),
        "unicast peer on the local host: {xml}"
    );
    assert_eq!(
        squashed.matches("<Peeraddress=").count(),
        1,
        "one peer: {xml}"
    );
    assert!(
        !squashed.contains("239.") && !squashed.contains("spdp"),
        "{xml}"
    );
}

/// Fails unless the bridge's parameters keep it to loopback unicast.
fn assert_bridge_unicast_only(p: &Params) {
    assert!(!p.ros2.allow_multicast, "bridge multicast must be off");
    assert_eq!(p.ros2.interface_address, "127.0.0.1");
    relocd_flight::ros2::dds::checked_interface(p).expect("loopback carries no multicast");
}

#[test]
fn the_default_mission_through_ros2_and_as_a_bag_gets_the_worlds_and_merges_of_the_iceoryx2_replay()
{
    let dir = tempfile::tempdir().expect("tempdir");
    let ros = {
        let _cpu = common::cpu(0.6);
        let out = dir.path().join("ros2");
        common::sitl_report("missions/default.yaml", &out, &["--input", "ros2"])
    };
    let out = dir.path().join("ros2");
    assert_cyclone_unicast_only(
        &std::fs::read_to_string(out.join("cyclonedds.xml")).expect("cyclonedds.xml"),
    );
    assert_eq!(
        cyclonedds_config(),
        std::fs::read_to_string(out.join("cyclonedds.xml")).unwrap()
    );
    assert_bridge_unicast_only(&Params::load(&out.join("params.yaml")).expect("params.yaml"));

    let (_, iox) = common::default_mission();
    let f = |r: &Value, k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k} in {r}"));
    assert_eq!(ros["worlds_created"], 4, "{ros}");
    assert_eq!(ros["worlds_created"], iox["worlds_created"]);
    assert_eq!(ros["worlds_unmerged"], 0, "{ros}");
    let links = |r: &Value| -> Vec<Value> {
        r["kidnaps"]
            .as_array()
            .expect("kidnaps")
            .iter()
            .map(|k| k["merge_link"].clone())
            .collect()
    };
    assert_eq!(
        links(&ros),
        links(iox),
        "the same merges, direct or chained"
    );
    assert!(f(&ros, "ate_corrected_m") <= 0.10, "{ros}");
    assert!(f(&ros, "ate_output_m") <= 0.10, "{ros}");
    assert_eq!(ros["reset_steps"], ros["expected_reset_steps"], "{ros}");
    assert_eq!(ros["unflagged_jumps"], 0, "{ros}");
    // The bridge found every re-initialisation itself (ROS odometry has no session id).
    let log = std::fs::read_to_string(out.join("ros2_publisher.log")).expect("publisher log");
    assert!(log.contains("published 1201 frames"), "{log}");

    // The same flight as a rosbag2 MCAP file from an independent writer (Python mcap, Cyclone
    // DDS's CDR), replayed with `relocd sitl --bag`: the same worlds and merges.
    let p = Params::load(&out.join("params.yaml")).expect("params.yaml");
    let bag = dir.path().join("flight.mcap");
    let _writer_cpu = common::cpu(1.0);
    let status = Command::new(common::venv_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl/ros2_bag_writer.py"))
        .arg(out.join("ros2_feed.csv"))
        .arg(&bag)
        .args(["--odometry", &p.ros2.odometry_topic])
        .args(["--left", &p.ros2.left_image_topic])
        .args(["--right", &p.ros2.right_image_topic])
        // A 4 Hz camera: the keyframe rate, and a bag of about 120 MB rather than 600.
        .args(["--image-every", "5"])
        .status()
        .expect("ros2_bag_writer.py");
    assert!(status.success());
    drop(_writer_cpu);
    let replayed = bag_replay(&bag, &out.join("params.yaml"), &dir.path().join("bag"));
    assert_eq!(replayed["worlds_created"], 4, "{replayed}");
    assert_eq!(replayed["worlds_unmerged"], 0, "{replayed}");
    assert!(replayed["damaged"].is_null(), "{replayed}");
    let merge_links = |r: &Value| -> Vec<String> {
        r["merges"]
            .as_array()
            .expect("merges")
            .iter()
            .map(|m| m.as_str().unwrap_or("").to_string())
            .collect()
    };
    let iox_links: Vec<String> = links(iox)
        .iter()
        .enumerate()
        .map(|(i, l)| format!("world {} {}", i + 1, l.as_str().unwrap_or("")))
        .collect();
    assert_eq!(merge_links(&replayed), iox_links, "{replayed}");
    assert!(
        replayed["ate_corrected_m"]
            .as_f64()
            .is_some_and(|a| a <= 0.10),
        "{replayed}"
    );
    assert_eq!(replayed["bridge"]["sessions"], 4, "{replayed}");

    // A truncated bag replays up to the damage and says so.
    let cut = dir.path().join("cut.mcap");
    let bytes = std::fs::read(&bag).expect("bag");
    std::fs::write(&cut, &bytes[..bytes.len() / 8]).expect("cut bag");
    let short = bag_replay(&cut, &out.join("params.yaml"), &dir.path().join("cut"));
    assert!(short["damaged"].is_string(), "{short}");
    assert!(
        short["bridge"]["vio_samples_published"].as_u64() > Some(0),
        "{short}"
    );

    // A bag without the configured topics is one clear error naming the topic.
    let wrong = dir.path().join("wrong.yaml");
    std::fs::write(&wrong, "ros2:\n  odometry_topic: /no/such/odom\n").expect("params");
    let o = relocd()
        .args(["sitl", "--bag"])
        .arg(&bag)
        .arg("--params")
        .arg(&wrong)
        .arg("--out")
        .arg(dir.path().join("wrong"))
        .output()
        .expect("relocd sitl --bag");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("/no/such/odom") && err.contains("flight.mcap"),
        "{err}"
    );
}

/// `relocd sitl --bag`: a lockstep replay, holding two [`common::cpu`] cores.
fn bag_replay(bag: &Path, params: &Path, out: &Path) -> Value {
    let _cpu = common::cpu(0.7);
    let o = relocd()
        .args(["sitl", "--json", "--bag"])
        .arg(bag)
        .arg("--params")
        .arg(params)
        .arg("--ground-truth")
        .arg(params.with_file_name("ros2_truth.tum"))
        .arg("--out")
        .arg(out)
        .output()
        .expect("relocd sitl --bag");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "relocd sitl --bag failed: {}\n{stdout}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    eprintln!("{stdout}");
    serde_json::from_str(stdout.lines().last().expect("a JSON line")).expect("JSON")
}

const T0: u64 = 1_700_000_000_000_000_000;

/// A small feed of `n` frames of `w`×`h` PNGs (a gradient that moves with the frame), the
/// vehicle flying +x at 1 m/s; returns the feed file and the frames' pixels.
/// Left and right pixels of one frame.
type StereoPixels = (Vec<u8>, Vec<u8>);

/// `n` stereo frames from `t0` at 20 Hz, written as PNGs and a feed file into `dir`.
fn small_feed(dir: &Path, n: usize, (w, h): (i32, i32), t0: u64) -> (PathBuf, Vec<StereoPixels>) {
    use opencv::core::{CV_8UC1, Mat, Scalar, Vector};
    use opencv::prelude::*;
    let mut rows = String::new();
    let mut pixels = Vec::new();
    for i in 0..n {
        let mut pair = Vec::new();
        for side in 0..2 {
            let mut m =
                Mat::new_rows_cols_with_default(h, w, CV_8UC1, Scalar::all(0.0)).expect("mat");
            let data = m.data_bytes_mut().expect("bytes");
            for (k, px) in data.iter_mut().enumerate() {
                *px = ((k + 7 * i + 50 * side) % 251) as u8;
            }
            let file = dir.join(format!("{i}_{side}.png"));
            opencv::imgcodecs::imwrite(file.to_str().unwrap(), &m, &Vector::new()).expect("png");
            pair.push((file, m.data_bytes().expect("bytes").to_vec()));
        }
        let t = t0 + i as u64 * 50_000_000;
        let x = i as f64 * 0.05;
        rows.push_str(&format!(
            "{t},1,{x},0,1,0,0,0,1,1,0,0,{},{},0\n",
            pair[0].0.display(),
            pair[1].0.display()
        ));
        pixels.push((pair[0].1.clone(), pair[1].1.clone()));
    }
    let feed = dir.join("feed.csv");
    std::fs::write(&feed, rows).expect("feed");
    (feed, pixels)
}

struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn the_bridge_publishes_exact_pixels_and_poses_and_counts_bad_input() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (w, h, n) = (64, 48, 30);
    let (feed, pixels) = small_feed(dir.path(), n, (w, h), T0);
    // A second VIO run after the first one went away: 10 s later on its clock, from a new
    // publisher process the bridge has to discover while it runs.
    let second_dir = dir.path().join("second");
    std::fs::create_dir_all(&second_dir).expect("dir");
    let t1 = T0 + 10_000_000_000;
    let (feed2, pixels2) = small_feed(&second_dir, n, (w, h), t1);
    let mut p = Params::default();
    let id = std::process::id();
    p.ipc.vio_service = format!("relocd/test/bridge/{id}/vio");
    p.ipc.keyframe_service = format!("relocd/test/bridge/{id}/kf");
    p.ros2.domain_id = 1 + (id + 100) % 200;
    p.ros2.odometry_topic = format!("/t{id}/odom");
    p.ros2.left_image_topic = format!("/t{id}/left");
    p.ros2.right_image_topic = format!("/t{id}/right");
    // The pose path under SCHED_FIFO where this machine allows it (CI runs as root).
    let fifo = common::fifo_allowed("the bridge's SCHED_FIFO check");
    if fifo {
        p.ipc.pose_priority = 5;
    }
    assert_bridge_unicast_only(&p);
    let params_file = dir.path().join("params.yaml");
    std::fs::write(&params_file, p.to_documented_yaml()).expect("params");
    let cyclone = dir.path().join("cyclonedds.xml");
    std::fs::write(&cyclone, cyclonedds_config()).expect("xml");
    assert_cyclone_unicast_only(cyclonedds_config());

    // The test's own subscribers, before anything is published.
    let node = ipc::node().expect("node");
    let kf_sub = ipc::keyframe_service(&node, &p.ipc.keyframe_service)
        .expect("kf service")
        .subscriber_builder()
        .create()
        .expect("kf subscriber");
    let vio_sub = ipc::vio_service(&node, &p.ipc.vio_service)
        .expect("vio service")
        .subscriber_builder()
        .create()
        .expect("vio subscriber");

    let mut bridge = Killed(
        relocd()
            .args(["bridge", "ros2", "--params"])
            .arg(&params_file)
            .stdout(Stdio::piped())
            .spawn()
            .expect("bridge"),
    );
    let publisher = |feed: &Path, bad: bool| {
        let mut c = Command::new(common::venv_python());
        c.arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl/ros2_publisher.py"))
            .arg(feed)
            .arg("--published")
            .arg(feed.with_extension("published.csv"))
            .args(["--odometry", &p.ros2.odometry_topic])
            .args(["--left", &p.ros2.left_image_topic])
            .args(["--right", &p.ros2.right_image_topic])
            .args(["--domain", &p.ros2.domain_id.to_string(), "--rate", "2"])
            .env("CYCLONEDDS_URI", format!("file://{}", cyclone.display()));
        if bad {
            c.arg("--bad");
        }
        Killed(c.spawn().expect("publisher"))
    };
    // Received while a publisher runs (the keyframe service buffers only a few).
    let mut keyframes = Vec::new();
    let mut samples = Vec::new();
    let mut collect = |mut child: Killed| {
        let mut finished: Option<Instant> = None;
        let since = Instant::now();
        while finished.is_none_or(|f| f.elapsed() < Duration::from_secs(1)) {
            while let Ok(Some(s)) = kf_sub.receive() {
                keyframes.push((*s.user_header(), s.payload().to_vec()));
            }
            while let Ok(Some(s)) = vio_sub.receive() {
                samples.push(*s.payload());
            }
            if finished.is_none()
                && let Some(status) = child.0.try_wait().expect("publisher status")
            {
                assert!(status.success(), "ros2_publisher.py failed: {status}");
                finished = Some(Instant::now());
            }
            assert!(since.elapsed() < Duration::from_secs(90), "publisher hung");
            std::thread::sleep(Duration::from_millis(5));
        }
        samples.len()
    };
    // The topics appear after the bridge started, go away with the first publisher, and
    // come back with the second.
    let first_run = collect(publisher(&feed, true));
    if fifo {
        // The loop and the odometry participant's threads at the priority; the image
        // participant's and the signal thread ordinary.
        let threads = common::thread_policies(bridge.0.id());
        let at = |policy: i32, prio: u32| {
            threads
                .iter()
                .filter(|(_, pol, pr)| *pol == policy as u32 && *pr == prio)
                .count()
        };
        assert!(at(libc::SCHED_FIFO, 5) >= 2, "{threads:?}");
        assert!(at(libc::SCHED_OTHER, 0) >= 2, "{threads:?}");
        assert_eq!(
            at(libc::SCHED_FIFO, 5) + at(libc::SCHED_OTHER, 0),
            threads.len(),
            "{threads:?}"
        );
    }
    collect(publisher(&feed2, false));
    Command::new("kill")
        .args(["-TERM", &bridge.0.id().to_string()])
        .status()
        .expect("kill");
    let mut stdout = String::new();
    bridge
        .0
        .stdout
        .take()
        .expect("stdout")
        .read_to_string(&mut stdout)
        .expect("read");
    assert!(bridge.0.wait().expect("wait").success());
    let c: Value = serde_json::from_str(stdout.lines().last().expect("counters")).expect("JSON");
    eprintln!("{c}");

    // The malformed inputs were dropped and counted, not passed on.
    assert_eq!(c["images_bad"], 1, "mono16 refused: {c}");
    assert_eq!(c["images_size_mismatch"], 1, "8-row left, 9-row right: {c}");
    assert!(c["odometry_out_of_order"].as_u64() >= Some(1), "{c}");
    // Each feed: every odometry forwarded, with the bridge's feature count; the second run is
    // a session of its own.
    assert_eq!(first_run, n + 1, "{c}");
    assert_eq!(
        samples.len(),
        2 * n + 1,
        "the second publisher was picked up: {c}"
    );
    assert_eq!(c["sessions"], 2, "{c}");
    for (k, run) in [&samples[..first_run], &samples[first_run..]]
        .iter()
        .enumerate()
    {
        let last = run.last().expect("a sample");
        assert!((last.position_world_m[0] - (n - 1) as f64 * 0.05).abs() < 1e-9);
        assert_eq!(last.tracked_features, p.ros2.tracked_features);
        assert!(last.timestamp_ns > run[0].timestamp_ns);
        assert!(
            run.iter()
                .all(|x| x.session_id == samples[0].session_id + k as u32)
        );
    }
    // Keyframes every 0.25 s of stamps (the default interval): frames 0, 5, 10, ...
    assert!(keyframes.len() >= 10, "{} keyframes; {c}", keyframes.len());
    assert_eq!(
        c["keyframes_published"].as_u64(),
        Some(keyframes.len() as u64)
    );
    assert_eq!(
        keyframes[0].0.timestamp_ns, T0,
        "a session's first pair is a keyframe"
    );
    assert!(
        keyframes.iter().any(|k| k.0.timestamp_ns == t1),
        "the second session's first pair is a keyframe"
    );
    for (hdr, payload) in &keyframes {
        let (t0, pixels, session) = if hdr.timestamp_ns >= t1 {
            (t1, &pixels2, 2)
        } else {
            (T0, &pixels, 1)
        };
        let i = ((hdr.timestamp_ns - t0) / 50_000_000) as usize;
        let (l, r) = &pixels[i];
        assert_eq!(
            (hdr.width, hdr.height, hdr.stride_bytes),
            (w as u32, h as u32, w as u32)
        );
        assert_eq!(&payload[..l.len()], &l[..], "left pixels of frame {i}");
        assert_eq!(&payload[l.len()..], &r[..], "right pixels of frame {i}");
        assert!(
            (hdr.position_world_m[0] - i as f64 * 0.05).abs() < 1e-9,
            "{hdr:?}"
        );
        assert_eq!(hdr.session_id, session);
    }
}

#[test]
fn the_bridge_refuses_a_configuration_that_would_use_multicast() {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("params.yaml");
    std::fs::write(&file, "ros2:\n  interface_address: \"\"\n").expect("params");
    let out = relocd()
        .args(["bridge", "ros2", "--params"])
        .arg(&file)
        .output()
        .expect("bridge");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("ros2.interface_address"), "{err}");
    assert!(err.contains("multicast"), "{err}");
}

#[test]
fn a_bag_whose_every_message_is_refused_fails_and_names_the_schemas() {
    // #37: schemas registered ROS 1 style (`nav_msgs/Odometry`) gave "60 odometry (60 bad)",
    // 0 worlds and exit status 0.
    let dir = tempfile::tempdir().expect("tempdir");
    let (feed, _) = small_feed(dir.path(), 20, (64, 48), T0);
    let bag = dir.path().join("ros1_names.mcap");
    let status = Command::new(common::venv_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl/ros2_bag_writer.py"))
        .arg(&feed)
        .arg(&bag)
        .args(["--odometry-schema", "nav_msgs/Odometry"])
        .args(["--image-schema", "sensor_msgs/Image"])
        .status()
        .expect("ros2_bag_writer.py");
    assert!(status.success());
    let params = dir.path().join("params.yaml");
    std::fs::write(&params, "{}\n").expect("params");
    let _cpu = common::cpu(0.7);
    let o = relocd()
        .args(["sitl", "--bag"])
        .arg(&bag)
        .arg("--params")
        .arg(&params)
        .arg("--out")
        .arg(dir.path().join("out"))
        .output()
        .expect("relocd sitl --bag");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a bag with nothing usable succeeded");
    assert!(
        err.contains("ros1_names.mcap")
            && err.contains("nav_msgs/msg/Odometry")
            && err.contains("nav_msgs/Odometry (cdr)"),
        "{err}"
    );
}
