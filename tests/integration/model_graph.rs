//! The ONNX graphs agree with the independent numpy reference (model/test_graph.py states the
//! tolerance: 1e-5 per component, cosine >= 0.999999).

use crate::common;

#[test]
fn onnx_graphs_match_numpy_reference() {
    // Four comparisons: each graph against the reference.
    common::run_checks("test_graph.py", &[], 4);
}
