//! The ONNX graphs agree with the independent numpy reference (model/test_graph.py states the
//! tolerance: 1e-5 per component, cosine >= 0.999999).

mod model_support;

#[test]
fn onnx_graphs_match_numpy_reference() {
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("model/test_graph.py");
    let out = std::process::Command::new(model_support::venv_python())
        .arg(&script)
        .output()
        .expect("run .venv/bin/python (run ./setup.sh first)");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{text}");
    assert!(out.status.success(), "model/test_graph.py failed:\n{text}");
    assert_eq!(
        text.matches(" ok\n").count(),
        4,
        "expected four passing comparisons:\n{text}"
    );
}
