"""Checks the ONNX graphs against the numpy reference of the same computation.

    .venv/bin/python model/test_graph.py

Builds relocd_netvlad_512 and relocd_netvlad_1536 from the committed head in memory, runs them
with ONNX Runtime on two images (a smooth pattern and random noise, 96x64 and 160x128) and
compares with the float64 numpy reference (unfolded batch norm, explicit NetVLAD). Tolerance: the
descriptors are unit vectors; every component must agree within 1e-5 and the cosine between the
two must be at least 0.999999 (float32 accumulation gives differences near 1e-6).
Also checks the declared contract: input image [1, 3, height, width], output descriptor [1, D].
Exits non-zero on failure; run by `cargo test --test model_graph`.
"""

import os
import sys

import numpy as np
import onnxruntime as ort

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import relocd_model as rm  # noqa: E402

ATOL = 1e-5
MIN_COSINE = 0.999999


def test_images():
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:64, 0:96]
    smooth = (127 + 100 * np.sin(xx / 7.0) * np.cos(yy / 5.0)).astype(np.uint8)
    noise = rng.integers(0, 256, (128, 160), dtype=np.uint8)
    return [("smooth 96x64", smooth), ("noise 160x128", noise)]


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    sd = rm.load_backbone_weights()
    head, _ = rm.load_head(os.path.join(here, "head"))
    failures = 0
    for kind, dim in (("netvlad_512", 512), ("netvlad_1536", 1536)):
        model = rm.build_graph(kind, sd, head)
        sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
        (inp,), (out,) = sess.get_inputs(), sess.get_outputs()
        assert (inp.name, inp.shape) == ("image", [1, 3, "height", "width"]), (inp.name, inp.shape)
        assert (out.name, out.shape) == ("descriptor", [1, dim]), (out.name, out.shape)
        for label, gray in test_images():
            x = rm.gray_to_input(gray)
            (got,) = sess.run(None, {"image": x})
            want = rm.reference_descriptor(kind, x[0], sd, head)
            got = got[0].astype(np.float64)
            err = float(np.abs(got - want).max())
            cos = float(got @ want)
            ok = got.shape == (dim,) and err <= ATOL and cos >= MIN_COSINE and abs(np.linalg.norm(got) - 1) < 1e-5
            print(f"{kind} {label}: max |onnx - numpy| = {err:.2e}, cosine = {cos:.7f} {'ok' if ok else 'FAIL'}")
            failures += not ok
    if failures:
        sys.exit(f"{failures} comparison(s) outside tolerance")
    print("ONNX graphs match the numpy reference")


if __name__ == "__main__":
    main()
