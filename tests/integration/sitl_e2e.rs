//! End to end: the default mission (one minute in the rendered room, three kidnaps, one of them
//! chained) replayed through a real `relocd run` over iceoryx2: once with the PX4 model as the
//! flight controller (PX4's EKF2 fusing relocd's stream, the replay on the wall clock), and
//! twice with the pymavlink stand-in in deterministic lockstep. Needs ./setup.sh (textures,
//! model, .venv).

use std::path::Path;

use serde_json::Value;

use crate::common;

#[test]
fn default_mission_recovers_every_kidnap_through_the_real_daemon() {
    let (out, r) = common::default_mission();
    let f = |k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k} in {r}"));

    assert_eq!(r["worlds_created"], 4, "first world and one per kidnap");
    assert_eq!(r["worlds_unmerged"], 0, "every world merged: {r}");
    let kidnaps = r["kidnaps"].as_array().expect("kidnaps");
    assert_eq!(kidnaps.len(), 3);
    for k in kidnaps {
        let delay = k["merge_delay_from_revisit_s"].as_f64();
        assert!(
            delay.is_some_and(|d| (0.0..=2.0).contains(&d)),
            "merge within 2 s of the first revisit: {k}"
        );
    }
    assert_eq!(
        kidnaps[1]["merge_link"], "chained",
        "world 2 only revisits world 1's places"
    );
    assert!(f("ate_corrected_m") <= 0.10, "{r}");
    assert!(f("ate_output_m") <= 0.10, "{r}");
    assert!(f("loops_accepted") >= 3.0);
    // One step per VIO re-initialisation and one per merge of the world being flown, and no
    // jump of the sent pose that the autopilot is not told about.
    assert_eq!(r["reset_steps"], r["expected_reset_steps"], "{r}");
    assert_eq!(r["reset_steps"], 6, "{r}");
    assert_eq!(r["unflagged_jumps"], 0, "{r}");
    assert!(f("bytes_per_keyframe") > 0.0 && f("bytes_per_keyframe") <= 64.0 * 1024.0);

    // What PX4's EKF2 made of the stream: on the truth, no gate rejections outside the
    // kidnaps, one reset per step and nothing forced, and agreement soon after each merge.
    let a = &r["autopilot"];
    let af = |k: &str| {
        a[k].as_f64()
            .unwrap_or_else(|| panic!("autopilot.{k} in {a}"))
    };
    assert!(af("ate_m") <= 0.05, "{a}");
    assert_eq!(a["ev_rejected_outside_kidnaps"], 0, "{a}");
    assert_eq!(a["reset_steps"], 6, "{a}");
    assert_eq!(a["position_resets"], 6, "{a}");
    assert!(af("max_step_to_reset_s") <= 0.3, "{a}");
    assert_eq!(a["forced_resets"], 0, "{a}");
    assert!(af("merge_to_agree_s") <= 0.5, "{a}");
    assert!(af("ev_fused") > 1000.0, "{a}");
    // PX4's timesync converged within the flight: the stamps after it went through its offset.
    assert!(af("timesync_converged_s") < 55.0, "{a}");
    // The same stream with the steps withheld: PX4 rejects the jumps, then forces a reset.
    let w = &a["steps_withheld"];
    assert!(
        w["ev_rejected_outside_kidnaps"].as_u64().unwrap_or(0) > 0,
        "{w}"
    );
    assert!(w["forced_resets"].as_u64().unwrap_or(0) >= 1, "{w}");
    // ArduPilot's reading of the same stream takes every pose.
    assert_eq!(r["ardupilot"]["dropped_for_frame"], 0, "{r}");
    for file in [
        "report.json",
        "flight.tlog",
        "gt.tum",
        "out.tum",
        "trajectory.png",
        "error.png",
    ] {
        assert!(out.join(file).is_file(), "{file} written");
    }
}

#[test]
fn default_mission_repeats_exactly_in_deterministic_mode() {
    // With the stand-in, each message waits for the daemon (the PX4 model's run keeps to the
    // wall clock instead, so its figures differ a little from run to run).
    let dir = tempfile::tempdir().expect("tempdir");
    let (first, second) = {
        let _cpu = common::cpu(0.7);
        let run = |name: &str| {
            common::sitl_report(
                "missions/default.yaml",
                &dir.path().join(name),
                &["--autopilot", "standin"],
            )
        };
        (run("first"), run("second"))
    };
    assert_eq!(first["mode"], "deterministic");
    assert_eq!(first["autopilot"], Value::Null);
    // The same report again, apart from the wall-clock figures and ArduPilot's reading, which
    // takes each pose's arrival time.
    let strip = |v: &Value| {
        let mut v = v.clone();
        for k in ["timing", "realtime_factor", "peak_rss_mb", "ardupilot"] {
            v.as_object_mut().expect("object").remove(k);
        }
        // The CPU figures of the map-growth report are measured, not replayed.
        let growth = v["growth"].as_object_mut().expect("growth");
        growth.retain(|k, _| !k.contains("cpu"));
        v
    };
    assert_eq!(strip(&first), strip(&second));
}

/// #18: flight 1 builds the map file; relocd is off while the vehicle is carried; flight 2's
/// new daemon loads the map, and its VIO starts in a new frame. Its output must come back in
/// the map's frame within 2 s of its first revisit.
#[test]
fn a_second_flight_relocalizes_into_the_first_flights_map() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("two");
    let r = {
        let _cpu = common::cpu(0.7);
        common::sitl_report("missions/two_flights.yaml", &out, &[])
    };
    let f = |k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k} in {r}"));
    assert_eq!(r["map_relocalized"], true, "{r}");
    let delay = f("map_relocalization_delay_s");
    assert!((0.0..=2.0).contains(&delay), "{r}");
    assert!(f("ate_output_map_m") <= 0.10, "{r}");
    let map = &r["map"];
    // Flight 1's stored keyframes were loaded (all of them joined world 0), and flight 2's
    // were added; the end of the flight retired those that newer ones cover (#39).
    let n = |k: &str| {
        map[k]
            .as_u64()
            .unwrap_or_else(|| panic!("map.{k} in {map}"))
    };
    assert!(n("loaded_keyframes") >= 20, "{map}");
    assert!(n("keyframes_written") > 0, "{map}");
    assert_eq!(
        n("file_keyframes"),
        n("loaded_keyframes") + n("keyframes_written") - n("keyframes_retired"),
        "{map}"
    );
    assert!(
        n("file_keyframes") < r["keyframes"].as_u64().expect("keyframes"),
        "{map}"
    );
    assert!(map["file_bytes_per_keyframe"].as_f64().expect("size") <= 64.0 * 1024.0);
    assert_eq!(map["write_errors"], 0);
    // The restart and the relocalization are each told by a reset_counter step; nothing else
    // jumps.
    assert_eq!(r["reset_steps"], r["expected_reset_steps"], "{r}");
    assert_eq!(r["unflagged_jumps"], 0, "{r}");
    assert!(
        out.join("daemon.1.log").is_file(),
        "the second daemon's log"
    );
    // The autopilot (and the pilot's ground station) are told, in the .tlog it recorded.
    let texts: Vec<String> = relocd_tools::sitl::tlog::read_tlog(&out.join("flight.tlog"))
        .expect("tlog")
        .into_iter()
        .filter_map(|r| match r.message {
            mavlink::dialects::ardupilotmega::MavMessage::STATUSTEXT(t) => Some(
                t.text
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string(),
            ),
            _ => None,
        })
        .collect();
    assert!(
        texts
            .iter()
            .any(|t| t.starts_with("relocd: relocalized in map")),
        "{texts:?}"
    );
}

/// Replays the four real stereo frames of `V1_01_easy_micro` (spanning about 4.75 s).
fn replay_micro(shared: &Path, extra: &[&str]) -> Value {
    let dir = tempfile::tempdir().expect("tempdir");
    let mission = dir.path().join("micro.yaml");
    let dataset = shared.join("euroc/V1_01_easy_micro");
    std::fs::write(
        &mission,
        format!(
            "name: micro\ndataset: {}\nreplay: {{keyframe_every: 1}}\n",
            dataset.display()
        ),
    )
    .expect("mission");
    let mission = mission.to_str().expect("UTF-8 path");
    common::sitl_report(mission, &dir.path().join("out"), extra)
}

#[test]
fn real_time_mode_paces_the_replay_on_the_wall_clock() {
    let Some(shared) = common::shared_data() else {
        common::skip_without_shared("real-time SITL replay");
        return;
    };
    let r = replay_micro(&shared, &["--realtime"]);
    assert_eq!(r["mode"], "realtime");
    assert_eq!(r["keyframes_in_graph"], 4, "{r}");
    // Paced on the recording's own time stamps: as long as the flight, not faster.
    let flight = r["flight_s"].as_f64().expect("flight_s");
    let replay = r["timing"]["replay_s"].as_f64().expect("replay_s");
    assert!(
        flight > 1.0 && replay >= flight * 0.95,
        "{flight} s flown in {replay} s"
    );
}

#[test]
fn a_recorded_euroc_sequence_replays_through_the_daemon() {
    let Some(shared) = common::shared_data() else {
        common::skip_without_shared("EuRoC-layout SITL replay");
        return;
    };
    let r = replay_micro(&shared, &[]);
    // The four real stereo frames of the micro sequence, every one a keyframe the daemon
    // described, stored and put into the graph, and a pose out for each VIO sample.
    assert_eq!(r["vio_samples"], 4, "{r}");
    assert_eq!(r["keyframes"], 4);
    assert_eq!(r["keyframes_in_graph"], 4);
    assert_eq!(r["output_poses"], 4);
    assert_eq!(r["worlds_created"], 1);
}

#[test]
fn mission_values_are_checked_before_anything_is_allocated() {
    // Each case once crashed or misbehaved: a NaN time panicked the renderer, 1e9 s asked it for
    // 640 GB, a NaN heading rendered NaN ground truth, NaN noise rendered NaN pixels. Each is
    // now an error that names the key.
    use relocd_core::mission::Mission;
    let mission = |t1: &str, yaw1: &str, render: &str| {
        format!(
            "name: x\nscene: {{room_size_m: [8, 6, 3], seed: 1}}\n{render}trajectory:\n  waypoints:\n    \
             - {{t_s: 0, position_m: [1, 1, 1], yaw_deg: 0}}\n    \
             - {{t_s: {t1}, position_m: [2, 1, 1], yaw_deg: {yaw1}}}\n"
        )
    };
    assert!(Mission::parse(&mission("1", "0", ""), Path::new("m.yaml")).is_ok());
    for (t1, yaw1, render, key) in [
        (".nan", "0", "", "trajectory.waypoints[1].t_s"),
        ("1e9", "0", "", "trajectory.waypoints[1].t_s"),
        ("-.inf", "0", "", "trajectory.waypoints[1].t_s"),
        ("3000", "0", "camera_rate_hz: 200\n", "trajectory"),
        ("1", ".nan", "", "trajectory.waypoints[1].yaw_deg"),
        ("1", "0", "render: {noise_std_dn: .nan}\n", "render"),
    ] {
        let text = mission(t1, yaw1, render);
        let e = Mission::parse(&text, Path::new("m.yaml")).expect_err(&text);
        assert!(
            e.to_string().contains(&format!("m.yaml: {key}")),
            "{text}: {e}"
        );
    }
}

#[test]
fn a_mission_must_say_what_it_replays() {
    use relocd_core::mission::Mission;
    let both = "name: x\ndataset: /data\nscene: {room_size_m: [8, 6, 3], seed: 1}\n\
                trajectory:\n  waypoints:\n    - {t_s: 0, position_m: [1, 1, 1], yaw_deg: 0}\n    - {t_s: 1, position_m: [2, 1, 1], yaw_deg: 0}\n";
    let e = Mission::parse(both, Path::new("m.yaml")).expect_err("both sources");
    assert!(e.to_string().contains("m.yaml: dataset"), "{e}");
    let neither = "name: x\n";
    assert!(Mission::parse(neither, Path::new("m.yaml")).is_err());
    let bad_params = "name: x\ndataset: /data\nparams: {geometry: {orb_features: 5}}\n";
    let e = Mission::parse(bad_params, Path::new("m.yaml")).expect_err("out of range");
    assert!(e.to_string().contains("geometry.orb_features"), "{e}");
    // A dataset that is not there is named in the error.
    let absent = Mission::parse(
        "name: x\ndataset: /nonexistent/MH_01_easy\n",
        Path::new("m.yaml"),
    )
    .expect("parses");
    let e = relocd_tools::sitl::sequence::prepare_sequence(
        &absent,
        Path::new("/tmp"),
        Path::new("/tmp"),
    )
    .err()
    .expect("no such dataset");
    assert!(
        e.to_string().contains("/nonexistent/MH_01_easy/mav0"),
        "{e}"
    );
}
