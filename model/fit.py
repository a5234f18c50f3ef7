"""Fits the descriptor head without training: channel squash = PCA to 32 of MobileNetV2
features.13 activations, NetVLAD clusters = k-means (K=16) of the L2-normalised squashed
features (and of the unsquashed 96-D ones for the 1536-D variant), alpha so that on average the
nearest cluster gets 100x the weight of the second (the initialisation of Arandjelovic et al.,
NetVLAD, CVPR 2016, as in common NetVLAD implementations).

    .venv/bin/python model/fit.py --images DIR [--out model/head]

Images are read as grey (the daemon's cameras are mono8), resized to 320x240 and 640x480.
"""

import argparse
import datetime
import json
import os
import sys

import numpy as np
import onnxruntime as ort
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import relocd_model as rm  # noqa: E402

FIT_SIZES = ((320, 240), (640, 480))
KMEANS_ITERATIONS = 50
SEED = 0
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".pgm")


def list_images(folder):
    files = sorted(f for f in os.listdir(folder) if f.lower().endswith(IMAGE_SUFFIXES))
    if not files:
        raise SystemExit(f"fit: no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return [os.path.join(folder, f) for f in files]


def backbone_features(paths, cut=rm.CUT):
    """Backbone features.<cut> of every image at FIT_SIZES, as rows [samples, channels]."""
    sd = rm.load_backbone_weights()
    model = rm.netvlad_graph(sd, cut, None, None, None, "relocd_backbone")
    opts = ort.SessionOptions()
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    rows = []
    for path in paths:
        gray = Image.open(path).convert("L")
        for size in FIT_SIZES:
            x = rm.gray_to_input(np.asarray(gray.resize(size, Image.BILINEAR)))
            (f,) = sess.run(None, {"image": x})
            rows.append(f[0].reshape(f.shape[1], -1).T)
    return np.concatenate(rows).astype(np.float64)


def normalise(x):
    return x / np.sqrt((x * x).sum(1, keepdims=True) + rm.NORM_EPS)


def kmeans(x, k, rng):
    """Lloyd's k-means with k-means++ seeding."""
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min(((x[:, None, :] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        centres.append(x[rng.choice(len(x), p=d2 / d2.sum())])
    c = np.array(centres)
    for _ in range(KMEANS_ITERATIONS):
        assign = np.argmin(((x[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
        for j in range(k):
            members = x[assign == j]
            if len(members):
                c[j] = members.mean(0)
    return c


def alpha_for(x_unit, centroids):
    dots = np.sort(x_unit @ normalise(centroids).T, axis=1)[:, ::-1]
    return float(-np.log(0.01) / np.mean(dots[:, 0] - dots[:, 1]))


def pca_squash(f, dim):
    """The squash to `dim` channels: the top principal axes of f (sign fixed so each row's
    largest entry is positive) and the bias that centres f; with the variance share kept."""
    mean = f.mean(0)
    evals, evecs = np.linalg.eigh(np.cov((f - mean).T))
    comps = evecs[:, np.argsort(evals)[::-1][:dim]].T
    comps *= np.sign(comps[np.arange(len(comps)), np.abs(comps).argmax(1)])[:, None]
    return comps, -comps @ mean, float(np.sort(evals)[::-1][:dim].sum() / evals.sum())


def fit_clusters(x_unit, rng):
    """NetVLAD centres (k-means, K=16) of unit feature rows and their alpha."""
    c = kmeans(x_unit, rm.NUM_CLUSTERS, rng)
    return c, alpha_for(x_unit, c)


def fit(paths, rng_seed=SEED):
    f = backbone_features(paths)
    comps, squash_bias, explained = pca_squash(f, rm.SQUASH_DIM)
    rng = np.random.default_rng(rng_seed)
    c512, alpha_512 = fit_clusters(normalise(f @ comps.T + squash_bias), rng)
    c1536, alpha_1536 = fit_clusters(normalise(f), rng)
    arrays = {
        "squash_weight": comps,
        "squash_bias": squash_bias,
        "centroids_512": c512,
        "centroids_1536": c1536,
    }
    meta = {
        "alpha_512": alpha_512,
        "alpha_1536": alpha_1536,
        "samples": int(len(f)),
        "explained_variance_32": explained,
    }
    return {k: v.astype(np.float32) for k, v in arrays.items()}, meta


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", required=True)
    ap.add_argument("--out", default=os.path.join(here, "head"))
    args = ap.parse_args()
    paths = list_images(args.images)
    arrays, meta = fit(paths)
    os.makedirs(args.out, exist_ok=True)
    for name, a in arrays.items():
        np.save(os.path.join(args.out, f"{name}.npy"), a)
    for name in rm.ASSIGN_ARRAYS:  # a trained head's assignment would otherwise override the fit
        stale = os.path.join(args.out, f"{name}.npy")
        if os.path.exists(stale):
            os.remove(stale)
            print(f"fit: removed {stale} of the previous (trained) head")
    meta.update(
        {
            "format": "relocd NetVLAD head v1; arrays in the .npy files beside this one (see README.md)",
            "fit_images": [{"file": os.path.basename(p), "sha256": rm.sha256_file(p)} for p in paths],
            "fit_sizes": [list(s) for s in FIT_SIZES],
            "backbone_sha256": rm.sha256_file(rm.weights_path()),
            "numpy": np.__version__,
            "fitted_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "command": "relocd model fit --images ../shared/data/fit_images",
        }
    )
    with open(os.path.join(args.out, "head.json"), "w") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
    print(
        f"fit: {len(paths)} images, {meta['samples']} feature vectors, PCA-32 keeps "
        f"{meta['explained_variance_32']:.3f} of the variance, alpha_512 {meta['alpha_512']:.2f}, "
        f"alpha_1536 {meta['alpha_1536']:.2f}; head written to {args.out}"
    )


if __name__ == "__main__":
    main()
