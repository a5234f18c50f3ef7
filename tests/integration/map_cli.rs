//! `relocd map info` and `relocd map check` on real map files (#18 groundwork).

use std::process::Command;

use nalgebra::Isometry3;
use relocd_flight::geometry::{KeyframeFeatures, RectifiedCamera};
use relocd_flight::map_store::{MapKeyframe, MapStore, MapWorld, WorldCorrection, WriteBatch};
use serde_json::Value;

fn camera() -> RectifiedCamera {
    RectifiedCamera {
        width_px: 640,
        height_px: 480,
        f_px: 400.0,
        cx_px: 320.0,
        cy_px: 240.0,
        baseline_m: 0.1,
        body_from_cam: Isometry3::identity(),
    }
}

fn map_with(path: &std::path::Path, n: u64) {
    let mut m = MapStore::create(path, "model-a", &camera()).expect("create");
    let keyframes: Vec<MapKeyframe> = (0..n)
        .map(|id| MapKeyframe {
            id,
            t_ns: id as i64 * 500_000_000,
            world: (id % 2) as u32,
            world_from_body: Isometry3::translation(id as f64, 0.0, 1.0),
            descriptor: vec![0.044; 512],
            features: KeyframeFeatures::from_parts(
                camera(),
                vec![[10.0, 20.0]; 50],
                vec![[7u8; 32]; 50],
                vec![2.0; 50],
            )
            .expect("features"),
        })
        .collect();
    let batch = WriteBatch {
        keyframes,
        ..WriteBatch::default()
    };
    m.write(&batch).expect("write");
}

fn relocd(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(args)
        .output()
        .expect("run relocd")
}

#[test]
fn info_counts_and_check_passes_a_good_map_and_names_a_broken_one() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("flight.relocd");
    map_with(&path, 9);
    let file = path.to_str().expect("path");
    let out = relocd(&["map", "info", file, "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info: Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(info["keyframes"], 9);
    assert_eq!(info["worlds"], 2);
    assert_eq!(info["model_sha256"], "model-a");
    assert_eq!(info["last_t_ns"], 4_000_000_000i64);
    let out = relocd(&["map", "check", file]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("ok (9 keyframes)"));

    // Half a file: refused with the file named, and not modified.
    let bytes = std::fs::read(&path).expect("read");
    let half = dir.path().join("half.relocd");
    std::fs::write(&half, &bytes[..bytes.len() / 2]).expect("write");
    let out = relocd(&["map", "check", half.to_str().expect("path"), "--json"]);
    assert!(!out.status.success());
    let verdict: Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(verdict["ok"], false);
    assert!(
        verdict["detail"]
            .as_str()
            .unwrap_or("")
            .contains("half.relocd"),
        "{verdict}"
    );
    assert_eq!(
        std::fs::read(&half).expect("read"),
        &bytes[..bytes.len() / 2]
    );
}

#[test]
fn export_writes_each_world_in_its_own_frame_and_the_joined_ones_in_the_map_frame() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("flight.relocd");
    map_with(&path, 9);
    // World 1 joined world 0, 10 m east of it; world 2 (no keyframes) stays alone.
    let mut m = MapStore::open_header(&path, true).expect("open");
    let world = |id: u32| MapWorld {
        id,
        flight: 1,
        t_ns: 0,
        cause: "start".to_string(),
        reference: id,
        ref_from_world: Isometry3::identity(),
    };
    let batch = WriteBatch {
        worlds: vec![world(0), world(1), world(2)],
        world_corrections: vec![WorldCorrection {
            world: 1,
            reference: 0,
            ref_from_world: Isometry3::translation(10.0, 0.0, 0.0),
        }],
        ..WriteBatch::default()
    };
    m.write(&batch).expect("write");
    drop(m);
    let out_dir = dir.path().join("tum");
    let out = relocd(&[
        "map",
        "export",
        path.to_str().expect("path"),
        "--tum",
        out_dir.to_str().expect("path"),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let files: Vec<(String, u64)> = v["files"]
        .as_array()
        .expect("files")
        .iter()
        .map(|f| {
            let name = f["file"]
                .as_str()
                .unwrap_or("")
                .rsplit('/')
                .next()
                .unwrap_or("");
            (name.to_string(), f["keyframes"].as_u64().unwrap_or(0))
        })
        .collect();
    assert_eq!(
        files,
        vec![
            ("world_0.tum".to_string(), 5),
            ("world_0_map.tum".to_string(), 5),
            ("world_1.tum".to_string(), 4),
            ("world_1_map.tum".to_string(), 4),
        ]
    );
    // Keyframe 1 sits at x = 1 m in world 1, so at 11 m in the map frame.
    let tum = std::fs::read_to_string(out_dir.join("world_1_map.tum")).expect("read");
    let first: Vec<f64> = tum
        .lines()
        .find(|l| !l.starts_with('#'))
        .expect("a pose")
        .split_whitespace()
        .map(|x| x.parse().expect("number"))
        .collect();
    assert!((first[0] - 0.5).abs() < 1e-9, "{first:?}");
    assert!((first[1] - 11.0).abs() < 1e-9, "{first:?}");
    let info: Value = serde_json::from_slice(
        &relocd(&["map", "info", path.to_str().expect("path"), "--json"]).stdout,
    )
    .expect("JSON");
    assert_eq!(info["keyframes_in_map"], 9);
    assert_eq!(info["worlds"], 3);
}

#[test]
fn a_map_path_that_is_a_folder_or_a_device_is_named_for_what_it_is() {
    // #37: both were reported as "does not exist".
    let dir = tempfile::tempdir().expect("tmp");
    let folder = dir.path().to_str().expect("path");
    for (path, kind) in [
        (folder, "is a folder"),
        ("/dev/zero", "is a character device"),
    ] {
        let out = relocd(&["map", "info", path]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{path}");
        assert!(
            err.contains(path) && err.contains(kind) && !err.contains("does not exist"),
            "{path}: {err}"
        );
    }
    let missing = dir.path().join("none.relocd");
    let out = relocd(&["map", "info", missing.to_str().expect("path")]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("does not exist"));
}

/// #39: `relocd map compact` keeps one keyframe of each covered view and every loop end, in a
/// file that still checks; a damaged map is refused untouched.
#[test]
fn compact_removes_covered_keyframes_and_refuses_a_damaged_map() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("circling.relocd");
    // 40 keyframes 7 cm apart facing one way (no two kept ones exactly 0.3 m apart), keyframe
    // 5 in world 1 and the others in world 0, and one loop between the worlds (30 → 5), the
    // join's evidence.
    let mut m = MapStore::create(&path, "model-a", &camera()).expect("create");
    let keyframes: Vec<MapKeyframe> = (0..40u64)
        .map(|id| MapKeyframe {
            id,
            t_ns: id as i64 * 100_000_000,
            world: u32::from(id == 5),
            world_from_body: Isometry3::translation(id as f64 * 0.07, 0.0, 1.0),
            descriptor: vec![0.044; 512],
            features: KeyframeFeatures::from_parts(
                camera(),
                vec![[10.0, 20.0]; 300],
                vec![[7u8; 32]; 300],
                vec![2.0; 300],
            )
            .expect("features"),
        })
        .collect();
    let batch = WriteBatch {
        keyframes,
        loops: vec![relocd_flight::map_store::MapLoop {
            query: 30,
            matched: 5,
            query_from_matched: Isometry3::identity(),
            inliers: 40,
            switch: Some(1.0),
        }],
        ..WriteBatch::default()
    };
    m.write(&batch).expect("write");
    drop(m);
    let file = path.to_str().expect("path");
    let out = relocd(&["map", "compact", file, "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(r["keyframes_before"], 40);
    // The default rule (0.3 m): the loop's two ends (5 in world 1, 30), then newest first in
    // world 0 each one at least 0.3 m from all kept before it (39, 25, 20, 15, 10, 4).
    let after = r["keyframes_after"].as_u64().expect("after");
    assert_eq!(after, 8, "{r}");
    assert_eq!(r["pinned"], 2);
    assert!(
        r["file_bytes_after"].as_u64() < r["file_bytes_before"].as_u64(),
        "{r}"
    );
    let info: Value =
        serde_json::from_slice(&relocd(&["map", "info", file, "--json"]).stdout).expect("JSON");
    assert_eq!(info["keyframes"], after);
    assert_eq!(info["loops"], 1);
    let kept: Vec<u64> = MapStore::open_read_only(&path)
        .expect("open")
        .keyframes()
        .expect("keyframes")
        .iter()
        .map(|k| k.id)
        .collect();
    assert!(kept.contains(&5) && kept.contains(&30), "{kept:?}");
    assert!(relocd(&["map", "check", file]).status.success());

    let bytes = std::fs::read(&path).expect("read");
    let half = dir.path().join("half.relocd");
    std::fs::write(&half, &bytes[..bytes.len() / 2]).expect("write");
    let out = relocd(&["map", "compact", half.to_str().expect("path")]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("half.relocd"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        std::fs::read(&half).expect("read"),
        &bytes[..bytes.len() / 2]
    );
}
