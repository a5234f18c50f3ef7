//! The Rust descriptor (OpenCV resize, ONNX Runtime) against the Python numpy reference, and the
//! start-up errors for bad models.

use crate::common;

use std::path::Path;

use opencv::core::{CV_8UC3, Mat, Scalar};
use opencv::prelude::*;
use relocd_core::params::ExecutionProvider;
use relocd_flight::place::descriptor::{Descriptor, DescriptorError};
use relocd_flight::place::onnx_runtime::OnnxError;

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

/// The numpy-reference descriptors (model/describe.py) of already resized mono8 images.
fn python_reference(grays: &[Mat], width: u32, height: u32) -> Vec<Vec<f32>> {
    let dir = tempfile::tempdir().expect("temporary folder");
    let mut cmd = std::process::Command::new(common::venv_python());
    cmd.arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("model/describe.py"))
        .args([
            "--width",
            &width.to_string(),
            "--height",
            &height.to_string(),
        ]);
    for (i, gray) in grays.iter().enumerate() {
        let raw = dir.path().join(format!("gray{i}.raw"));
        std::fs::write(&raw, gray.data_bytes().expect("continuous image"))
            .expect("write raw image");
        cmd.arg("--gray").arg(raw);
    }
    let out = cmd.output().expect("run model/describe.py");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("JSON list of numbers"))
        .collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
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
        ExecutionProvider::Cpu,
    )
    .expect("descriptor loads");
    assert_eq!(d.dim(), 512);
    // 752x480 like a EuRoC camera (the shrinking resize), and a real 160x120 camera image (the
    // enlarging one) when the shared data is there.
    let mut images = vec![("pattern 752x480", pattern(752, 480))];
    match common::shared_data() {
        Some(data) => {
            let file = data.join("vpr/corridor/query/0000000.jpg");
            let real = opencv::imgcodecs::imread(
                file.to_str().unwrap_or_default(),
                opencv::imgcodecs::IMREAD_GRAYSCALE,
            )
            .expect("read corridor image");
            images.push(("corridor 160x120", real));
        }
        None => common::skip_without_shared(
            "the real-image part of the Rust-vs-Python check (vpr/corridor)",
        ),
    }
    let resized: Vec<Mat> = images
        .iter()
        .map(|(_, m)| d.preprocess(m).expect("preprocess"))
        .collect();
    assert!(resized.iter().all(|m| (m.cols(), m.rows()) == (320, 240)));
    let python = python_reference(&resized, 320, 240);
    for ((label, image), reference) in images.iter().zip(&python) {
        let rust = d.describe(image).expect("describe");
        let err = max_abs_diff(&rust, reference);
        let norm: f32 = rust.iter().map(|x| x * x).sum::<f32>().sqrt();
        eprintln!("{label}: max |rust - python| = {err:.2e}, |rust| = {norm}");
        // float32 ONNX Runtime vs float64 numpy on the same pixels.
        assert!(err < 1e-5, "{label}: max difference {err}");
        assert!((norm - 1.0).abs() < 1e-5);
        // The same session is reused: a second call gives the same result.
        assert_eq!(d.describe(image).expect("describe again"), rust);
    }
}

#[test]
fn startup_rejects_corrupt_model_wrong_shape_and_bad_images() {
    let models = common::build_models(&["netvlad_512", "backbone"]);
    let corrupt = models.path().join("corrupt.onnx");
    std::fs::write(&corrupt, b"this is not an ONNX protobuf").expect("write");
    match Descriptor::open(&corrupt, "", 320, 240, 1, ExecutionProvider::Cpu) {
        Err(DescriptorError::Onnx(OnnxError::Model { path, .. })) => assert_eq!(path, corrupt),
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("a corrupt model was accepted"),
    }
    // The backbone gives [1, 96, h, w] feature maps, not a [1, D] descriptor.
    let backbone = models.path().join("relocd_mobilenetv2_f13.onnx");
    match Descriptor::open(&backbone, "", 320, 240, 1, ExecutionProvider::Cpu) {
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
        ExecutionProvider::Cpu,
    )
    .expect("descriptor loads");
    let colour = Mat::new_rows_cols_with_default(120, 160, CV_8UC3, Scalar::all(0.0)).expect("mat");
    assert!(matches!(
        d.describe(&colour),
        Err(DescriptorError::Image(_))
    ));
}
