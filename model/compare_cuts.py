"""Where the head reads the backbone: fitted heads at several MobileNetV2 cuts and squash widths,
scored for accuracy and time together (docs/training.md, "Cut study").

    .venv/bin/python model/compare_cuts.py [--cuts 10,13,16] [--squash 32,64,0]
        [--images ../shared/data/fit_images] [--corridor ../shared/data/vpr/corridor]
        [--pairs ../shared/data/euroc/lcd_pairs]

Each row fits a head the way `relocd model fit` does (PCA squash, k-means K=16, alpha) on the
fit images at one cut and squash width (0: no squash), builds its ONNX network and prints:
corridor Recall@1/@5 (images resized with PIL, so 0.01-0.03 off `relocd eval vpr`), the
margin of the two real EuRoC loop pairs (lower true-pair cosine minus the highest cosine of a
non-pair), and the median ms per 320x240 frame on one thread. Nothing is fitted on the
evaluation sets; the table is for reading, not for choosing on.
"""

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import onnxruntime as ort  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import fit  # noqa: E402
import relocd_model as rm  # noqa: E402
import train_data as td  # noqa: E402

TIMING_RUNS = 30


def session(model):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])


def fitted_network(sd, f, cut, width):
    """A fitted head on features f [samples, channels] and its network."""
    rng = np.random.default_rng(fit.SEED)
    if width:
        w, b, _ = fit.pca_squash(f, width)
        x, squash = f @ w.T + b, (w, b)
    else:
        x, squash = f, None
    c, alpha = fit.fit_clusters(fit.normalise(x), rng)
    assign = rm.coupled_assignment(c, alpha)
    return rm.netvlad_graph(sd, cut, squash, c.astype(np.float32), assign, f"cut{cut}_squash{width}")


def describe(sess, paths):
    return np.stack([sess.run(None, {"image": td.to_input(p)})[0][0] for p in paths])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cuts", default="10,13,16")
    ap.add_argument("--squash", default="32,64,0", help="squash widths; 0 = none")
    ap.add_argument("--images", default=os.path.join(HERE, "..", "..", "shared", "data", "fit_images"))
    ap.add_argument("--corridor", default=os.path.join(HERE, "..", "..", "shared", "data", "vpr", "corridor"))
    ap.add_argument("--pairs", default=os.path.join(HERE, "..", "..", "shared", "data", "euroc", "lcd_pairs"))
    args = ap.parse_args()
    try:
        cuts = [int(c) for c in args.cuts.split(",")]
        widths = [int(w) for w in args.squash.split(",")]
    except ValueError:
        sys.exit("compare_cuts: --cuts and --squash take comma-separated integers")
    for d in (args.images, args.corridor, args.pairs):
        if not os.path.isdir(d):
            sys.exit(f"compare_cuts: {d} is not a folder")
    paths = fit.list_images(args.images)
    queries, refs, gt = td.read_corridor(args.corridor)
    pairs = [os.path.join(args.pairs, f"left_img_{i}.png") for i in range(4)]
    sd = rm.load_backbone_weights()
    frame = td.to_input(queries[0])
    print("| cut | channels | squash | D | corridor R@1 | R@5 | EuRoC pair margin | ms/frame |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for cut in cuts:
        f = fit.backbone_features(paths, cut)
        for width in widths:
            if width > f.shape[1]:
                continue
            sess = session(fitted_network(sd, f, cut, width))
            dq, dr = describe(sess, queries), describe(sess, refs)
            order = np.argsort(-(dq @ dr.T), axis=1)
            r1 = np.mean([order[q, 0] in gt[q] for q in sorted(gt)])
            r5 = np.mean([bool(set(order[q, :5]) & gt[q]) for q in sorted(gt)])
            e = describe(sess, pairs)
            s = e @ e.T
            margin = min(s[0, 1], s[2, 3]) - max(s[0, 2], s[0, 3], s[1, 2], s[1, 3])
            times = []
            for _ in range(TIMING_RUNS):
                t0 = time.perf_counter()
                sess.run(None, {"image": frame})
                times.append((time.perf_counter() - t0) * 1e3)
            print(f"| {cut} | {f.shape[1]} | {width or '-'} | {dq.shape[1]} | {r1:.3f} | {r5:.3f} | {margin:.3f} | {np.median(times):.1f} |", flush=True)


if __name__ == "__main__":
    main()
