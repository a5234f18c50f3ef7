"""int8 descriptor network: ONNX Runtime's static quantization of a built float network.

    .venv/bin/python model/quantize.py --model build/models/relocd_netvlad_512.onnx \
        --textures build/textures --out build/models/relocd_netvlad_512_int8.onnx

Only the MobileNetV2 backbone's convolutions are quantized (QDQ format, int8 weights per output
channel, uint8 activations), calibrated on crops of the scene photographs that setup.sh extracts.
The NetVLAD head (squash, soft assignment, residual sums, normalisations) stays float32: it is a
small share of the time and its normalisations are what make descriptors comparable by cosine.
The output keeps the float contract of model/relocd_model.py ([1, 3, H, W] RGB in [0, 1] in,
[1, D] unit vector out), so `descriptor.model_path` can name either file.
"""

import argparse
import pathlib
import tempfile

import numpy as np
import onnx
from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                      QuantType, quantize_static)
from onnxruntime.quantization.shape_inference import quant_pre_process
from PIL import Image

# The head begins at the convolution that squashes the backbone's channels to 32.
HEAD_FIRST_WEIGHT = "squash_w"


class Crops(CalibrationDataReader):
    """Deterministic crops of the texture photographs at the network's input size."""

    def __init__(self, textures, width, height, count, seed=7):
        files = sorted(p for p in pathlib.Path(textures).iterdir() if p.suffix in (".png", ".jpg"))
        if not files:
            raise SystemExit(f"no .png/.jpg in {textures}: run ./setup.sh")
        rng = np.random.default_rng(seed)
        self.inputs = []
        for k in range(count):
            img = Image.open(files[k % len(files)]).convert("RGB")
            scale = max(width / img.width, height / img.height) * rng.uniform(1.0, 1.6)
            img = img.resize((max(width, round(img.width * scale)), max(height, round(img.height * scale))))
            x = int(rng.integers(0, img.width - width + 1))
            y = int(rng.integers(0, img.height - height + 1))
            a = np.asarray(img.crop((x, y, x + width, y + height)), dtype=np.float32) / 255.0
            self.inputs.append(a.transpose(2, 0, 1)[None])
        self.k = 0

    def get_next(self):
        if self.k == len(self.inputs):
            return None
        self.k += 1
        return {"image": self.inputs[self.k - 1]}


def backbone_convs(model):
    """Names of the convolutions before the head (unnamed nodes are named after their output)."""
    names, in_head = [], False
    for n in model.graph.node:
        if not n.name:
            n.name = n.output[0]
        if n.op_type == "Conv" and any(i.startswith(HEAD_FIRST_WEIGHT) for i in n.input):
            in_head = True
        if n.op_type == "Conv" and not in_head:
            names.append(n.name)
    if not in_head:
        raise SystemExit(f"no head convolution (weight {HEAD_FIRST_WEIGHT}*) found")
    return names


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--textures", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--calibration-images", type=int, default=48)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        named = pathlib.Path(tmp) / "named.onnx"
        prepared = pathlib.Path(tmp) / "prepared.onnx"
        model = onnx.load(a.model)
        convs = backbone_convs(model)
        onnx.save(model, named)
        quant_pre_process(str(named), str(prepared), skip_symbolic_shape=True)
        quantize_static(
            str(prepared), a.out,
            Crops(a.textures, a.width, a.height, a.calibration_images),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=["Conv"],
            nodes_to_quantize=convs,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
        )
    print(f"wrote {a.out} ({len(convs)} backbone convolutions int8, head float32)")


if __name__ == "__main__":
    main()
