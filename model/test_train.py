"""Checks of the head training (run by `cargo test --test model_train`).

    .venv/bin/python model/test_train.py --gradients
    .venv/bin/python model/test_train.py --relations
    .venv/bin/python model/test_train.py --export RUN_DIR/LOSS --image PNG

--gradients: both losses equal an explicit double loop over (P_i, N_j) written from the issue's
formulas, and autograd's gradient of the batch loss w.r.t. every head array matches central
finite differences (float64, step 1e-6) within a relative error of 1e-5 (|fd - ad| /
max(|fd| + |ad|, 1e-3)) on 40 coordinates
and along a random direction, at a point where hinges are active (non-zero gradient).
--relations: view overlap and the positive/negative rule on hand-placed cameras.
--export: the ONNX relocd_netvlad_512 built from a trained head agrees with the training
network (backbone ONNX, then train_head.describe with the exported arrays) on a real image,
each component within 1e-5 (float32 graph vs float64 numpy).
Prints one "... ok" line per passing check; exits non-zero on failure.
"""

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import autograd  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import relocd_model as rm  # noqa: E402
import train_data as td  # noqa: E402
import train_head as th  # noqa: E402

FD_STEP = 1e-6
FD_REL_TOL = 1e-5
FD_FLOOR = 1e-3  # denominator floor: central differences carry ~1e-9 absolute round-off
EXPORT_ATOL = 1e-5


def explicit_loss(kind, q, p, n, margin):
    """The issue's formulas for one tuple, as loops."""
    dp = [float(q @ pi) for pi in p]
    dn = [float(q @ nj) for nj in n]
    if kind == "all_pair":
        return sum(max(0.0, b - a + margin) for a in dp for b in dn)
    return sum(max(0.0, b - min(dp) + margin) for b in dn)


def check_gradients():
    here = os.path.dirname(os.path.abspath(__file__))
    head, _ = rm.load_head(os.path.join(here, "head"))
    rng = np.random.default_rng(3)
    # ReLU6-like non-negative features, 4 tuples over 20 frames of 12 locations each.
    feats = np.clip(rng.normal(0.5, 1.0, (20, 12, rm.BACKBONE_DIM)), 0.0, 6.0)
    tuples = np.stack([rng.permutation(20)[:13] for _ in range(4)])
    params, _ = th.coupled_init(head, feats)
    params = {k: v + rng.normal(0, 0.01 * (np.abs(v).mean() + 1e-3), v.shape) for k, v in params.items()}
    margin = 0.3
    failures = 0
    for kind in th.LOSSES:
        d = th.describe(params, feats, np)
        want = np.mean([explicit_loss(kind, d[t[0]], d[t[1:7]], d[t[7:]], margin) for t in tuples])
        got = float(th.batch_loss(params, feats, tuples, kind, margin))
        ok = abs(got - want) <= 1e-12 * max(1.0, want) and want > 0
        print(f"{kind} loss {got:.6f} vs explicit loop {want:.6f} {'ok' if ok else 'FAIL'}")
        failures += not ok

        grads = autograd.grad(th.batch_loss)(params, feats, tuples, kind, margin)
        norm = np.sqrt(sum((g * g).sum() for g in grads.values()))

        def f(p):
            return float(th.batch_loss(p, feats, tuples, kind, margin))

        worst = 0.0
        for i in range(40):
            name = th.PARAMS[i % len(th.PARAMS)]
            idx = tuple(rng.integers(s) for s in params[name].shape)
            plus = {k: v.copy() for k, v in params.items()}
            minus = {k: v.copy() for k, v in params.items()}
            plus[name][idx] += FD_STEP
            minus[name][idx] -= FD_STEP
            fd = (f(plus) - f(minus)) / (2 * FD_STEP)
            ad = grads[name][idx]
            worst = max(worst, abs(fd - ad) / max(abs(fd) + abs(ad), FD_FLOOR))
        direction = {k: rng.normal(size=v.shape) for k, v in params.items()}
        plus = {k: v + FD_STEP * direction[k] for k, v in params.items()}
        minus = {k: v - FD_STEP * direction[k] for k, v in params.items()}
        fd = (f(plus) - f(minus)) / (2 * FD_STEP)
        ad = sum((grads[k] * direction[k]).sum() for k in params)
        dir_err = abs(fd - ad) / max(abs(fd) + abs(ad), 1e-12)
        ok = norm > 1e-3 and worst <= FD_REL_TOL and dir_err <= FD_REL_TOL
        print(f"{kind} gradient |g| {norm:.3e}: worst relative error over 40 coordinates {worst:.2e}, "
              f"along a random direction {dir_err:.2e} {'ok' if ok else 'FAIL'}")
        failures += not ok
    return failures


def check_export(loss_dir, image, backbone):
    import onnxruntime as ort

    head, _ = rm.load_head(os.path.join(loss_dir, "head"))
    params = {
        "squash_weight": head["squash_weight"].astype(np.float64),
        "squash_bias": head["squash_bias"].astype(np.float64),
        "assign_weight": head["assign_512"][0].astype(np.float64),
        "assign_bias": head["assign_512"][1].astype(np.float64),
        "centroids": head["centroids_512"].astype(np.float64),
    }
    x = td.to_input(image)
    sess_b = ort.InferenceSession(backbone, providers=["CPUExecutionProvider"])
    (f,) = sess_b.run(None, {"image": x})
    want = th.describe(params, f[0].reshape(f.shape[1], -1).T[None].astype(np.float64), np)[0]
    model = os.path.join(loss_dir, "models", rm.MODEL_FILES["netvlad_512"])
    sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    (got,) = sess.run(None, {"image": x})
    err = float(np.abs(got[0] - want).max())
    ok = got.shape == (1, 512) and err <= EXPORT_ATOL
    print(f"export {model}: max |onnx - training network| = {err:.2e} {'ok' if ok else 'FAIL'}")
    return int(not ok)


def _yaw_camera(yaw_deg):
    """Camera-to-world rotation of a level camera looking along ENU heading yaw (x right,
    y down, z forward)."""
    y = np.radians(yaw_deg)
    forward = np.array([np.cos(y), np.sin(y), 0.0])
    right = np.array([np.sin(y), -np.cos(y), 0.0])
    return np.stack([right, np.array([0.0, 0.0, -1.0]), forward], 1)


def check_relations():
    """View overlap and the tuple rule on hand-placed cameras in an 8 x 6 x 3 m room: a camera
    facing the south wall, the same wall seen 40 degrees turned from 1 m further along (a
    positive at large viewpoint change), the same wall from the same spot (not a positive: too
    close in time), and the north wall (a negative)."""
    k, res, size = np.array([458.0, 457.0, 376.0, 240.0]), np.array([752.0, 480.0]), np.array([8.0, 6.0, 3.0])
    centres = np.array([[4.0, 1.5, 1.2], [3.0, 1.9, 1.2], [4.0, 1.5, 1.2], [4.0, 4.5, 1.2]])
    rotations = np.stack([_yaw_camera(a) for a in (-90.0, -50.0, -90.0, 90.0)])
    times = np.array([0.0, 10.0, 0.5, 20.0])
    points = td.wall_points(centres, rotations, k, res, size)
    failures = 0
    on_walls = np.all((points >= -1e-9) & (points <= size + 1e-9)) and np.allclose(points[0, :, 1], 0.0)
    ov = td.view_overlap(points, centres, rotations, k, res)
    rule = {"positive_min_overlap": 0.25, "positive_max_distance_m": 1.5, "positive_max_angle_deg": 60.0,
            "positive_min_gap_s": 2.0, "negative_max_overlap": 0.0}
    pos, neg = td.place_relations(times, centres, rotations, ov, rule)
    checks = [
        ("wall points lie on the room's walls", on_walls),
        ("a view overlaps itself fully", np.allclose(np.diag(ov), 1.0)),
        (f"the 40-degree turned view shares >= 0.25 both ways ({ov[0, 1]:.2f}, {ov[1, 0]:.2f})", min(ov[0, 1], ov[1, 0]) >= 0.25),
        ("it is a positive", pos[0, 1] and pos[1, 0]),
        ("the same view 0.5 s later is not (time gap)", not pos[0, 2]),
        ("the opposite wall shares nothing and is a negative", ov[0, 3] == 0 and neg[0, 3] and not neg[0, 1]),
    ]
    for text, ok in checks:
        print(f"relations: {text} {'ok' if ok else 'FAIL'}")
        failures += int(not ok)
    return failures


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gradients", action="store_true")
    ap.add_argument("--relations", action="store_true", help="check view overlap and the tuple rule")
    ap.add_argument("--export", help="a trained loss folder (<output dir>/<loss>)")
    ap.add_argument("--image", help="image for --export")
    ap.add_argument("--backbone", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "build", "models", rm.MODEL_FILES["backbone"]))
    args = ap.parse_args()
    failures = 0
    if args.gradients:
        failures += check_gradients()
    if args.relations:
        failures += check_relations()
    if args.export:
        if not args.image:
            sys.exit("--export needs --image")
        failures += check_export(args.export, args.image, args.backbone)
    if failures:
        sys.exit(f"{failures} check(s) failed")


if __name__ == "__main__":
    main()
