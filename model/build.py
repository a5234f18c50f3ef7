"""Builds the relocd ONNX networks from the MobileNetV2 checkpoint and the fitted head.

    .venv/bin/python model/build.py [--head model/head] [--out build/models]

Writes relocd_netvlad_512.onnx, relocd_netvlad_1536.onnx, relocd_vgg16_netvlad_512.onnx and the
backbone relocd_mobilenetv2_f13.onnx (used by fit.py) into --out.
"""

import argparse
import os
import sys

import onnx

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import relocd_model as rm  # noqa: E402


def build(head_dir, out_dir, kinds=tuple(rm.MODEL_FILES)):
    sd = rm.load_backbone_weights()
    head, _ = rm.load_head(head_dir)
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for kind in kinds:
        path = os.path.join(out_dir, rm.MODEL_FILES[kind])
        tmp = path + ".tmp"
        onnx.save(rm.build_graph(kind, sd, head), tmp)
        os.replace(tmp, path)
        written.append(path)
    return written


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--head", default=os.path.join(here, "head"))
    ap.add_argument("--out", default=os.path.join(here, "..", "build", "models"))
    ap.add_argument("--kind", action="append", choices=list(rm.MODEL_FILES), help="build only these (repeatable)")
    args = ap.parse_args()
    for path in build(args.head, args.out, tuple(args.kind or rm.MODEL_FILES)):
        print(f"wrote {os.path.normpath(path)} ({os.path.getsize(path) / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
