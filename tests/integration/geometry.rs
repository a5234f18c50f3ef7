//! Loop-pair geometry on real EuRoC stereo keyframes against ground truth, and its behaviour on
//! input that must be rejected or refused.

use crate::common;
use crate::geometry_support;

use std::path::PathBuf;

use geometry_support::euroc_stereo;
use nalgebra::Isometry3;
use relocd_core::params::GeometryParams;
use relocd_flight::geometry::{
    GeometryError, LoopVerdict, RejectReason, StereoFrontend, pose_difference, relative_pose,
};
use relocd_tools::eval::relpose::{self, PairSet};
use relocd_tools::image::read_mono8;

fn data(sub: &str, what: &str) -> Option<PathBuf> {
    match common::shared_data() {
        Some(d) => Some(d.join(sub)),
        None => {
            common::skip_without_shared(what);
            None
        }
    }
}

fn load(dir: &std::path::Path) -> PairSet {
    relpose::load_pairs(dir).unwrap_or_else(|e| panic!("{e}"))
}

/// The revisit pair (about 98 s and 0.41 m apart) and the 0.5 s pair of Kimera-VIO's fixture:
/// both solvers within 8 cm / 2.5° of the Vicon ground truth in poses.csv.
#[test]
fn real_loop_pairs_match_vicon_ground_truth() {
    let Some(dir) = data("euroc/lcd_pairs", "loop-pair accuracy") else {
        return;
    };
    let mut set = load(&dir);
    let imu_gt = dir.join("../V1_01_easy_micro/mav0/state_groundtruth_estimate0/data.csv");
    if let Ok(traj) = relpose::load_euroc_ground_truth(&imu_gt) {
        set.add_imu_truth(&traj);
    }
    assert_eq!(set.positives.len(), 2);
    let report =
        relpose::evaluate(&set, &GeometryParams::default()).unwrap_or_else(|e| panic!("{e}"));
    for r in report.positives() {
        let Some([pt, pr, it, ir]) = r.errors() else {
            panic!("{} -> {} rejected: {:?}", r.a, r.b, r.verdict);
        };
        eprintln!(
            "{} -> {}: PnP {:.1} cm {:.2} deg, 3-D-3-D {:.1} cm {:.2} deg (Vicon); counts {:?}",
            r.a,
            r.b,
            pt * 100.0,
            pr,
            it * 100.0,
            ir,
            r.verdict.counts()
        );
        assert!(pt < 0.08 && pr < 2.5, "PnP error {pt} m {pr} deg");
        assert!(it < 0.08 && ir < 2.5, "3-D-3-D error {it} m {ir} deg");
        // The truth's bodies are really apart: the estimate is not identity by luck.
        assert!(r.truth_a_from_b.translation.vector.norm() > 0.3);
        if let Some([pt, pr, it, ir]) = r.imu_errors() {
            eprintln!(
                "    vs the IMU-frame ground truth: PnP {:.1} cm {:.2} deg, 3-D-3-D {:.1} cm {:.2} deg",
                pt * 100.0,
                pr,
                it * 100.0,
                ir
            );
            assert!(pt < 0.04 && pr < 1.0 && it < 0.04 && ir < 1.0);
        }
    }
}

/// The check works both ways round: B against A gives the inverse pose.
#[test]
fn real_loop_pairs_reversed_give_the_inverse_pose() {
    let Some(dir) = data("euroc/lcd_pairs", "reversed loop pairs") else {
        return;
    };
    let set = load(&dir);
    let params = GeometryParams::default();
    let mut frontend =
        StereoFrontend::new(&set.calibration, &params).unwrap_or_else(|e| panic!("{e}"));
    let features: Vec<_> = set
        .frames
        .iter()
        .map(|f| {
            frontend
                .keyframe_features(&f.left, &f.right, f.width, f.height)
                .unwrap_or_else(|e| panic!("{e}"))
        })
        .collect();
    for &(i, j) in &set.positives {
        let forward =
            relative_pose(&features[i], &features[j], &params).unwrap_or_else(|e| panic!("{e}"));
        let backward =
            relative_pose(&features[j], &features[i], &params).unwrap_or_else(|e| panic!("{e}"));
        let (
            LoopVerdict::Accepted { a_from_b: ab, .. },
            LoopVerdict::Accepted { a_from_b: ba, .. },
        ) = (&forward, &backward)
        else {
            panic!("{forward:?}\n{backward:?}");
        };
        let truth = set.frames[j].world_from_body.inverse() * set.frames[i].world_from_body;
        let (t, deg) = pose_difference(ba, &truth);
        let (ct, cdeg) = pose_difference(&ab.inverse(), ba);
        eprintln!(
            "{} -> {}: {:.1} cm {:.2} deg from truth; {:.1} cm {:.2} deg from the inverted forward pose",
            set.frames[j].name,
            set.frames[i].name,
            t * 100.0,
            deg,
            ct * 100.0,
            cdeg
        );
        assert!(t < 0.08 && deg < 2.5);
        assert!(ct < 0.05 && cdeg < 1.0);
    }
}

/// Every ordered combination of keyframes from the two different places is rejected.
#[test]
fn non_matching_real_pairs_are_rejected() {
    let Some(dir) = data("euroc/lcd_pairs", "negative pairs") else {
        return;
    };
    let set = load(&dir);
    assert_eq!(set.negatives.len(), 8);
    let report =
        relpose::evaluate(&set, &GeometryParams::default()).unwrap_or_else(|e| panic!("{e}"));
    for r in report.results.iter().filter(|r| !r.positive) {
        eprintln!("{} -> {}: {:?}", r.a, r.b, r.verdict);
        assert!(!r.verdict.is_accepted(), "{} -> {} accepted", r.a, r.b);
    }
    assert_eq!(report.false_accepts(), 0);
}

/// V1_01's first seconds are static: every pair of its keyframes gives identity.
#[test]
fn static_frames_give_identity() {
    let Some(dir) = data("euroc/V1_01_easy_micro", "static identity") else {
        return;
    };
    let set = load(&dir);
    assert_eq!(set.frames.len(), 4);
    assert_eq!(set.positives.len(), 6);
    let report =
        relpose::evaluate(&set, &GeometryParams::default()).unwrap_or_else(|e| panic!("{e}"));
    for r in report.positives() {
        let LoopVerdict::Accepted { pnp, icp, .. } = &r.verdict else {
            panic!("{} -> {} rejected: {:?}", r.a, r.b, r.verdict);
        };
        for (name, sol) in [("PnP", &pnp.a_from_b), ("3-D-3-D", &icp.a_from_b)] {
            let (t, deg) = pose_difference(sol, &Isometry3::identity());
            eprintln!(
                "{} -> {} {name}: {:.2} cm {:.3} deg from identity",
                r.a,
                r.b,
                t * 100.0,
                deg
            );
            assert!(t < 0.01 && deg < 0.2, "{name} {t} m {deg} deg");
        }
    }
}

/// What a keyframe keeps stays within the end-to-end budget (64 KB on average) and has depth.
#[test]
fn keyframe_features_are_compact_and_have_depth() {
    let Some(dir) = data("euroc/lcd_pairs", "keyframe size") else {
        return;
    };
    let set = load(&dir);
    let params = GeometryParams::default();
    let mut frontend =
        StereoFrontend::new(&set.calibration, &params).unwrap_or_else(|e| panic!("{e}"));
    for f in &set.frames {
        let kf = frontend
            .keyframe_features(&f.left, &f.right, f.width, f.height)
            .unwrap_or_else(|e| panic!("{e}"));
        eprintln!(
            "{}: {} features, {} with depth, {} bytes",
            f.name,
            kf.len(),
            kf.with_depth(),
            kf.stored_bytes()
        );
        assert!(kf.len() <= params.orb_features as usize && kf.len() > 500);
        assert!(kf.stored_bytes() <= 64 * 1024);
        assert!(kf.with_depth() > 200);
        // Depths of an indoor room: between 0.3 m and 30 m.
        assert!(
            kf.depths_m()
                .iter()
                .filter(|d| d.is_finite())
                .all(|d| *d > 0.3 && *d < 30.0)
        );
    }
}

fn frontend() -> StereoFrontend {
    StereoFrontend::new(&euroc_stereo(), &GeometryParams::default())
        .unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn contradictory_disparity_limits_are_refused() {
    let params = GeometryParams {
        min_disparity_px: 50.0,
        max_disparity_px: 40.0,
        ..GeometryParams::default()
    };
    match StereoFrontend::new(&euroc_stereo(), &params) {
        Err(e @ GeometryError::Params(_)) => {
            assert!(e.to_string().contains("min_disparity_px"), "{e}")
        }
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("accepted min_disparity_px > max_disparity_px"),
    }
    let mut fe = frontend();
    assert!(matches!(
        fe.set_params(&params),
        Err(GeometryError::Params(_))
    ));
}

#[test]
fn black_frames_are_rejected() {
    let mut fe = frontend();
    let black = vec![0u8; 752 * 480];
    let a = fe
        .keyframe_features(&black, &black, 752, 480)
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(a.is_empty());
    let v = relative_pose(&a, &a, &GeometryParams::default()).unwrap_or_else(|e| panic!("{e}"));
    assert!(
        matches!(
            v,
            LoopVerdict::Rejected {
                reason: RejectReason::TooFewFeatures,
                ..
            }
        ),
        "{v:?}"
    );
}

#[test]
fn textureless_frames_are_rejected() {
    let mut fe = frontend();
    // A smooth horizontal ramp: no corners anywhere.
    let ramp: Vec<u8> = (0..480)
        .flat_map(|_| (0..752).map(|x| (x / 3) as u8))
        .collect();
    let grey = vec![128u8; 752 * 480];
    let params = GeometryParams::default();
    for img in [&ramp, &grey] {
        let a = fe
            .keyframe_features(img, img, 752, 480)
            .unwrap_or_else(|e| panic!("{e}"));
        let v = relative_pose(&a, &a, &params).unwrap_or_else(|e| panic!("{e}"));
        assert!(!v.is_accepted(), "{v:?}");
    }
}

#[test]
fn mismatched_image_sizes_are_errors() {
    let mut fe = frontend();
    let img = vec![0u8; 752 * 480];
    let small = vec![0u8; 640 * 480];
    match fe.keyframe_features(&small, &small, 640, 480) {
        Err(e @ GeometryError::ImageSize { .. }) => {
            assert!(e.to_string().contains("752x480"), "{e}")
        }
        other => panic!("{other:?}"),
    }
    match fe.keyframe_features(&img, &small, 752, 480) {
        Err(e @ GeometryError::ImageBytes { which: "right", .. }) => {
            assert!(e.to_string().contains("right"), "{e}")
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn broken_calibration_in_a_pair_folder_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    std::fs::write(dir.path().join("poses.csv"), "match1,0,1,1,0,0,0,0,0,0\n")
        .unwrap_or_else(|e| panic!("{e}"));
    let err = relpose::load_pairs(dir.path())
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(err.contains("sensorLeft.yaml"), "{err}");
    std::fs::write(
        dir.path().join("sensorLeft.yaml"),
        "%YAML:1.0\nresolution: [752, 480]\n",
    )
    .unwrap_or_else(|e| panic!("{e}"));
    std::fs::write(dir.path().join("sensorRight.yaml"), "%YAML:1.0\n")
        .unwrap_or_else(|e| panic!("{e}"));
    let err = relpose::load_pairs(dir.path())
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        err.contains("sensorLeft.yaml") && err.contains("T_BS") && err.contains("missing"),
        "{err}"
    );
}

#[test]
fn corrupt_image_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let file = dir.path().join("left_img_0.png");
    std::fs::write(&file, b"\x89PNG\r\n\x1a\nthis is not a png").unwrap_or_else(|e| panic!("{e}"));
    let err = read_mono8(&file)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        err.contains("left_img_0.png") && err.contains("cannot decode"),
        "{err}"
    );
}

#[test]
fn inconsistent_stored_features_are_refused() {
    let cam = frontend().camera().clone();
    let r = relocd_flight::geometry::KeyframeFeatures::from_parts(
        cam.clone(),
        vec![[1.0, 1.0]],
        vec![],
        vec![f32::NAN],
    );
    assert!(matches!(r, Err(GeometryError::Features(_))));
    let r = relocd_flight::geometry::KeyframeFeatures::from_parts(
        cam,
        vec![[800.0, 1.0]],
        vec![[0; 32]],
        vec![2.0],
    );
    assert!(matches!(r, Err(GeometryError::Features(_))));
}

/// `relocd eval relpose --json` ends with one JSON object carrying the keys.
#[test]
fn eval_command_prints_the_json_keys() {
    let Some(dir) = data("euroc/lcd_pairs", "eval relpose command") else {
        return;
    };
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(["eval", "relpose", "--pairs"])
        .arg(&dir)
        .arg("--json")
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().last().unwrap_or_default();
    let v: serde_json::Value = serde_json::from_str(last).unwrap_or_else(|e| panic!("{e}: {last}"));
    assert_eq!(v["pairs"], 2);
    assert_eq!(v["negatives"], 8);
    assert_eq!(v["false_accepts"], 0);
    assert!(
        v["max_translation_error_m"]
            .as_f64()
            .is_some_and(|x| x > 0.0 && x < 0.08)
    );
    assert!(
        v["max_rotation_error_deg"]
            .as_f64()
            .is_some_and(|x| x > 0.0 && x < 2.5)
    );
}

/// `relocd bench keyframe --json` times what one keyframe costs and says what it is made of,
/// including the library kernels inside it.
#[test]
fn bench_keyframe_prints_ms_per_keyframe_as_the_sum_of_its_parts() {
    let Some(dir) = data("euroc/lcd_pairs", "bench keyframe command") else {
        return;
    };
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_relocd"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["bench", "keyframe", "--rounds", "1", "--pairs"])
        .arg(&dir)
        .arg("--json")
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().last().unwrap_or_default();
    let v: serde_json::Value = serde_json::from_str(last).unwrap_or_else(|e| panic!("{e}: {last}"));
    assert_eq!(v["keyframes"], 2);
    let part = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("{k}: {v}"));
    for k in ["descriptor_ms", "features_ms", "check_ms"] {
        assert!(part(k) > 0.0, "{k}: {v}");
    }
    let sum = part("descriptor_ms") + part("features_ms") + part("check_ms");
    assert!((part("ms_per_keyframe") - sum).abs() < 1e-6, "{v}");
    // The library kernels, timed apart: each ran, and the total is their sum.
    let kernels = ["rectify_ms", "pyramid_ms", "fast_ms", "blur_ms"].map(|k| {
        v["kernels"][k]
            .as_f64()
            .filter(|x| *x > 0.0)
            .unwrap_or_else(|| panic!("kernels.{k}: {v}"))
    });
    assert!(part("network_ms") > 0.0, "{v}");
    let floor = part("network_ms") + kernels.iter().sum::<f64>();
    assert!((part("library_kernels_ms") - floor).abs() < 1e-6, "{v}");
}
