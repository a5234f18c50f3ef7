//! The synthetic stereo sequence: deterministic per seed, metrically right (stereo depth of a
//! rendered wall, relative poses recovered by the geometry stage against the renderer's exact
//! ground truth). Needs the textures that ./setup.sh extracts into build/textures.

use std::path::Path;

use nalgebra::{Isometry3, Vector3};
use relocd_core::mission::Mission;
use relocd_core::params::Params;
use relocd_flight::geometry::calibration::StereoCalibration;
use relocd_flight::geometry::{KeyframeFeatures, StereoFrontend};
use relocd_flight::geometry::{LoopVerdict, pose_difference, relative_pose};
use relocd_tools::dataset::AslWriter;
use relocd_tools::sitl::flight::flu_from_imu;
use relocd_tools::sitl::render::{
    NoiseSpec, Scene, default_texture_dir, euroc_cameras, render_sequence,
};
use relocd_tools::sitl::sequence::prepare_sequence;

fn mission(extra: &str) -> Mission {
    let text = format!(
        "name: test\nscene: {{room_size_m: [8.0, 6.0, 3.0], seed: 1, boxes: 0, pillars: 0}}\n\
         trajectory:\n  waypoints:\n    - {{t_s: 0.0, position_m: [2.0, 3.0, 1.5], yaw_deg: 180}}\n    - {{t_s: 0.15, position_m: [2.1, 3.0, 1.5], yaw_deg: 185}}\n{extra}"
    );
    Mission::parse(&text, Path::new("test.yaml")).expect("test mission")
}

fn pngs(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for cam in ["cam0", "cam1"] {
        let d = dir.join("mav0").join(cam).join("data");
        let mut names: Vec<_> = std::fs::read_dir(&d)
            .expect("data dir")
            .flatten()
            .map(|e| e.path())
            .collect();
        names.sort();
        for n in names {
            out.push((
                n.file_name()
                    .map(|f| f.to_string_lossy().to_string())
                    .unwrap_or_default(),
                std::fs::read(&n).expect("png"),
            ));
        }
    }
    out
}

#[test]
fn same_seed_gives_identical_pngs_and_other_seeds_differ() {
    let textures = default_texture_dir();
    let dirs: Vec<_> = (0..3).map(|_| tempfile::tempdir().expect("tmp")).collect();
    render_sequence(&mission(""), &textures, dirs[0].path(), None).expect("render 1");
    render_sequence(&mission(""), &textures, dirs[1].path(), None).expect("render 2");
    render_sequence(
        &mission("render: {seed: 2}\n"),
        &textures,
        dirs[2].path(),
        None,
    )
    .expect("render 3");
    let (a, b, c) = (
        pngs(dirs[0].path()),
        pngs(dirs[1].path()),
        pngs(dirs[2].path()),
    );
    assert_eq!(a.len(), 8, "4 stereo frames at 20 Hz over 0.15 s");
    assert!(a == b, "the same seed must give byte-identical PNGs");
    assert_eq!(
        a.iter().map(|x| &x.0).collect::<Vec<_>>(),
        c.iter().map(|x| &x.0).collect::<Vec<_>>()
    );
    assert!(
        a.iter().zip(&c).all(|(x, y)| x.1 != y.1),
        "another noise seed must change every image"
    );
    // The EuRoC layout is complete.
    for f in [
        "mav0/cam0/data.csv",
        "mav0/cam1/sensor.yaml",
        "mav0/state_groundtruth_estimate0/data.csv",
        "mav0/body.yaml",
    ] {
        assert!(dirs[0].path().join(f).is_file(), "{f} missing");
    }
    let sensor =
        std::fs::read_to_string(dirs[0].path().join("mav0/cam0/sensor.yaml")).expect("yaml");
    assert!(sensor.starts_with("%YAML:1.0"));
}

/// Renders a stereo pair for a vehicle (FLU) pose and extracts its keyframe features.
fn keyframe(
    scene: &Scene,
    frontend: &mut StereoFrontend,
    vehicle: &Isometry3<f64>,
    frame: u64,
    std_dn: f64,
    noise_seed: u64,
) -> (KeyframeFeatures, Isometry3<f64>) {
    let cams = euroc_cameras(20.0);
    let body = vehicle * flu_from_imu();
    let noise = NoiseSpec {
        seed: noise_seed,
        std_dn,
        exposure_jitter: 0.0,
    };
    let left = scene.render(&cams[0], &body, &noise, frame, 0);
    let right = scene.render(&cams[1], &body, &noise, frame, 1);
    let kf = frontend
        .keyframe_features(&left, &right, 752, 480)
        .expect("features");
    (kf, body)
}

fn rig(dir: &Path) -> (StereoFrontend, Params) {
    let cams = euroc_cameras(20.0);
    AslWriter::create(dir, &cams).expect("sensor files");
    let calib = StereoCalibration::from_euroc_files(
        &dir.join("mav0/cam0/sensor.yaml"),
        &dir.join("mav0/cam1/sensor.yaml"),
    )
    .expect("calibration of the rendered rig");
    let params = Params::default();
    (
        StereoFrontend::new(&calib, &params.geometry).expect("frontend"),
        params,
    )
}

#[test]
fn stereo_depth_of_a_rendered_wall_matches_its_distance() {
    let m = mission("");
    let scene = Scene::build(&m, &default_texture_dir(), &[]).expect("scene");
    let dir = tempfile::tempdir().expect("tmp");
    let (mut frontend, _) = rig(dir.path());
    // 2 m in front of the west wall (x = 0), facing it.
    let vehicle = Isometry3::new(
        Vector3::new(2.0, 3.0, 1.5),
        Vector3::z() * std::f64::consts::PI,
    );
    let (kf, body) = keyframe(&scene, &mut frontend, &vehicle, 0, 1.5, 3);
    let signed: Vec<f64> = (0..kf.len())
        .filter_map(|i| kf.point_cam_m(i))
        .map(|p| (body * kf.camera().body_from_cam * nalgebra::Point3::from(p)).x)
        .collect();
    eprintln!(
        "signed mean x {:.4} m",
        signed.iter().sum::<f64>() / signed.len() as f64
    );
    let mut wall_x: Vec<f64> = signed.iter().map(|x| x.abs()).collect();
    assert!(wall_x.len() > 200, "only {} stereo points", wall_x.len());
    wall_x.sort_by(f64::total_cmp);
    let (median, p90) = (wall_x[wall_x.len() / 2], wall_x[wall_x.len() * 9 / 10]);
    eprintln!(
        "wall points {}: |x| median {:.4} m, p90 {:.4} m",
        wall_x.len(),
        median,
        p90
    );
    // Measured: median 1.8 mm, p90 6.1 mm.
    assert!(
        median < 0.004 && p90 < 0.012,
        "the wall is at x = 0: median {median}, p90 {p90}"
    );
}

/// PnP (the accepted pose) and 3-D–3-D (the check) errors, in m and degrees.
struct PairErrors {
    pnp: (f64, f64),
    check: (f64, f64),
}

/// Renders keyframe A at `a_vehicle` and, for each noise seed, each case's keyframe B (moved by
/// (dx, dy) m in the world and turned by dyaw degrees), and compares the geometry stage's
/// relative pose with the renderer's exact one. Every pair must be accepted.
fn rendered_pair_errors(
    scene: &Scene,
    a_vehicle: &Isometry3<f64>,
    cases: &[(f64, f64, f64)],
    noise_seeds: std::ops::Range<u64>,
) -> Vec<PairErrors> {
    const STD_DN: f64 = 1.5;
    let dir = tempfile::tempdir().expect("tmp");
    let (mut frontend, params) = rig(dir.path());
    let mut out = Vec::new();
    for seed in noise_seeds {
        let (a, a_body) = keyframe(scene, &mut frontend, a_vehicle, 0, STD_DN, seed);
        for (k, (dx, dy, dyaw)) in cases.iter().enumerate() {
            let b_vehicle = Isometry3::from_parts(
                nalgebra::Translation3::from(
                    a_vehicle.translation.vector + Vector3::new(*dx, *dy, 0.0),
                ),
                nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), dyaw.to_radians())
                    * a_vehicle.rotation,
            );
            let (b, b_body) =
                keyframe(scene, &mut frontend, &b_vehicle, k as u64 + 1, STD_DN, seed);
            let truth = a_body.inverse() * b_body;
            match relative_pose(&a, &b, &params.geometry).expect("geometry") {
                LoopVerdict::Accepted {
                    a_from_b, pnp, icp, ..
                } => {
                    let e = PairErrors {
                        pnp: pose_difference(&a_from_b, &truth),
                        check: pose_difference(&icp.a_from_b, &truth),
                    };
                    eprintln!(
                        "seed {seed} case {k}: PnP {:.2} cm {:.3} deg ({} inliers), 3-D-3-D {:.2} cm {:.3} deg ({} inliers)",
                        e.pnp.0 * 100.0,
                        e.pnp.1,
                        pnp.inliers,
                        e.check.0 * 100.0,
                        e.check.1,
                        icp.inliers
                    );
                    out.push(e);
                }
                LoopVerdict::Rejected { reason, counts } => {
                    panic!("seed {seed} case {k} rejected: {reason:?} {counts:?}")
                }
            }
        }
    }
    out
}

/// The bound for the accepted pose, for every pair; the 3-D–3-D check solver, which
/// uses both keyframes' noisier depths, gets a looser one.
const EVERY_M: f64 = 0.01;
const EVERY_DEG: f64 = 0.2;
const CHECK_M: f64 = 0.015;
const CHECK_DEG: f64 = 0.3;

fn assert_within_bounds(errors: &[PairErrors], what: &str) {
    let worst = |f: fn(&PairErrors) -> f64| errors.iter().map(f).fold(0.0, f64::max);
    let mut pnp_m: Vec<f64> = errors.iter().map(|e| e.pnp.0).collect();
    pnp_m.sort_by(f64::total_cmp);
    eprintln!(
        "{what}, {} pairs: PnP median {:.2} cm, worst {:.2} cm / {:.3} deg; 3-D-3-D worst {:.2} cm / {:.3} deg",
        errors.len(),
        pnp_m[pnp_m.len() / 2] * 100.0,
        worst(|e| e.pnp.0) * 100.0,
        worst(|e| e.pnp.1),
        worst(|e| e.check.0) * 100.0,
        worst(|e| e.check.1)
    );
    for (i, e) in errors.iter().enumerate() {
        assert!(
            e.pnp.0 < EVERY_M && e.pnp.1 < EVERY_DEG,
            "{what}, pair {i}: PnP off by {} m / {} deg",
            e.pnp.0,
            e.pnp.1
        );
        assert!(
            e.check.0 < CHECK_M && e.check.1 < CHECK_DEG,
            "{what}, pair {i}: 3-D-3-D off by {} m / {} deg",
            e.check.0,
            e.check.1
        );
    }
}

/// Rendered pairs 2.2-2.7 m from one flat wall, with sensor noise (16 noise seeds, 48 pairs),
/// against the renderer's exact ground truth. A single plane is the hardest view for PnP: a
/// sideways move and a matching turn look almost alike, so small keypoint errors show up there
/// first (the largest move, 0.7 m with 15° of yaw, is the worst case). Measured: worst PnP pair
/// 0.69 cm / 0.147°, median 0.36 cm.
#[test]
fn geometry_recovers_rendered_relative_poses_facing_a_wall() {
    let scene = Scene::build(&mission(""), &default_texture_dir(), &[]).expect("scene");
    let a_vehicle = Isometry3::new(
        Vector3::new(2.2, 3.0, 1.5),
        Vector3::z() * std::f64::consts::PI,
    );
    // (move towards +x = away from the wall, move along it, yaw change in degrees).
    let cases = [(0.0, 0.2, 0.0), (0.4, 0.0, 5.0), (0.5, 0.5, 15.0)];
    let errors = rendered_pair_errors(&scene, &a_vehicle, &cases, 3..19);
    assert_within_bounds(&errors, "facing a wall");
}

/// The same in a room corner (two walls at different depths), 8 noise seeds.
/// Measured: worst PnP pair 0.68 cm / 0.152°, median 0.21 cm.
#[test]
fn geometry_recovers_rendered_relative_poses_facing_a_corner() {
    let scene = Scene::build(&mission(""), &default_texture_dir(), &[]).expect("scene");
    let a_vehicle = Isometry3::new(
        Vector3::new(5.5, 2.5, 1.5),
        Vector3::z() * (-30f64).to_radians(),
    );
    let cases = [(0.0, 0.2, 0.0), (0.4, 0.0, 5.0), (0.5, 0.5, 15.0)];
    let errors = rendered_pair_errors(&scene, &a_vehicle, &cases, 3..11);
    assert_within_bounds(&errors, "facing a corner");
}

#[test]
fn renders_racing_into_one_cache_all_read_a_complete_sequence() {
    // Four threads ask for the same uncached sequence at once (as parallel sweeps sharing a
    // cache do). Each must get every frame, with no partial folder left behind.
    let cache = tempfile::tempdir().expect("temporary cache");
    let textures = default_texture_dir();
    let m = mission("camera_rate_hz: 20\n");
    let counts: Vec<usize> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|_| {
                s.spawn(|| {
                    let seq = prepare_sequence(&m, cache.path(), &textures).expect("sequence");
                    for f in &seq.frames {
                        let png = std::fs::read(&f.left).expect("left frame readable");
                        assert!(
                            png.starts_with(b"\x89PNG"),
                            "{:?} is not a whole PNG",
                            f.left
                        );
                    }
                    seq.frames.len()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("thread"))
            .collect()
    });
    assert!(
        counts[0] >= 2 && counts.iter().all(|&c| c == counts[0]),
        "{counts:?}"
    );
    let left: Vec<String> = std::fs::read_dir(cache.path())
        .expect("cache")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    assert_eq!(left.len(), 1, "cache holds {left:?}");
    assert!(!left[0].starts_with(".partial"), "{left:?}");
}
