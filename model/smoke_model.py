"""Writes a tiny ONNX model (y = relu(x W^T + b), x: [1, 4], y: [1, 3]) and its weights as JSON.

The Rust smoke test loads the model through ONNX Runtime and checks the output against the
same computation done from the JSON weights, which proves the runtime install path.
"""
import json
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def main(onnx_path: str, json_path: str) -> None:
    rng = np.random.default_rng(7)
    w = rng.normal(size=(3, 4)).astype(np.float32)
    b = rng.normal(size=(3,)).astype(np.float32)
    graph = helper.make_graph(
        [
            helper.make_node("Gemm", ["x", "w", "b"], ["z"], transB=1),
            helper.make_node("Relu", ["z"], ["y"]),
        ],
        "smoke_affine_relu",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3])],
        [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, onnx_path)
    with open(json_path, "w") as f:
        json.dump({"w": w.tolist(), "b": b.tolist()}, f)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
