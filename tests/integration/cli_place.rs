//! The place-recognition commands as a user runs them: start-up errors for a missing or broken
//! ONNX Runtime, `model info`, and `eval vpr` on a small dataset made here.

use crate::common;

use std::path::Path;
use std::process::Command;

use opencv::core::{CV_8UC1, Mat, Point, Scalar};
use opencv::{imgcodecs, imgproc};

fn relocd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_relocd"))
}

fn stderr_of(cmd: &mut Command) -> (bool, String, String) {
    let out = cmd.output().expect("run relocd");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn missing_or_broken_onnx_runtime_is_one_clear_error() {
    let (ok, _, err) = stderr_of(
        relocd()
            .args(["model", "info"])
            .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so"),
    );
    assert!(!ok);
    assert!(
        err.contains("ORT_DYLIB_PATH names /nonexistent/libonnxruntime.so, which does not exist"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    let dir = tempfile::tempdir().expect("temporary folder");
    let fake = dir.path().join("libonnxruntime.so");
    std::fs::write(&fake, b"not a shared library").expect("write");
    let (ok, _, err) = stderr_of(
        relocd()
            .args(["model", "info"])
            .env("ORT_DYLIB_PATH", &fake),
    );
    assert!(!ok);
    assert!(err.contains("cannot start ONNX Runtime from"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn model_info_prints_the_contract() {
    let models = common::build_models(&["netvlad_512"]);
    let model = models.path().join("relocd_netvlad_512.onnx");
    let (ok, out, err) = stderr_of(
        relocd()
            .args(["model", "info", "--json", "--model"])
            .arg(&model),
    );
    assert!(ok, "{err}");
    let last: serde_json::Value =
        serde_json::from_str(out.lines().last().unwrap_or_default()).expect("JSON last line");
    assert_eq!(last["descriptor_dim"], 512);
    assert_eq!(last["input_name"], "image");
    assert_eq!(last["output_name"], "descriptor");
    assert_eq!(last["output_shape"], serde_json::json!([1, 512]));
}

/// A mono8 scene: a few rectangles and circles placed by `seed`.
fn scene(seed: i32, path: &Path) {
    let mut m = Mat::new_rows_cols_with_default(120, 160, CV_8UC1, Scalar::all(40.0)).expect("mat");
    for k in 0..6 {
        let x = (seed * 37 + k * 53) % 140;
        let y = (seed * 23 + k * 31) % 100;
        let v = f64::from((seed * 71 + k * 97) % 200 + 55);
        imgproc::circle(
            &mut m,
            Point::new(x + 10, y + 10),
            8 + k * 2,
            Scalar::all(v),
            -1,
            imgproc::LINE_8,
            0,
        )
        .expect("draw");
    }
    assert!(imgcodecs::imwrite_def(path.to_str().unwrap_or_default(), &m).expect("imwrite"));
}

#[test]
fn eval_vpr_on_identical_traversals_is_perfect_and_bad_ground_truth_is_named() {
    let models = common::build_models(&["netvlad_512"]);
    let params = models.path().join("params.yaml");
    std::fs::write(
        &params,
        format!(
            "descriptor:\n  model_path: {:?}\n  input_width: 160\n  input_height: 120\n",
            models.path().join("relocd_netvlad_512.onnx")
        ),
    )
    .expect("params");
    let data = tempfile::tempdir().expect("temporary folder");
    for sub in ["query", "ref"] {
        std::fs::create_dir(data.path().join(sub)).expect("mkdir");
        for i in 0..4 {
            scene(i, &data.path().join(sub).join(format!("{i:07}.png")));
        }
    }
    std::fs::write(
        data.path().join("ground_truth.csv"),
        "# query,refs\n0,0\n1,1\n2,2\n3,3\n",
    )
    .expect("gt");
    let plot = data.path().join("pr.png");
    let (ok, out, err) = stderr_of(
        relocd()
            .args(["eval", "vpr", "--json", "--dataset"])
            .arg(data.path())
            .arg("--params")
            .arg(&params)
            .arg("--plot")
            .arg(&plot),
    );
    assert!(ok, "{err}");
    let last: serde_json::Value =
        serde_json::from_str(out.lines().last().unwrap_or_default()).expect("JSON last line");
    assert_eq!(last["queries"], 4);
    assert_eq!(last["recall_at_1"], 1.0);
    assert_eq!(last["recall_at_5"], 1.0);
    assert_eq!(last["pr_auc"], 1.0);
    assert!(plot.is_file());
    std::fs::write(data.path().join("ground_truth.csv"), "0,0\n1,9\n").expect("gt");
    let (ok, _, err) = stderr_of(
        relocd()
            .args(["eval", "vpr", "--dataset"])
            .arg(data.path())
            .arg("--params")
            .arg(&params),
    );
    assert!(!ok);
    assert!(
        err.contains("ground_truth.csv: line 2: ref index beyond the 4 reference images"),
        "{err}"
    );
}
