//! ONNX Runtime install path: a tiny model built by the Python tooling runs through `ort`
//! (load-dynamic, the library found by `onnx_runtime::locate`) and gives the right numbers.

use crate::common;

use std::process::Command;

use ndarray::{Array2, IxDyn};
use relocd_core::params::ExecutionProvider;
use relocd_flight::place::onnx_runtime::{OnnxError, OnnxModel, runtime};

#[test]
fn tiny_model_runs_and_matches_reference() {
    let dir = tempfile::tempdir().expect("temp dir");
    let (onnx_path, json_path) = (dir.path().join("smoke.onnx"), dir.path().join("smoke.json"));
    let status = Command::new(common::venv_python())
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/model/smoke_model.py"))
        .args([&onnx_path, &json_path])
        .status()
        .expect("run the project's .venv python (run ./setup.sh first)");
    assert!(status.success(), "smoke_model.py failed");

    let weights: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).expect("weights json"))
            .expect("weights parse");
    let w: Vec<Vec<f32>> = serde_json::from_value(weights["w"].clone()).expect("w");
    let b: Vec<f32> = serde_json::from_value(weights["b"].clone()).expect("b");

    let rt = runtime("").expect("ONNX Runtime must load from the project's .venv");
    let mut model = OnnxModel::load(rt, &onnx_path, 1, ExecutionProvider::Cpu).expect("load model");
    assert_eq!(model.input_shape, vec![1, 4]);
    assert_eq!(model.output_shape, vec![1, 3]);

    let x = Array2::from_shape_vec((1, 4), vec![0.5f32, -1.0, 2.0, 0.25]).expect("shape");
    let y = model.run(x.view().into_dyn()).expect("inference");
    assert_eq!(y.shape(), &[1, 3]);
    for (j, row) in w.iter().enumerate() {
        let z: f32 = row.iter().zip(x.iter()).map(|(a, b)| a * b).sum::<f32>() + b[j];
        let expected = z.max(0.0);
        let got = y[IxDyn(&[0, j])];
        assert!(
            (got - expected).abs() < 1e-5,
            "y[{j}] = {got}, expected {expected}"
        );
    }
}

#[test]
fn corrupt_model_is_a_clear_load_error() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("corrupt.onnx");
    std::fs::write(&path, b"this is not a protobuf model").expect("write");
    let rt = runtime("").expect("ONNX Runtime must load from the project's .venv");
    match OnnxModel::load(rt, &path, 1, ExecutionProvider::Cpu) {
        Err(OnnxError::Model { path: p, .. }) => assert_eq!(p, path),
        Err(other) => panic!("expected a model error, got {other}"),
        Ok(_) => panic!("a corrupt model loaded"),
    }
    let missing = dir.path().join("absent.onnx");
    let err = OnnxModel::load(rt, &missing, 1, ExecutionProvider::Cpu)
        .err()
        .map(|e| e.to_string());
    assert!(err.is_some_and(|e| e.contains("absent.onnx") && e.contains("no such file")));
}

#[test]
fn a_gpu_provider_the_library_lacks_is_refused_by_name() {
    // The PyPI wheel of the .venv is CPU only.
    let rt = runtime("").expect("ONNX Runtime must load from the project's .venv");
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("build/models/relocd_netvlad_512.onnx");
    for provider in [ExecutionProvider::Cuda, ExecutionProvider::Tensorrt] {
        match OnnxModel::load(rt, &model, 1, provider) {
            Err(e @ OnnxError::Provider { .. }) => {
                let text = e.to_string();
                assert!(
                    text.starts_with(&format!("descriptor.execution_provider {provider}"))
                        && text.contains("was not built with it"),
                    "{text}"
                );
            }
            Err(other) => panic!("{provider}: expected a provider error, got {other}"),
            Ok(_) => panic!("{provider}: loaded on a CPU-only library"),
        }
    }
    assert!(OnnxModel::load(rt, &model, 1, ExecutionProvider::Cpu).is_ok());
}
