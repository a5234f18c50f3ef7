//! Flight recording (`relocd run --record`) and its replay (`relocd sitl --recording`): the
//! default mission recorded through the real daemon, the file checked by an independent reader
//! (Python `mcap` + `mcap_ros2`, decoding with the schemas in the file), then replayed through
//! a fresh daemon to the same loops and merges. Needs ./setup.sh (.venv, textures, model).

use std::path::Path;
use std::process::Command;

use relocd_core::params::Params;
use relocd_flight::record::{RecordSession, StartInfo};
use serde_json::Value;

use crate::common;

fn relocd() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_relocd"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// Runs relocd with `args`; its last stdout line as JSON, or its stderr when it failed.
fn run(args: &[&std::ffi::OsStr]) -> Result<Value, String> {
    let output = relocd().args(args).output().expect("run relocd");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    if !output.status.success() {
        return Err(format!("{stderr}\n{stdout}"));
    }
    eprintln!("{stdout}");
    Ok(serde_json::from_str(stdout.lines().last().expect("a JSON line")).expect("JSON"))
}

fn os(s: &str) -> &std::ffi::OsStr {
    std::ffi::OsStr::new(s)
}

/// `relocd sitl --recording`: a lockstep replay, holding two [`common::cpu`] cores.
fn replay(recording: &Path, out: &Path, params: Option<&Path>) -> Result<Value, String> {
    let _cpu = common::cpu(0.7);
    let mut args = vec![
        os("sitl"),
        os("--json"),
        os("--recording"),
        recording.as_os_str(),
        os("--out"),
        out.as_os_str(),
    ];
    if let Some(p) = params {
        args.extend([os("--params"), p.as_os_str()]);
    }
    run(&args)
}

fn check_with_python(file: &Path) -> Value {
    let out = Command::new(common::venv_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/check_recording.py"))
        .arg(file)
        .output()
        .expect("run the Python checker (./setup.sh makes .venv)");
    assert!(
        out.status.success(),
        "check_recording.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("checker JSON")
}

#[test]
fn a_recorded_flight_validates_independently_and_replays_to_the_same_loops_and_merges() {
    let dir = tempfile::tempdir().expect("temp dir");
    let flight = dir.path().join("flight.mcap");
    let live_out = dir.path().join("live");
    // A live flight: in real time, the daemon's stages as unsynchronised as on a vehicle.
    let live = {
        let _cpu = common::cpu(0.3);
        run(&[
            os("sitl"),
            os("missions/default.yaml"),
            os("--json"),
            os("--realtime"),
            os("--record"),
            flight.as_os_str(),
            os("--out"),
            live_out.as_os_str(),
        ])
    }
    .expect("the recorded flight");
    assert_eq!(live["worlds_created"], 4, "{live}");
    assert_eq!(live["worlds_unmerged"], 0, "{live}");
    assert_eq!(live["keyframes_dropped"], 0, "the daemon kept up: {live}");

    // The independent reader: every message decodes with the file's own schema text and
    // encodes back to the same bytes; the counts are the daemon's.
    let c = check_with_python(&flight);
    assert_eq!(c["errors"], serde_json::json!([]), "{c}");
    assert_eq!(c["profile"], "ros2");
    let topic = |t: &str| c["topics"][t]["messages"].as_u64().unwrap_or(0);
    assert_eq!(
        topic("/relocd/vio_in"),
        live["vio_samples"].as_u64().unwrap()
    );
    assert_eq!(
        topic("/relocd/keyframe_in"),
        live["keyframes"].as_u64().unwrap()
    );
    assert_eq!(topic("/relocd/keyframe/left"), topic("/relocd/keyframe_in"));
    assert_eq!(
        topic("/relocd/keyframe/right"),
        topic("/relocd/keyframe_in")
    );
    assert_eq!(
        topic("/relocd/pose"),
        live["output_poses"].as_u64().unwrap()
    );
    assert_eq!(
        topic("/relocd/loop_verdicts"),
        live["loop_candidates"].as_u64().unwrap()
    );
    assert_eq!(c["loops_accepted"], live["loops_accepted"]);
    assert_eq!(
        topic("/relocd/loop_edges"),
        live["loops_accepted"].as_u64().unwrap()
    );
    assert!(topic("/relocd/world_transforms") >= 3, "{c}");
    // #37: the first one was empty (every world its own reference); an empty message now only
    // ever clears a non-empty one before it.
    let counts: Vec<u64> = c["world_transform_counts"]
        .as_array()
        .expect("counts")
        .iter()
        .filter_map(Value::as_u64)
        .collect();
    assert!(counts.first().is_some_and(|&n| n > 0), "{counts:?}");
    assert!(
        counts.windows(2).all(|w| w[0] > 0 || w[1] > 0),
        "two empty transforms messages in a row: {counts:?}"
    );
    assert!(
        topic("/relocd/log") >= 4,
        "kidnaps and merges are logged: {c}"
    );
    assert!(topic("/relocd/mavlink_out") >= topic("/relocd/pose"), "{c}");
    assert_eq!(
        c["merges"],
        serde_json::json!([
            "world 1 joined 0 (direct)",
            "world 2 joined 0 (chained)",
            "world 3 joined 0 (direct)"
        ])
    );
    // VISION_POSITION_ESTIMATE's reset_counter, read from the recorded MAVLink frames, took
    // every value from 0 to the number of steps the report counted.
    let steps = live["reset_steps"].as_u64().unwrap();
    assert_eq!(
        c["vision_reset_counters"],
        serde_json::json!((0..=steps).collect::<Vec<_>>())
    );
    for s in [
        "foxglove_msgs/msg/PoseInFrame",
        "foxglove_msgs/msg/RawImage",
        "foxglove_msgs/msg/SceneUpdate",
        "foxglove_msgs/msg/FrameTransforms",
        "foxglove_msgs/msg/Log",
    ] {
        assert!(
            c["foxglove_schemas"]
                .as_array()
                .unwrap()
                .iter()
                .any(|x| x == s),
            "{s}: {c}"
        );
    }
    assert_eq!(c["samples"]["left_image"]["encoding"], "mono8");
    assert_eq!(
        c["metadata"],
        serde_json::json!(["relocd", "relocd.summary"])
    );
    assert_eq!(
        c["attachments"],
        serde_json::json!([
            "calibration/cam0/sensor.yaml",
            "calibration/cam1/sensor.yaml"
        ])
    );

    // The replay: same loops, same merges, nothing lost.
    let r = replay(&flight, &dir.path().join("replay"), None).expect("the replay");
    assert_eq!(r["same_loops"], true, "{r}");
    assert_eq!(r["same_merges"], true, "{r}");
    assert_eq!(r["first_difference"], Value::Null, "{r}");
    assert_eq!(r["damaged"], Value::Null);
    assert_eq!(r["bad_messages"], 0);
    assert_eq!(r["keyframes_without_images"], 0);
    assert_eq!(r["keyframes_dropped_live"], 0);
    assert_eq!(r["vio_samples"], live["vio_samples"]);
    assert_eq!(r["keyframes"], live["keyframes"]);
    assert_eq!(r["model_identity_live"], r["model_identity_replay"]);
    assert_eq!(
        r["live"]["loops_accepted"].as_array().unwrap().len() as u64,
        live["loops_accepted"].as_u64().unwrap()
    );
    assert_eq!(r["replay_summary"]["input"]["worlds_started"], 4, "{r}");

    // The comparison can fail: a stricter candidate threshold closes fewer loops, and the
    // report names the first one that differs.
    let mut strict = Params::load(&live_out.join("params.yaml")).expect("the live parameters");
    strict.place_recognition.threshold = 0.99;
    let strict_file = dir.path().join("strict.yaml");
    std::fs::write(&strict_file, strict.to_documented_yaml()).expect("write");
    let s = replay(&flight, &dir.path().join("strict"), Some(&strict_file)).expect("replay");
    assert_eq!(s["same_loops"], false, "{s}");
    assert!(
        s["first_difference"]
            .as_str()
            .is_some_and(|d| d.contains("accepted loop")),
        "{s}"
    );
    assert_eq!(s["params_from"], strict_file.display().to_string());

    // A daemon killed mid-flight leaves a file cut short: it replays up to the damage.
    let bytes = std::fs::read(&flight).expect("read");
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 5]).expect("write");
    let t = replay(&cut, &dir.path().join("cut"), None).expect("a damaged file still replays");
    assert!(t["damaged"].is_string(), "{t}");
    let sent = t["vio_samples"].as_u64().unwrap();
    assert!(
        sent > 100 && sent < live["vio_samples"].as_u64().unwrap(),
        "{t}"
    );
}

#[test]
fn recordings_that_cannot_replay_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().expect("temp dir");
    let not_mcap = dir.path().join("notes.mcap");
    std::fs::write(&not_mcap, "not a recording").expect("write");
    let e = replay(&not_mcap, &dir.path().join("a"), None).expect_err("refused");
    assert!(
        e.contains("notes.mcap") && e.contains("not an MCAP file"),
        "{e}"
    );

    // Images of every second keyframe only: the loops could not come back.
    let mut p = Params::default();
    p.record.image_every = 2;
    let thinned = dir.path().join("thinned.mcap");
    let session = start_recording(&thinned, &p);
    session.finish(String::new());
    let e = replay(&thinned, &dir.path().join("b"), None).expect_err("refused");
    assert!(e.contains("record.image_every 2"), "{e}");
}

/// A recording session on `file` with `params`, as `relocd run --record` starts one, for tests
/// that write a recording item by item.
fn start_recording(file: &Path, params: &Params) -> RecordSession {
    RecordSession::start(
        file,
        StartInfo {
            params,
            model_identity: "test".to_string(),
            calibration_files: Vec::new(),
        },
    )
    .expect("recording")
}

#[test]
fn a_keyframe_the_validator_dropped_live_is_counted_in_the_replay_not_waited_for() {
    // #37: `on_keyframe` returned before counting a refused keyframe as handled, so a lockstep
    // replay of a recording holding one waited 30 s for it and failed.
    use relocd_core::ipc::{KeyframeHeader, PIXEL_FORMAT_MONO8};
    use relocd_flight::record::Item;
    let dir = tempfile::tempdir().expect("temp dir");
    let file = dir.path().join("nan_keyframe.mcap");
    let session = start_recording(&file, &Params::default());
    let recorder = session.recorder();
    let sample = |i| common::link_rig::sample(i, 1, [0.1 * i as f64, 0.0, 1.0]);
    for i in 0..30 {
        recorder.record(Item::VioIn(sample(i)));
    }
    let (w, h) = (64u32, 48u32);
    let header = KeyframeHeader {
        timestamp_ns: sample(29).timestamp_ns,
        session_id: 1,
        width: w,
        height: h,
        stride_bytes: w,
        pixel_format: PIXEL_FORMAT_MONO8,
        tracked_features: 120,
        position_world_m: [f64::NAN, 0.0, 1.0],
        orientation_world_body_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
    recorder.keyframe(&header, &vec![0u8; (2 * w * h) as usize], false);
    for i in 30..60 {
        recorder.record(Item::VioIn(sample(i)));
    }
    session.finish(String::new());
    let r = replay(&file, &dir.path().join("out"), None).expect("the replay goes on");
    assert_eq!(r["keyframes"], 1, "{r}");
    let input = &r["replay_summary"]["input"];
    assert_eq!(input["keyframes_received"], 1, "{input}");
    assert_eq!(input["keyframes_accepted"], 0, "{input}");
    assert_eq!(input["keyframes_handled"], 1, "{input}");
    let dropped: u64 = input["dropped"]
        .as_object()
        .map_or(0, |m| m.values().filter_map(Value::as_u64).sum());
    assert!(dropped >= 1, "the drop is not counted: {input}");
}

#[test]
fn a_recording_whose_schema_text_was_altered_is_refused_naming_the_topic() {
    // #37: a recording whose VioSample schema text was altered replayed without a word.
    use relocd_flight::record::Item;
    let dir = tempfile::tempdir().expect("temp dir");
    let file = dir.path().join("flight.mcap");
    let session = start_recording(&file, &Params::default());
    let recorder = session.recorder();
    for i in 0..20 {
        recorder.record(Item::VioIn(common::link_rig::sample(i, 1, [0.0, 0.0, 1.0])));
    }
    session.finish(String::new());
    let altered = dir.path().join("altered.mcap");
    let status = Command::new(common::venv_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/alter_schema.py"))
        .arg(&file)
        .arg(&altered)
        .args([
            "relocd_msgs/msg/VioSample",
            "uint32 tracked_features",
            "uint16 tracked_features",
        ])
        .status()
        .expect("run the Python rewriter (./setup.sh makes .venv)");
    assert!(status.success());
    let e = replay(&altered, &dir.path().join("a"), None).expect_err("refused");
    assert!(
        e.contains("altered.mcap") && e.contains("/relocd/vio_in") && e.contains("layout"),
        "{e}"
    );
    // The file as written replays.
    let r = replay(&file, &dir.path().join("b"), None).expect("the unaltered file replays");
    assert_eq!(r["vio_samples"], 20, "{r}");
}
