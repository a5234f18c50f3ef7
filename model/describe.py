"""Prints the numpy-reference descriptor of raw mono8 images, one JSON list per line.

    .venv/bin/python model/describe.py --gray FILE [--gray FILE ...] --width W --height H [--kind netvlad_512]

Each FILE holds W*H bytes, row-major. Used by the Rust test that checks the Rust descriptor (OpenCV
resize, ONNX Runtime) against this independent Python computation on the same pixels.
"""

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import relocd_model as rm  # noqa: E402


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gray", required=True, action="append")
    ap.add_argument("--width", type=int, required=True)
    ap.add_argument("--height", type=int, required=True)
    ap.add_argument("--kind", default="netvlad_512", choices=["netvlad_512", "netvlad_1536"])
    ap.add_argument("--head", default=os.path.join(here, "head"))
    args = ap.parse_args()
    head, _ = rm.load_head(args.head)
    sd = rm.load_backbone_weights()
    for path in args.gray:
        raw = np.fromfile(path, dtype=np.uint8)
        if raw.size != args.width * args.height:
            sys.exit(f"{path}: {raw.size} bytes, expected {args.width}x{args.height}")
        x = rm.gray_to_input(raw.reshape(args.height, args.width))
        d = rm.reference_descriptor(args.kind, x[0], sd, head)
        print(json.dumps([float(v) for v in d]))


if __name__ == "__main__":
    main()
