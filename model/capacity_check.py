"""How far can the head go on the corridor if it is trained on the corridor itself? A ceiling
check of the architecture (frozen MobileNetV2 to features.13, squash, NetVLAD K=16), not a way
to make a head: its heads are never written, and nothing here chooses anything of the product
(docs/training.md, "Ceiling check").

    .venv/bin/python model/capacity_check.py [--corridor ../shared/data/vpr/corridor]
        [--variant 512|1536] [--epochs 8]

The corridor's places are split at the middle; the head is trained with the all-pair loss on
tuples of one half (each query's ground-truth references as positives, references of that half
at least 6 places away as negatives) and scored after every epoch on the queries of the other
half (3 places of margin at the split) against all references. Both directions are run.
"""

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")

import autograd  # noqa: E402
import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import relocd_model as rm  # noqa: E402
import train_data as td  # noqa: E402
import train_head as th  # noqa: E402

TUPLES_PER_EPOCH = 400
BATCH = 8
MARGIN = 0.1
SPLIT_GAP = 3  # places left out on each side of the split
NEGATIVE_MIN_OFFSET = 6


def recall(params, feats, nq, gt, queries):
    d = np.concatenate([th.describe(params, feats[i:i + 64].astype(np.float64), np) for i in range(0, len(feats), 64)])
    order = np.argsort(-(d[:nq] @ d[nq:].T), axis=1)
    return np.mean([order[q, 0] in gt[q] for q in queries]), np.mean([bool(set(order[q, :5]) & gt[q]) for q in queries])


def run(feats, nq, gt, init, first_half, epochs, seed):
    split = nq // 2
    train_q = [q for q in range(nq) if (q < split) == first_half and gt[q]]
    test_q = [q for q in range(nq) if (q >= split + SPLIT_GAP if first_half else q < split - SPLIT_GAP) and gt[q]]
    train_refs = [r for r in range(len(feats) - nq) if (r < split) == first_half]
    rng = np.random.default_rng(seed)
    params = {k: v.copy() for k, v in init.items()}
    opt = th.AdaDelta(params, 0.95, 1e-6, 0.001)
    grad = autograd.value_and_grad(th.batch_loss)
    out = [recall(params, feats, nq, gt, test_q)]
    for _ in range(epochs):
        rows = []
        for _ in range(TUPLES_PER_EPOCH):
            q = rng.choice(train_q)
            pos = [r for r in sorted(gt[q]) if r in train_refs] or sorted(gt[q])
            far = [r for r in train_refs if min(abs(r - g) for g in gt[q]) >= NEGATIVE_MIN_OFFSET]
            rows.append(np.concatenate([[q], nq + rng.choice(pos, 6), nq + rng.choice(far, 6, replace=False)]))
        rows = np.array(rows)
        for i in range(0, len(rows), BATCH):
            b = rows[i:i + BATCH]
            frames, local = np.unique(b, return_inverse=True)
            _, g = grad(params, feats[frames].astype(np.float64), local.reshape(b.shape), "all_pair", MARGIN)
            opt.step(params, g, 1.0)
        out.append(recall(params, feats, nq, gt, test_q))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--corridor", default=os.path.join(HERE, "..", "..", "shared", "data", "vpr", "corridor"))
    ap.add_argument("--variant", choices=("512", "1536"), default="512")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--backbone", default=os.path.join(HERE, "..", "build", "models", rm.MODEL_FILES["backbone"]))
    args = ap.parse_args()
    if args.epochs < 1:
        sys.exit("capacity_check: --epochs must be >= 1")
    try:
        queries, refs, gt = td.read_corridor(args.corridor)
        feats = td.cached_features(queries + refs, args.backbone, os.path.join(HERE, "..", "build", "train", "features", "corridor.npz"))
    except td.DataError as e:
        sys.exit(f"capacity_check: {e}")
    head, _ = rm.load_head(os.path.join(HERE, "head"))
    if args.variant == "1536":  # no squash: an identity in the squash's place
        eye = np.eye(rm.BACKBONE_DIM, dtype=np.float32)
        head = dict(head, squash_weight=eye, squash_bias=np.zeros(rm.BACKBONE_DIM, np.float32), centroids_512=head["centroids_1536"])
    init, _ = th.coupled_init(head, feats)
    for first_half in (True, False):
        scores = run(feats, len(queries), gt, init, first_half, args.epochs, seed=0)
        name = "train first half, test second" if first_half else "train second half, test first"
        r1 = [s[0] for s in scores[1:]]
        print(f"{args.variant}-D, {name}: held-out R@1 by epoch " + " ".join(f"{s[0]:.3f}" for s in scores)
              + " | R@5 " + " ".join(f"{s[1]:.3f}" for s in scores)
              + f" | trained epochs: best {max(r1):.3f}, last {r1[-1]:.3f}, mean {np.mean(r1):.3f}", flush=True)


if __name__ == "__main__":
    main()
