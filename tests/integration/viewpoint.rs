//! The viewpoint sweep's fast subset: one rendered room flown at 0° and 30° after a kidnap, and
//! two revisits of rooms never seen, each through a real `relocd run` (iceoryx2 in, MAVLink to
//! the pymavlink stand-in). The 30° revisit merges under the relocalisation rule and does not
//! under the paper's rule alone. Needs ./setup.sh (textures, model, .venv). The full sweep and
//! its figures: docs/viewpoint.md.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

use crate::common;

/// Runs the sweep with its own render cache under `out`: the tests run in parallel, and the
/// shared cache is written without a lock (one test read a PNG another was still writing).
fn sweep(out: &Path, args: &[&str]) -> Value {
    let output = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["eval", "viewpoint", "--seed", "1", "--json", "--out"])
        .arg(out)
        .arg("--cache")
        .arg(out.join("cache"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run relocd eval viewpoint");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "relocd eval viewpoint failed: {}\n{stdout}\n{}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    eprintln!("{stdout}");
    serde_json::from_str(stdout.lines().last().expect("a JSON line")).expect("JSON report")
}

fn angle(r: &Value, deg: f64) -> &Value {
    r["angles"]
        .as_array()
        .expect("angles")
        .iter()
        .find(|a| a["angle_deg"].as_f64() == Some(deg))
        .unwrap_or_else(|| panic!("angle {deg} in {r}"))
}

#[test]
fn a_turned_revisit_merges_and_an_unseen_room_does_not() {
    // Renders and two replays: 52 s of CPU over 42 s alone.
    let _cpu = common::cpu(1.3);
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("sweep");
    let r = sweep(
        &out,
        &["--rooms", "1", "--negatives", "2", "--angles", "0,30"],
    );
    for deg in [0.0, 30.0] {
        let a = angle(&r, deg);
        assert_eq!(a["scenarios"], 1, "{a}");
        assert_eq!(a["merged"], 1, "the {deg}° revisit merged: {a}");
        assert_eq!(a["false_merges"], 0, "{a}");
        assert!(
            a["recall_at_5"].as_f64().is_some_and(|x| x > 0.5),
            "the revisit's keyframes find the first pass: {a}"
        );
    }
    let n = &r["negatives"];
    assert_eq!(n["scenarios"], 2, "{n}");
    assert_eq!(n["false_merges"], 0, "an unseen room joined the map: {n}");
    let scenarios = r["scenarios"].as_array().expect("scenarios");
    assert_eq!(scenarios.len(), 4);
    for s in scenarios {
        // The overlap sees the first pass's place in every positive's revisit, never in a
        // negative's.
        let negative = s["negative"].as_bool().expect("negative");
        assert_eq!(s["first_revisit_s"].is_null(), negative, "{s}");
        assert_eq!(s["merged_s"].is_null(), negative, "{s}");
        if !negative {
            assert!(
                s["merge_error_m"].as_f64().is_some_and(|e| e <= 0.3),
                "merge within 0.3 m of the truth: {s}"
            );
        }
    }
    assert!(
        r["cost"]["verifications_per_keyframe"]
            .as_f64()
            .is_some_and(|v| v > 0.0)
    );
    assert!(out.join("viewpoint.png").is_file());
    assert!(out.join("viewpoint.json").is_file());
    assert!(out.join("scenarios/room0-30deg/report.json").is_file());

    // The paper's rule alone (an absolute threshold with three agreeing queries, a join on the
    // first loop) does not recover the 30° kidnap: that is what the relocalisation rule adds.
    let before = sweep(
        &dir.path().join("paper"),
        &[
            "--rooms",
            "1",
            "--negatives",
            "0",
            "--angles",
            "30",
            "--params",
            "params/paper_policy.yaml",
        ],
    );
    assert_eq!(angle(&before, 30.0)["merged"], 0, "{before}");
}

/// The same room revisited with the heading turned 45°: the turned views
/// (`geometry.turn_yaw_deg`, `turn_yaw_inner_deg`) verify its first revisit keyframes, which
/// the plain check rejects as foreshortened (measured: 0.25 s after the first revisit with them,
/// 1.75 s without). Both runs hold the join bound at 0.2 m, so that the first two agreeing
/// loops join and the delay is the checks' alone (at the default 0.3 m this room waits for
/// loops that reach further: 1.25 s).
#[test]
fn turned_views_verify_an_oblique_revisit_early() {
    // 17 s of CPU over 13 s alone.
    let _cpu = common::cpu(1.3);
    let dir = tempfile::tempdir().expect("tempdir");
    let with_turns = dir.path().join("turns.yaml");
    std::fs::write(&with_turns, "pose_graph:\n  merge_min_support_m: 0.2\n").expect("write params");
    let args = ["--rooms", "1", "--negatives", "0", "--angles", "45"];
    let delay = |r: &Value| {
        let s = &r["scenarios"][0];
        assert_eq!(s["false_merge"], false, "{s}");
        s["merge_delay_s"]
            .as_f64()
            .unwrap_or_else(|| panic!("the 45° revisit merged: {s}"))
    };
    let with = delay(&sweep(
        &dir.path().join("turned"),
        &[
            &args[..],
            &["--params", with_turns.to_str().expect("utf-8 path")],
        ]
        .concat(),
    ));
    let no_turns = dir.path().join("no_turns.yaml");
    std::fs::write(
        &no_turns,
        "pose_graph:\n  merge_min_support_m: 0.2\ngeometry:\n  turn_yaw_deg: 0.0\n  turn_yaw_inner_deg: 0.0\n",
    )
    .expect("write params");
    let without = delay(&sweep(
        &dir.path().join("plain"),
        &[
            &args[..],
            &["--params", no_turns.to_str().expect("utf-8 path")],
        ]
        .concat(),
    ));
    assert!(
        with <= 0.5,
        "with turned views: {with} s after the first revisit"
    );
    assert!(without > with + 1.0, "without: {without} s, with: {with} s");
}
