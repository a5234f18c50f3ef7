//! #38: a fleet over Zenoh. The fleet mission (two vehicles, each with its own relocd and PX4
//! model, and a station that is off for 30 s) against its "done when"; and an independent
//! Zenoh peer (`tests/peers/fleet_peer.py`, PyPI's eclipse-zenoh) that decodes relocd's records
//! with its own parser and sends what a stranger might, beside a real vehicle and station.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde_json::Value;

use crate::common;

fn f(v: &Value, path: &str) -> f64 {
    v.pointer(path)
        .and_then(Value::as_f64)
        .unwrap_or_else(|| panic!("{path} in {v}"))
}

fn u(v: &Value, path: &str) -> u64 {
    v.pointer(path)
        .and_then(Value::as_u64)
        .unwrap_or_else(|| panic!("{path} in {v}"))
}

#[test]
fn vehicle_2_joins_vehicle_1s_frame_and_the_station_map_holds_both_and_relocalizes_a_third_flight()
{
    let dir = tempfile::tempdir().expect("tempdir");
    let r = {
        // Two renders, then two daemons, two PX4 models and a station on the wall clock: about
        // a core on average from a cold cache, and the real-time part needs room for bursts
        // (with 0.6 it failed in CI).
        let _cpu = common::cpu(1.5);
        common::sitl_report("missions/fleet.yaml", &dir.path().join("fleet"), &[])
    };
    let fleet = &r["fleet"];
    assert_eq!(fleet["anchor"], 1, "{fleet}");
    // Vehicle 2 joins within 2 s of its first view of vehicle 1's area, and its output then
    // sits on the truth in vehicle 1's frame.
    assert!(f(fleet, "/join_delay_s") <= 2.0, "{fleet}");
    assert!(f(fleet, "/ate_in_anchor_m") <= 0.10, "{fleet}");
    assert_eq!(fleet["false_joins"], 0, "{fleet}");
    assert!(u(fleet, "/record_bytes_max") <= 1536, "{fleet}");
    // One reset_counter step on vehicle 2 (its frame changed once), none on the anchor.
    let v1 = &fleet["per_vehicle"]["v1"];
    let v2 = &fleet["per_vehicle"]["v2"];
    assert_eq!(
        (u(v2, "/reset_steps"), u(v2, "/expected_reset_steps")),
        (1, 1),
        "{v2}"
    );
    assert_eq!(
        (u(v1, "/reset_steps"), u(v1, "/expected_reset_steps")),
        (0, 0),
        "{v1}"
    );
    assert_eq!(r["vehicles"]["v2"]["unflagged_jumps"], 0);
    // Each took the other's keyframes, and fetched features within its budget (2 per second
    // over the 44 s flight, a second's worth at the start).
    for v in [v1, v2] {
        assert!(u(v, "/peer_keyframes") >= 50, "{v}");
        assert!(u(v, "/feature_requests") <= 2 * 44 + 2, "{v}");
        assert_eq!(u(v, "/feature_requests_failed"), 0, "{v}");
        assert!(v["records_dropped"].get("malformed").is_none(), "{v}");
    }
    // The station was off from 8 s to 38 s: started again, it caught up, and its file holds
    // exactly what the vehicles announced, all in the anchor's frame.
    let st = &r["station"];
    assert_eq!(u(st, "/runs"), 2, "{st}");
    assert_eq!(
        u(st, "/map_keyframes"),
        u(st, "/keyframes_announced"),
        "{st}"
    );
    assert_eq!(
        u(st, "/map_keyframes_in_anchor_frame"),
        u(st, "/map_keyframes"),
        "{st}"
    );
    assert!(u(st, "/map_loops") >= 2, "{st}");
    let info = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(["map", "info", "--json"])
        .arg(st["map_file"].as_str().expect("map file"))
        .output()
        .expect("relocd map info");
    assert!(info.status.success(), "{info:?}");
    let info: Value = serde_json::from_slice(&info.stdout).expect("map info JSON");
    assert_eq!(info["keyframes"], st["map_keyframes"], "{info}");
    // A third flight on the station's map relocalizes in it, in the anchor's frame.
    let p = &st["prior_map_flight"];
    assert_eq!(p["map_keyframes_loaded"], st["map_keyframes"], "{p}");
    assert!(f(p, "/relocalized_s") <= 5.0, "{p}");
    assert!(f(p, "/ate_in_map_m") <= 0.10, "{p}");
}

/// A short flight of one vehicle with the fleet on: vehicle 1, listening on `port`.
fn vehicle_mission(dir: &Path, port: u16, credentials: &Path) -> PathBuf {
    let text = format!(
        "name: fleet-peer
camera_rate_hz: 20
scene: {{room_size_m: [8.0, 6.0, 3.0], seed: 1, boxes: 3, pillars: 2}}
trajectory:
  waypoints:
    - {{t_s: 0.0, position_m: [2.0, 3.0, 1.3], yaw_deg: 180}}
    - {{t_s: 4.0, position_m: [2.0, 1.8, 1.3], yaw_deg: 225}}
    - {{t_s: 8.0, position_m: [3.0, 1.5, 1.5], yaw_deg: 270}}
    - {{t_s: 12.0, position_m: [3.4, 3.0, 1.4], yaw_deg: 200}}
    - {{t_s: 16.0, position_m: [2.5, 4.2, 1.4], yaw_deg: 120}}
    - {{t_s: 20.0, position_m: [2.0, 3.2, 1.3], yaw_deg: 180}}
params:
  fleet:
    enabled: true
    vehicle_id: 1
    listen: tcp/127.0.0.1:{port}
    peers: '7,8'
    user: vehicle1
    credentials_file: {}
",
        credentials.display()
    );
    let file = dir.join("fleet-peer.yaml");
    std::fs::write(&file, text).expect("mission");
    file
}

#[test]
fn a_python_zenoh_peer_decodes_relocds_records_and_nothing_it_forges_gets_in() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().expect("tempdir");
    let port = common::free_port();
    let peer_port = common::free_port();
    let credentials = dir.path().join("fleet.credentials");
    std::fs::write(
        &credentials,
        "vehicle1:p1-secret\nvehicle7:p7-secret\nstation:ps-secret\n",
    )
    .expect("credentials");
    std::fs::set_permissions(&credentials, std::fs::Permissions::from_mode(0o600)).expect("chmod");
    let mission = vehicle_mission(dir.path(), port, &credentials);
    let _cpu = common::cpu(1.0);
    let out = dir.path().join("run");
    let sitl = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("sitl")
        .arg(&mission)
        .args(["--autopilot", "standin", "--json", "--out"])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("relocd sitl");
    let peer_json = dir.path().join("peer.json");
    let mut peer = Command::new(common::venv_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/fleet_peer.py"))
        .arg("--connect")
        .arg(format!("tcp/127.0.0.1:{port}"))
        .arg("--listen")
        .arg(format!("tcp/127.0.0.1:{peer_port}"))
        .arg("--credentials")
        .arg(&credentials)
        .arg("--out")
        .arg(&peer_json)
        .stderr(Stdio::piped())
        .spawn()
        .expect("run .venv/bin/python (run ./setup.sh first)");
    // The station takes the vehicle's camera and extrinsic from the parameters the replay
    // wrote for its daemon.
    let vehicle_params = out.join("params.yaml");
    let t = std::time::Instant::now();
    while !vehicle_params.exists() {
        assert!(
            t.elapsed().as_secs() < 300,
            "the replay wrote no params.yaml"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    std::thread::sleep(std::time::Duration::from_millis(200));
    let mut p = relocd_core::params::Params::load(&vehicle_params).expect("vehicle params");
    p.fleet.vehicle_id = 250;
    p.fleet.listen = String::new();
    p.fleet.connect = format!("tcp/127.0.0.1:{port},tcp/127.0.0.1:{peer_port}");
    p.fleet.user = "station".into();
    p.fleet.peers = "1,7,8".into();
    p.fleet.station_write_s = 0.5;
    let station_map = dir.path().join("station.relocd");
    p.map.path = station_map.display().to_string();
    let station_params = dir.path().join("station.yaml");
    std::fs::write(&station_params, p.to_documented_yaml()).expect("station params");
    let station = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .arg("station")
        .arg("--params")
        .arg(&station_params)
        .arg("--state-dir")
        .arg(dir.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("relocd station");
    let peer_status = peer.wait().expect("peer");
    let sitl = {
        let o = sitl.wait_with_output().expect("relocd sitl");
        assert!(o.status.success(), "relocd sitl: {o:?}");
        o
    };
    let _ = Command::new("kill")
        .args(["-TERM", &station.id().to_string()])
        .status();
    let station = station.wait_with_output().expect("station");
    assert!(station.status.success(), "relocd station: {station:?}");
    let mut err = String::new();
    if let Some(mut e) = peer.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut err);
    }
    assert!(peer_status.success(), "fleet_peer.py failed: {err}");
    let seen: Value =
        serde_json::from_str(&std::fs::read_to_string(&peer_json).expect("peer.json")).unwrap();
    let report: Value = serde_json::from_str(
        String::from_utf8_lossy(&sitl.stdout)
            .lines()
            .last()
            .expect("JSON line"),
    )
    .expect("report");
    let st: Value = serde_json::from_str(
        String::from_utf8_lossy(&station.stdout)
            .lines()
            .last()
            .expect("station summary"),
    )
    .expect("station JSON");
    eprintln!("peer: {seen}\nfleet: {}\nstation: {st}", report["fleet"]);

    // The peer read vehicle 1's records with the published layout.
    for k in seen["keyframes"].as_array().expect("keyframes") {
        assert_eq!(
            (k["kind"].as_u64(), k["sender"].as_u64()),
            (Some(1), Some(1)),
            "{k}"
        );
        assert_eq!(k["dim"], 512, "{k}");
        assert_eq!(k["frame"][0], 1, "{k}");
        assert!((f(k, "/descriptor_norm") - 1.0).abs() < 0.01, "{k}");
        assert!((f(k, "/quaternion_norm") - 1.0).abs() < 1e-3, "{k}");
        assert!(u(k, "/bytes") <= 1536, "{k}");
    }
    let features = &seen["features"][0];
    assert!(u(features, "/features") >= 50, "{features}");
    assert_eq!(features["inside"], features["features"], "{features}");
    assert!(u(&seen, "/history_records") >= 3, "{seen}");
    // Without credentials, no link: nothing it put reached the fleet.
    assert_eq!(seen["stranger_peers"], 0, "{seen}");
    assert!(
        u(&seen, "/authenticated_peers") >= 2,
        "vehicle 1 and the station: {seen}"
    );
    // The vehicle took the peer's one valid keyframe and dropped each forgery by its reason.
    let fleet = &report["fleet"];
    assert_eq!(u(fleet, "/peer_keyframes"), 1, "{fleet}");
    let dropped = &fleet["dropped"];
    for word in ["malformed", "oversized", "sender"] {
        assert_eq!(dropped[word], seen["sent"][word], "{word}: {fleet}");
    }
    // The station dropped the same; it left out the peer's keyframe (its camera is not the
    // fleet's), so the loop claimed against it never entered the map.
    let link = &st["link"];
    for word in ["malformed", "oversized", "sender"] {
        assert_eq!(
            link["dropped"][word], seen["sent"][word],
            "station {word}: {st}"
        );
    }
    assert_eq!(st["keyframes_other_camera"], 1, "{st}");
    assert_eq!(st["keyframes"], fleet["keyframes_announced"], "{st}");
    assert_eq!(
        u(&st, "/loops_unplaced") + u(&st, "/loops_rejected"),
        seen["sent"]["wrong_loop"].as_u64().unwrap(),
        "{st}"
    );
    let info = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(["map", "info", "--json"])
        .arg(&station_map)
        .output()
        .expect("relocd map info");
    let info: Value = serde_json::from_slice(&info.stdout).expect("map info JSON");
    assert_eq!(info["keyframes"], st["keyframes"], "{info}");
}

#[test]
fn ten_pairs_of_vehicles_flying_different_rooms_never_join() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Each pair's two renders and two lockstep daemons at once: 502 s of CPU over 290 s alone.
    let _cpu = common::cpu(1.7);
    let out = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args([
            "eval",
            "fleet-negatives",
            "--pairs",
            "10",
            "--json",
            "--out",
        ])
        .arg(dir.path())
        .output()
        .expect("relocd eval fleet-negatives");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_str(text.lines().last().expect("JSON line")).expect("JSON");
    assert_eq!(r["pairs"], 10, "{r}");
    assert_eq!(r["joins"], 0, "{r}");
    // The vehicles did take each other's keyframes and check candidates against them.
    assert!(u(&r, "/peer_keyframes") >= 10 * 2 * 50, "{r}");
    assert!(u(&r, "/feature_requests") >= 10, "{r}");
}
