//! The Rust descriptor (OpenCV resize, ONNX Runtime) against the Python numpy reference, and the
//! start-up errors for bad models.

mod common;

use std::path::Path;

use opencv::core::{CV_8UC3, Mat, Scalar};
use opencv::prelude::*;
use relocd::descriptor::{Descriptor, DescriptorError};
use relocd::onnx_runtime::OnnxError;

/// A textured test image of any size (smooth gradients plus a checker pattern).
fn pattern(width: i32, height: i32) -> Mat {
    let data: Vec<u8> = (0..width * height)
        .map(|i| {
            let (x, y) = (i % width, i / width);
            let checker = if (x / 13 + y / 9) % 2 == 0 { 60 } else { 0 };
            ((x * 255 / width + y * 97 / height) / 2 + checker) as u8
        })
        .collect();
    Mat::new_rows_cols_with_data(height, width, &data)
        .and_then(|m| m.try_clone())
        .expect("test image")
}

fn python_reference(gray: &Mat, width: u32, height: u32) -> Vec<f32> {
    let dir = tempfile::tempdir().expect("temporary folder");
    let raw = dir.path().join("gray.raw");
    std::fs::write(&raw, gray.data_bytes().expect("continuous image")).expect("write raw image");
    let out = std::process::Command::new(common::venv_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("model/describe.py"))
        .args(["--gray", raw.to_str().unwrap_or_default()])
        .args([
            "--width",
            &width.to_string(),
            "--height",
            &height.to_string(),
        ])
        .output()
        .expect("run model/describe.py");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("JSON list of numbers")
}

#[test]
fn rust_descriptor_matches_python_reference() {
    let models = common::build_models(&["netvlad_512"]);
    let mut d = Descriptor::open(
        &models.path().join("relocd_netvlad_512.onnx"),
        "",
        320,
        240,
        1,
    )
    .expect("descriptor loads");
    assert_eq!(d.dim(), 512);
    // 752x480 like a EuRoC camera: exercises the shrinking resize.
    let image = pattern(752, 480);
    let rust = d.describe(&image).expect("describe");
    let resized = d.preprocess(&image).expect("preprocess");
    assert_eq!((resized.cols(), resized.rows()), (320, 240));
    let python = python_reference(&resized, 320, 240);
    assert_eq!(python.len(), 512);
    let max_err = rust
        .iter()
        .zip(&python)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    let norm: f32 = rust.iter().map(|x| x * x).sum::<f32>().sqrt();
    eprintln!("max |rust - python| = {max_err:.2e}, |rust| = {norm}");
    // float32 ONNX Runtime vs float64 numpy on the same pixels.
    assert!(max_err < 1e-5, "max difference {max_err}");
    assert!((norm - 1.0).abs() < 1e-5);
    // The same session is reused: a second call gives the same result.
    assert_eq!(d.describe(&image).expect("describe again"), rust);
}

#[test]
fn startup_rejects_corrupt_model_wrong_shape_and_bad_images() {
    let models = common::build_models(&["netvlad_512", "backbone"]);
    let corrupt = models.path().join("corrupt.onnx");
    std::fs::write(&corrupt, b"this is not an ONNX protobuf").expect("write");
    match Descriptor::open(&corrupt, "", 320, 240, 1) {
        Err(DescriptorError::Onnx(OnnxError::Model { path, .. })) => assert_eq!(path, corrupt),
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("a corrupt model was accepted"),
    }
    // The backbone gives [1, 96, h, w] feature maps, not a [1, D] descriptor.
    let backbone = models.path().join("relocd_mobilenetv2_f13.onnx");
    match Descriptor::open(&backbone, "", 320, 240, 1) {
        Err(e @ DescriptorError::Contract { .. }) => {
            assert!(
                e.to_string().contains("output must be float32 [1, D]"),
                "{e}"
            )
        }
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("a model with the wrong output shape was accepted"),
    }
    let mut d = Descriptor::open(
        &models.path().join("relocd_netvlad_512.onnx"),
        "",
        160,
        120,
        1,
    )
    .expect("descriptor loads");
    let colour = Mat::new_rows_cols_with_default(120, 160, CV_8UC3, Scalar::all(0.0)).expect("mat");
    assert!(matches!(
        d.describe(&colour),
        Err(DescriptorError::Image(_))
    ));
}
