//! The synthetic stereo sequence: deterministic per seed, metrically right (stereo depth of a
//! rendered wall, relative poses recovered by the geometry stage against the renderer's exact
//! ground truth). Needs the textures that ./setup.sh extracts into build/textures.

use std::path::Path;

use nalgebra::{Isometry3, Vector3};
use relocd::calibration::StereoCalibration;
use relocd::dataset::AslWriter;
use relocd::geometry::{KeyframeFeatures, StereoFrontend};
use relocd::geometry::{LoopVerdict, pose_difference, relative_pose};
use relocd::params::Params;
use relocd::sitl::flight::flu_t_imu;
use relocd::sitl::mission::Mission;
use relocd::sitl::render::{NoiseSpec, Scene, default_texture_dir, euroc_cameras, render_sequence};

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
    let body = vehicle * flu_t_imu();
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
        .map(|p| (body * kf.camera().body_t_cam * nalgebra::Point3::from(p)).x)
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

/// Rendered pairs 2.2-2.6 m from a wall, with sensor noise (four noise seeds), against the
/// renderer's exact ground truth. The target of 1 cm / 0.2° holds for the median pair
/// (about 0.3 cm / 0.07°) but not for every one: the largest move (0.7 m with 15° of yaw) reaches
/// 1.0-1.4 cm / 0.2-0.3°, from the detector's keypoint positions rather than from stereo depth
/// (the same pairs with exact depths give 0.4-0.5 cm). Every solution stays within 1.6 cm /
/// 0.35°.
#[test]
fn geometry_recovers_rendered_relative_poses() {
    const STD_DN: f64 = 1.5;
    const NOISE_SEEDS: [u64; 4] = [3, 4, 5, 6];
    const TARGET_M: f64 = 0.01;
    const TARGET_DEG: f64 = 0.2;
    const EVERY_M: f64 = 0.016;
    const EVERY_DEG: f64 = 0.35;
    let m = mission("");
    let scene = Scene::build(&m, &default_texture_dir(), &[]).expect("scene");
    let dir = tempfile::tempdir().expect("tmp");
    let (mut frontend, params) = rig(dir.path());
    let pi = std::f64::consts::PI;
    let a_vehicle = Isometry3::new(Vector3::new(2.2, 3.0, 1.5), Vector3::z() * pi);
    // (move along the wall, move away from it, yaw change in degrees).
    let cases = [(0.2, 0.0, 0.0), (0.0, 0.4, 5.0), (0.5, 0.5, 15.0)];
    let (mut pnp_m, mut pnp_deg) = (Vec::new(), Vec::new());
    for seed in NOISE_SEEDS {
        let (a, a_body) = keyframe(&scene, &mut frontend, &a_vehicle, 0, STD_DN, seed);
        for (k, (dy, dx, dyaw)) in cases.iter().enumerate() {
            let b_vehicle = Isometry3::new(
                Vector3::new(2.2 + dx, 3.0 + dy, 1.5),
                Vector3::z() * (pi + f64::to_radians(*dyaw)),
            );
            let (b, b_body) = keyframe(
                &scene,
                &mut frontend,
                &b_vehicle,
                k as u64 + 1,
                STD_DN,
                seed,
            );
            let truth = a_body.inverse() * b_body;
            match relative_pose(&a, &b, &params.geometry).expect("geometry") {
                LoopVerdict::Accepted {
                    a_t_b, pnp, icp, ..
                } => {
                    let (dt, dr) = pose_difference(&a_t_b, &truth);
                    let (it, ir) = pose_difference(&icp.a_t_b, &truth);
                    eprintln!(
                        "seed {seed} case {k}: PnP {:.2} cm {:.3} deg ({} inliers), 3-D-3-D {:.2} cm {:.3} deg ({} inliers)",
                        dt * 100.0,
                        dr,
                        pnp.inliers,
                        it * 100.0,
                        ir,
                        icp.inliers
                    );
                    assert!(
                        it < EVERY_M && ir < EVERY_DEG,
                        "seed {seed} case {k}: 3-D-3-D off by {it} m / {ir} deg"
                    );
                    assert!(
                        dt < EVERY_M && dr < EVERY_DEG,
                        "seed {seed} case {k}: PnP off by {dt} m / {dr} deg"
                    );
                    pnp_m.push(dt);
                    pnp_deg.push(dr);
                }
                LoopVerdict::Rejected { reason, counts } => {
                    panic!("seed {seed} case {k} rejected: {reason:?} {counts:?}")
                }
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (mt, mr) = (median(&mut pnp_m), median(&mut pnp_deg));
    eprintln!(
        "median PnP error over {} pairs: {:.2} cm {:.3} deg",
        pnp_m.len(),
        mt * 100.0,
        mr
    );
    assert!(
        mt < TARGET_M && mr < TARGET_DEG,
        "median PnP error {mt} m / {mr} deg above the 1 cm / 0.2 deg target"
    );
}
