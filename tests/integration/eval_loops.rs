//! `relocd eval loops` on a rendered flight that comes back to where it started, and the EuRoC
//! ASL reader it uses: ground-truth interpolation and errors that name the file and line.
//! Needs the textures that ./setup.sh extracts into build/textures and the project's Python.

use crate::common;

use std::path::Path;
use std::process::Command;

use relocd_core::mission::Mission;
use relocd_tools::dataset::{AslReader, DatasetError};
use relocd_tools::sitl::render::{default_texture_dir, render_sequence};

fn relocd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_relocd"))
}

fn run(cmd: &mut Command) -> (bool, String, String) {
    let out = cmd.output().expect("run relocd");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

/// An 8 s loop at 10 Hz round the room, ending where and as it started (yaw 0 and 360 degrees):
/// the last frames revisit the first ones, nothing else in the flight is within 1 m and 30
/// degrees of a frame more than 2 s older.
const LOOP_MISSION: &str = "name: loop\ncamera_rate_hz: 10\n\
    scene: {room_size_m: [8.0, 6.0, 3.0], seed: 1}\n\
    trajectory:\n  waypoints:\n\
    \x20   - {t_s: 0.0, position_m: [2.0, 3.0, 1.5], yaw_deg: 0}\n\
    \x20   - {t_s: 2.0, position_m: [4.0, 1.8, 1.5], yaw_deg: 90}\n\
    \x20   - {t_s: 4.0, position_m: [6.0, 3.0, 1.5], yaw_deg: 180}\n\
    \x20   - {t_s: 6.0, position_m: [4.0, 4.2, 1.5], yaw_deg: 270}\n\
    \x20   - {t_s: 8.0, position_m: [2.0, 3.0, 1.5], yaw_deg: 360}\n";

fn eval_loops(sequence: &Path, params: &Path, plot: &Path) -> (bool, String, String) {
    run(relocd()
        .args(["eval", "loops", "--json", "--sequence"])
        .arg(sequence)
        .arg("--params")
        .arg(params)
        .arg("--plot")
        .arg(plot))
}

/// Replaces 1-based line `line` of a file.
fn replace_line(file: &Path, line: usize, with: &str) -> String {
    let original = std::fs::read_to_string(file).expect("read");
    let mut lines: Vec<&str> = original.lines().collect();
    lines[line - 1] = with;
    std::fs::write(file, lines.join("\n") + "\n").expect("write");
    original
}

#[test]
fn eval_loops_finds_the_revisit_of_a_rendered_loop_and_names_bad_lines() {
    let _cpu = common::cpu(1.0);
    let models = common::build_models(&["netvlad_512"]);
    let dir = tempfile::tempdir().expect("temporary folder");
    let mission = Mission::parse(LOOP_MISSION, Path::new("loop.yaml")).expect("mission");
    let seq = dir.path().join("loop");
    let summary =
        render_sequence(&mission, &default_texture_dir(), &seq, None).expect("render the loop");
    assert_eq!(summary.frames, 81);
    let params = dir.path().join("params.yaml");
    std::fs::write(
        &params,
        format!(
            "descriptor:\n  model_path: {:?}\nplace_recognition:\n  exclude_recent: 20\n",
            models.path().join("relocd_netvlad_512.onnx")
        ),
    )
    .expect("params");
    let plot = dir.path().join("pr.png");

    let (ok, out, err) = eval_loops(&seq, &params, &plot);
    assert!(ok, "{err}");
    let last: serde_json::Value =
        serde_json::from_str(out.lines().last().unwrap_or_default()).expect("JSON last line");
    let figure = |key: &str| last[key].as_f64().unwrap_or(f64::NAN);
    // recall > 0 needs an accepted candidate whose frames are the same place by ground truth,
    // and the only such pairs more than 20 frames apart are the end of the loop and its start.
    assert!(figure("recall") > 0.0 && figure("recall") <= 1.0, "{out}");
    assert!(
        figure("precision") > 0.0 && figure("precision") <= 1.0,
        "{out}"
    );
    assert!(figure("pr_auc") > 0.0 && figure("pr_auc") <= 1.0, "{out}");
    assert!(out.contains("81 cam0 frames with ground truth"), "{out}");
    assert!(plot.is_file(), "PR plot missing");

    // Without the revisit in reach (the latest 100 frames excluded) there is nothing to score.
    let far = dir.path().join("far.yaml");
    std::fs::write(
        &far,
        std::fs::read_to_string(&params)
            .expect("params")
            .replace("exclude_recent: 20", "exclude_recent: 100"),
    )
    .expect("params");
    let (ok, _, err) = eval_loops(&seq, &far, &plot);
    assert!(!ok);
    assert!(
        err.contains("no frame revisits a place seen more than 100 frames"),
        "{err}"
    );

    let cam0 = seq.join("mav0/cam0/data.csv");
    let original = replace_line(&cam0, 3, "17000000001x,frame.png");
    let (ok, _, err) = eval_loops(&seq, &params, &plot);
    assert!(!ok);
    assert!(
        err.contains(&format!(
            "{}: line 3: \"17000000001x\" is not a timestamp in ns",
            cam0.display()
        )),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    std::fs::write(&cam0, original).expect("restore");

    let gt = seq.join("mav0/state_groundtruth_estimate0/data.csv");
    replace_line(&gt, 4, "1700000000200000000,1,2,3,1,0,0,0");
    let (ok, _, err) = eval_loops(&seq, &params, &plot);
    assert!(!ok);
    assert!(
        err.contains(&format!(
            "{}: line 4: expected 17 fields (time ns, p xyz, q wxyz, v xyz, gyro bias xyz, accel bias xyz), found 8",
            gt.display()
        )),
        "{err}"
    );
}

#[test]
fn asl_reader_interpolates_ground_truth_and_rejects_disorder() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let mav0 = dir.path().join("mav0");
    std::fs::create_dir_all(mav0.join("state_groundtruth_estimate0")).expect("mkdir");
    std::fs::create_dir_all(mav0.join("cam0")).expect("mkdir");
    let gt = mav0.join("state_groundtruth_estimate0/data.csv");
    // 90 degrees about z between the two samples; 0.3 s apart, beyond the 0.1 s gap limit.
    let q90 = std::f64::consts::FRAC_1_SQRT_2;
    std::fs::write(
        &gt,
        format!(
            "#timestamp, p xyz, q wxyz, v xyz, bw xyz, ba xyz\n\
             0,0,0,0,1,0,0,0,0,0,0,0,0,0,0,0,0\n\
             50000000,2,4,0,{q90},0,0,{q90},0,0,0,0,0,0,0,0,0\n\
             350000000,2,4,0,1,0,0,0,0,0,0,0,0,0,0,0,0\n"
        ),
    )
    .expect("gt");
    let reader = AslReader::open(dir.path()).expect("open");
    let truth = reader.groundtruth().expect("ground truth");
    let mid = truth.at(25_000_000).expect("inside the first interval");
    assert!((mid.translation.vector - nalgebra::Vector3::new(1.0, 2.0, 0.0)).norm() < 1e-9);
    assert!((mid.rotation.angle().to_degrees() - 45.0).abs() < 1e-6);
    assert!(truth.at(-1).is_none(), "before the recording");
    assert!(truth.at(200_000_000).is_none(), "inside a 0.3 s gap");
    assert!(truth.at(350_000_000).is_some(), "the last sample itself");

    let cam0 = mav0.join("cam0/data.csv");
    std::fs::write(&cam0, "#timestamp [ns],filename\n10,10.png\n20,20.png\n").expect("csv");
    let frames = reader.camera_frames(0).expect("frames");
    assert_eq!(frames.len(), 2);
    assert_eq!(frames[1].t_ns, 20);
    assert_eq!(frames[1].image, mav0.join("cam0/data/20.png"));

    std::fs::write(&cam0, "#timestamp [ns],filename\n10,10.png\n10,10b.png\n").expect("csv");
    match reader.camera_frames(0) {
        Err(DatasetError::Parse { file, line, .. }) => {
            assert_eq!(file, cam0);
            assert_eq!(line, 3);
        }
        other => panic!("expected a parse error at line 3, got {other:?}"),
    }
}
