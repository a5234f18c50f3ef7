"""Trains the descriptor head (channel squash + NetVLAD w_k, b_k, c_k) on cached features of the
frozen MobileNetV2 backbone, with the all-pair loss and/or NetVLAD's triplet loss (Kuse & Shen).

    .venv/bin/python model/train.py --config model/train/config.toml [--relocd target/release/relocd]
        [--set SECTION.KEY=VALUE ...]

(`relocd model train --config FILE [--set ...]` runs this with --relocd set to itself.) The config file's
comments document every key. Relative paths in it are resolved against the project directory.
Outputs under [output] dir: metrics.json (per-epoch figures of every loss), plots/*.png, and per
loss <loss>/head (the same files as model/head, for model/build.py) and <loss>/models/
relocd_netvlad_512.onnx. With --relocd, each head (and the initial one) is also scored on the
corridor with `relocd eval vpr`. The committed model/head is never written.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # the machine is shared: one core for the whole run

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tomllib  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
PROJECT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
import autograd  # noqa: E402

import build  # noqa: E402
import relocd_model as rm  # noqa: E402
import train_data as td  # noqa: E402
import train_head as th  # noqa: E402
import train_plots  # noqa: E402
import train_scenes  # noqa: E402

# section -> key -> (type, check(value) -> error text or None). Every key is required: the
# committed config states each value, so a missing key is an error, not a silent default.
_pos = lambda v: None if v > 0 else "must be > 0"  # noqa: E731
_nonneg = lambda v: None if v >= 0 else "must be >= 0"  # noqa: E731
_unit = lambda v: None if 0 < v < 1 else "must be in (0, 1)"  # noqa: E731
_angle = lambda v: None if 0 <= v <= 180 else "must be in [0, 180] degrees"  # noqa: E731
_any = lambda v: None  # noqa: E731


def _losses(v):
    bad = [x for x in v if x not in th.LOSSES]
    if not v or bad or len(set(v)) != len(v):
        return f"must be a non-empty list of distinct names from {list(th.LOSSES)}"
    return None


_files = lambda v: None if all(isinstance(x, str) for x in v) else "must be a list of mission files"  # noqa: E731
_share = lambda v: None if 0 <= v <= 1 else "must be in [0, 1]"  # noqa: E731
_at_least_1 = lambda v: None if v >= 1 else "must be >= 1"  # noqa: E731

SCHEMA = {
    "data": {
        "train_missions": (list, _files),
        "val_missions": (list, _files),
        "train_rooms": (int, _nonneg),
        "val_rooms": (int, _nonneg),
        "train_room_seed": (int, _nonneg),
        "val_room_seed": (int, _nonneg),
        "fit_images": (str, _any),
        "textures": (str, _any),
        "corridor": (str, _any),
        "backbone": (str, _any),
        "init_head": (str, _any),
        "cache_dir": (str, lambda v: None if v else "must not be empty"),
    },
    "tuples": {
        "positives": (int, _pos),
        "negatives": (int, _pos),
        "train_tuples": (int, _pos),
        "val_tuples": (int, _pos),
        "positive_min_overlap": (float, lambda v: None if 0 < v <= 1 else "must be in (0, 1]"),
        "positive_max_distance_m": (float, _pos),
        "positive_max_angle_deg": (float, _angle),
        "positive_min_gap_s": (float, _nonneg),
        "negative_max_overlap": (float, lambda v: None if 0 <= v < 1 else "must be in [0, 1)"),
        "other_room_negatives": (float, _share),
        "hard_negative_pool": (int, _nonneg),
        "corridor_negative_min_offset": (int, _pos),
        "seed": (int, _nonneg),
    },
    "augment": {
        "probability": (float, _share),
        "roll_deg_max": (float, _nonneg),
        "blur_sigma_px_max": (float, _nonneg),
        "gain_max": (float, _at_least_1),
        "gamma_max": (float, _at_least_1),
        "vignette_max": (float, _share),
        "noise_std_dn_max": (float, _nonneg),
    },
    "train": {
        "losses": (list, _losses),
        "frozen": (list, lambda v: None if all(x in th.PARAMS for x in v) and len(set(v)) == len(v) else f"must be a list of distinct names from {list(th.PARAMS)}"),
        "margin": (float, _pos),
        "epochs": (int, _pos),
        "batch_tuples": (int, _pos),
        "learning_rate": (float, _pos),
        "adadelta_rho": (float, _unit),
        "adadelta_eps": (float, _pos),
        "weight_decay": (float, _nonneg),
        "lr_decay": (float, _unit),
        "plateau_patience": (int, _pos),
    },
    "output": {"dir": (str, lambda v: None if v else "must not be empty")},
}


class ConfigError(Exception):
    pass


def load_config(path, overrides=()):
    """Reads and checks the TOML config, with `SECTION.KEY=VALUE` overrides (TOML values)
    applied first; every error names the file (or the override) and the key."""
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except OSError as e:
        raise ConfigError(f"{path}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    for o in overrides:
        name, sep, value = o.partition("=")
        section, dot, key = name.strip().partition(".")
        if not sep or not dot or section not in SCHEMA or key not in SCHEMA[section]:
            raise ConfigError(f"--set {o!r}: expected SECTION.KEY=VALUE with a key of the config (e.g. tuples.seed=1)")
        try:
            v = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            raise ConfigError(f"--set {o!r}: the value is not TOML (strings need quotes)") from None
        raw.setdefault(section, {})[key] = v
    cfg = {}
    for section, keys in SCHEMA.items():
        got = raw.get(section)
        if not isinstance(got, dict):
            raise ConfigError(f"{path}: [{section}]: missing section")
        unknown = sorted(set(got) - set(keys))
        if unknown:
            raise ConfigError(f"{path}: [{section}] {unknown[0]}: unknown key")
        cfg[section] = {}
        for key, (typ, check) in keys.items():
            if key not in got:
                raise ConfigError(f"{path}: [{section}] {key}: missing")
            v = got[key]
            if typ is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if not isinstance(v, typ) or isinstance(v, bool):
                raise ConfigError(f"{path}: [{section}] {key}: expected {typ.__name__}, found {v!r}")
            err = check(v)
            if err:
                raise ConfigError(f"{path}: [{section}] {key} = {v!r}: {err}")
            cfg[section][key] = v
    unknown = sorted(set(raw) - set(SCHEMA))
    if unknown:
        raise ConfigError(f"{path}: [{unknown[0]}]: unknown section")
    d = cfg["data"]
    if not (d["train_missions"] or d["train_rooms"]) or not (d["val_missions"] or d["val_rooms"]):
        raise ConfigError(f"{path}: [data]: training and validation each need missions or rooms (train_missions/train_rooms, val_missions/val_rooms)")
    if d["train_rooms"] and d["val_rooms"] and d["train_room_seed"] == d["val_room_seed"]:
        raise ConfigError(f"{path}: [data] val_room_seed: must differ from train_room_seed (validation rooms are held out)")
    if cfg["tuples"]["hard_negative_pool"] and cfg["tuples"]["hard_negative_pool"] < cfg["tuples"]["negatives"]:
        raise ConfigError(f"{path}: [tuples] hard_negative_pool: must be 0 (off) or >= negatives")
    for section, key in (("data", "backbone"), ("data", "init_head"), ("data", "cache_dir"), ("data", "fit_images"), ("data", "textures"), ("output", "dir")):
        cfg[section][key] = _in_project(cfg[section][key])
    cfg["data"]["train_missions"] = [_in_project(p) for p in cfg["data"]["train_missions"]]
    cfg["data"]["val_missions"] = [_in_project(p) for p in cfg["data"]["val_missions"]]
    if cfg["data"]["corridor"]:
        cfg["data"]["corridor"] = _in_project(cfg["data"]["corridor"])
    for key in ("train_missions", "val_missions"):
        for p in cfg["data"][key]:
            if not os.path.isfile(p):
                raise ConfigError(f"{path}: [data] {key}: {p} does not exist")
    if (d["train_rooms"] or d["val_rooms"]) and not os.path.isdir(d["fit_images"]):
        raise ConfigError(f"{path}: [data] fit_images: {d['fit_images']} is not a folder (the rooms' texture photographs)")
    if cfg["data"]["corridor"] and not os.path.isdir(cfg["data"]["corridor"]):
        raise ConfigError(f"{path}: [data] corridor: {cfg['data']['corridor']} is not a folder (\"\" leaves the corridor out)")
    return cfg


def _in_project(p):
    return p if os.path.isabs(p) else os.path.normpath(os.path.join(PROJECT, p))


class Split:
    """Frames of several sequences: features [F, N, C] and tuples indexing them."""

    def __init__(self, positives):
        self.m = positives
        self.features, self.tuples, self.names = [], [], []
        self.pools = []  # per sequence: (positive matrix, negative matrix, frame offset)

    def add_sequences(self, sources, cfg, relocd, count, rng, augmentation):
        """sources: (name, mission file, texture folder or None) of each sequence."""
        t = cfg["tuples"]
        cache = cfg["data"]["cache_dir"]
        per = [count // len(sources) + (i < count % len(sources)) for i in range(len(sources))]
        for (name, mission, textures), k in zip(sources, per):
            seq = os.path.join(cache, "scenes", name)
            td.render_mission(relocd, mission, seq, textures)
            paths, times, centres, rotations, intrinsics, resolution = td.read_sequence(seq)
            points = td.wall_points(centres, rotations, intrinsics, resolution, td.room_size(mission))
            overlap = td.view_overlap(points, centres, rotations, intrinsics, resolution)
            aug = (augmentation, len(self.names)) if augmentation else None
            tag = "-aug" if aug else ""
            feats = td.cached_features(paths, cfg["data"]["backbone"], os.path.join(cache, "features", name + tag + ".npz"), aug)
            pos, neg = td.place_relations(times, centres, rotations, overlap, t)
            offset = sum(len(f) for f in self.features)
            self.features.append(feats)
            self.names.append(name)
            self.pools.append((pos, neg, offset))
            tup = self._draw(len(self.pools) - 1, k, t["negatives"], rng)
            if len(tup) == 0:
                raise td.DataError(f"{seq}: no frame has {t['positives']} positives and {t['negatives']} negatives under the [tuples] rule of the config")
            self.tuples.append(tup)
        self.features = np.concatenate(self.features)
        self.tuples = np.concatenate(self.tuples)

    def _draw(self, i, count, n, rng):
        pos, neg, off = self.pools[i]
        return td.draw_tuples(pos, neg, off, count, self.m, n, rng)

    def redraw(self, cfg, count, rng, params=None):
        """A fresh draw of `count` tuples over the same sequences (one per training epoch).
        A share of the negatives (other_room_negatives) comes from the other sequences; with a
        hard_negative_pool and the current params, each tuple keeps the n negatives of its pool
        that score highest against its query."""
        t = cfg["tuples"]
        pool = t["hard_negative_pool"] if params is not None else 0
        n = pool or t["negatives"]
        per = [count // len(self.pools) + (i < count % len(self.pools)) for i in range(len(self.pools))]
        tuples = np.concatenate([self._draw(i, k, n, rng) for i, k in enumerate(per)])
        tuples = td.other_room_negatives(tuples, 1 + t["positives"], self.ranges(), t["other_room_negatives"], rng)
        if pool:
            desc = describe_all(params, self.features)
            scores = np.einsum("td,tjd->tj", desc[tuples[:, 0]], desc[tuples[:, 1 + t["positives"]:]])
            keep = np.argsort(-scores, axis=1)[:, :t["negatives"]]
            negs = np.take_along_axis(tuples[:, 1 + t["positives"]:], keep, 1)
            tuples = np.concatenate([tuples[:, :1 + t["positives"]], negs], 1)
        return tuples

    def ranges(self):
        """(first frame, end) of each sequence in the concatenated features."""
        ends = [off for _, _, off in self.pools[1:]] + [len(self.features)]
        return [(off, end) for (_, _, off), end in zip(self.pools, ends)]


def tuple_stats(desc, rows, kind, margin):
    """Loss figures of tuples (rows: array [T, 1+m+n] or list of (q, P, N)) with descriptors desc."""
    losses, ranked, dps, dns = [], [], [], []
    if isinstance(rows, np.ndarray):
        m = (rows.shape[1] - 1) // 2
        rows = [(r[0], r[1:1 + m], r[1 + m:]) for r in rows]
    for q, p, n in rows:
        dp, dn = desc[p] @ desc[q], desc[n] @ desc[q]
        losses.append(float(th.tuple_losses(kind, desc[q][None], desc[p][None], desc[n][None], margin, np)[0]))
        ranked.append(float(np.mean(dp[:, None] > dn[None, :])))
        dps.extend(dp.tolist())
        dns.extend(dn.tolist())
    losses = np.array(losses)
    return {
        "loss": float(losses.mean()),
        "zero_loss_fraction": float(np.mean(losses == 0.0)),
        "ranked_fraction": float(np.mean(ranked)),
        "pos_mean": float(np.mean(dps)), "pos_std": float(np.std(dps)),
        "neg_mean": float(np.mean(dns)), "neg_std": float(np.std(dns)),
    }


def recall_at(desc_q, desc_r, gt, ks=(1, 5)):
    order = np.argsort(-(desc_q @ desc_r.T), axis=1)
    qs = [q for q in sorted(gt) if gt[q]]
    return {f"recall_at_{k}": float(np.mean([bool(set(order[q, :k]) & gt[q]) for q in qs])) for k in ks}


def describe_all(params, feats, chunk=64):
    return np.concatenate([th.describe(params, feats[i:i + chunk].astype(np.float64), np) for i in range(0, len(feats), chunk)])


def evaluate(params, kind, cfg, train, train_fixed, val, corridor):
    margin = cfg["train"]["margin"]
    out = {"train": tuple_stats(describe_all(params, train.features), train_fixed, kind, margin)}
    out["val_scene"] = tuple_stats(describe_all(params, val.features), val.tuples, kind, margin)
    if corridor:
        feats, nq, rows, gt = corridor
        d = describe_all(params, feats)
        out["corridor"] = tuple_stats(d, rows, kind, margin)
        out["corridor"].update(recall_at(d[:nq], d[nq:], gt))
    return out


def train_one(kind, params, cfg, train, train_fixed, val, corridor, seed):
    """Trains one loss from params; returns (params, per-epoch metrics, seconds)."""
    c = cfg["train"]
    params = {k: v.copy() for k, v in params.items()}
    opt = th.AdaDelta(params, c["adadelta_rho"], c["adadelta_eps"], c["weight_decay"], frozen=c["frozen"])
    grad = autograd.value_and_grad(th.batch_loss)
    rng = np.random.default_rng(seed)  # the same draws for every loss
    lr, best, since_best = c["learning_rate"], np.inf, 0
    history = [{"epoch": 0, "lr": lr, "seconds": 0.0, **evaluate(params, kind, cfg, train, train_fixed, val, corridor)}]
    start_loss = history[0]["train"]["loss"]
    history[0]["train"]["loss_rel"] = 1.0
    _progress(kind, history[0], c["epochs"])
    t_start = time.time()
    for epoch in range(1, c["epochs"] + 1):
        tuples = train.redraw(cfg, len(train_fixed), rng, params)
        tuples = tuples[rng.permutation(len(tuples))]
        batches = range(0, len(tuples), c["batch_tuples"])
        running = []
        for bi, i in enumerate(batches):
            batch = tuples[i:i + c["batch_tuples"]]
            frames, local = np.unique(batch, return_inverse=True)
            value, g = grad(params, train.features[frames].astype(np.float64), local.reshape(batch.shape), kind, c["margin"])
            opt.step(params, g, lr)
            running.append(float(value))
            if (bi + 1) % 25 == 0 or bi + 1 == len(batches):
                print(f"train {kind}: epoch {epoch}/{c['epochs']} batch {bi + 1}/{len(batches)} "
                      f"running loss {np.mean(running):.4f} lr {lr:.3g}", flush=True)
        metrics = {"epoch": epoch, "lr": lr, "seconds": time.time() - t_start}
        metrics.update(evaluate(params, kind, cfg, train, train_fixed, val, corridor))
        metrics["train"]["loss_rel"] = metrics["train"]["loss"] / start_loss if start_loss > 0 else 0.0
        metrics["train"]["running_loss"] = float(np.mean(running))
        history.append(metrics)
        _progress(kind, metrics, c["epochs"])
        val_loss = metrics["val_scene"]["loss"]
        if val_loss < best:
            best, since_best = val_loss, 0
        else:
            since_best += 1
            if since_best >= c["plateau_patience"]:
                lr *= c["lr_decay"]
                since_best = 0
                print(f"train {kind}: validation loss plateaued, learning rate -> {lr:.3g}", flush=True)
    return params, history, time.time() - t_start


def _progress(kind, m, epochs):
    tr, v = m["train"], m["val_scene"]
    line = (f"train {kind}: epoch {m['epoch']}/{epochs} loss/start {tr['loss_rel']:.3f} zero-loss {tr['zero_loss_fraction']:.3f} "
            f"| val scene ranked {v['ranked_fraction']:.3f} <q,P> {v['pos_mean']:.3f}+-{v['pos_std']:.3f} "
            f"<q,N> {v['neg_mean']:.3f}+-{v['neg_std']:.3f}")
    if "corridor" in m:
        line += f" | corridor ranked {m['corridor']['ranked_fraction']:.3f} R@1 {m['corridor']['recall_at_1']:.3f}"
    print(line, flush=True)


def export_head(params, init_head_dir, out_dir, meta):
    """Writes a trained head in model/head's file set: squash, centres and the free assignment
    from training; the 1536-D variant's arrays and alpha copied from the initial head."""
    os.makedirs(out_dir, exist_ok=True)
    arrays = {
        "squash_weight": params["squash_weight"],
        "squash_bias": params["squash_bias"],
        "centroids_512": params["centroids"],
        "assign_weight_512": params["assign_weight"],
        "assign_bias_512": params["assign_bias"],
    }
    for name, a in arrays.items():
        np.save(os.path.join(out_dir, f"{name}.npy"), a.astype(np.float32))
    shutil.copyfile(os.path.join(init_head_dir, "centroids_1536.npy"), os.path.join(out_dir, "centroids_1536.npy"))
    with open(os.path.join(init_head_dir, "head.json")) as f:
        init_meta = json.load(f)
    head_json = {
        "alpha_1536": init_meta["alpha_1536"],
        "format": "relocd NetVLAD head v2 (trained: free soft assignment in assign_*_512.npy); see README.md",
        **meta,
    }
    with open(os.path.join(out_dir, "head.json"), "w") as f:
        json.dump(head_json, f, indent=2)
        f.write("\n")


def eval_vpr(relocd, model, corridor, out_dir):
    """Corridor Recall@1/@5 and PR-AUC of an ONNX model with `relocd eval vpr` (the daemon's code)."""
    params = os.path.join(out_dir, "eval_params.yaml")
    with open(params, "w") as f:
        # A params file's relative paths are taken from its own folder: name the model absolutely.
        f.write(f"descriptor:\n  model_path: {json.dumps(os.path.abspath(model))}\n")
    r = subprocess.run([relocd, "eval", "vpr", "--dataset", corridor, "--params", params, "--json",
                        "--plot", os.path.join(out_dir, "vpr_pr.png")], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"relocd eval vpr on {model} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def plot_all(results, plot_dir):
    os.makedirs(plot_dir, exist_ok=True)
    kinds = list(results)

    def series(getter, band=None):
        out = []
        for k in kinds:
            h = results[k]["history"]
            out.append((k, [m["epoch"] for m in h], [getter(m) for m in h], [band(m) for m in h] if band else None))
        return out

    train_plots.line_plot(os.path.join(plot_dir, "loss_rel.png"), "training loss / its start (fixed training tuples)", "epoch",
                          series(lambda m: m["train"]["loss_rel"]))
    train_plots.line_plot(os.path.join(plot_dir, "zero_loss.png"), "fraction of zero-loss training tuples", "epoch",
                          series(lambda m: m["train"]["zero_loss_fraction"]))
    ranked = []
    for part in ("val_scene", "corridor"):
        if part in results[kinds[0]]["history"][0]:
            ranked += [(f"{k} {part}", xs, ys, None) for k, xs, ys, _ in series(lambda m, p=part: m[p]["ranked_fraction"])]
    train_plots.line_plot(os.path.join(plot_dir, "val_ranked.png"), "validation (P, N) pairs ranked <q,P> > <q,N>", "epoch", ranked)
    spread = []
    for k, xs, ys, band in series(lambda m: m["val_scene"]["pos_mean"], lambda m: (m["val_scene"]["pos_mean"] - m["val_scene"]["pos_std"], m["val_scene"]["pos_mean"] + m["val_scene"]["pos_std"])):
        spread.append((f"{k} <q,P>", xs, ys, band))
    for k, xs, ys, band in series(lambda m: m["val_scene"]["neg_mean"], lambda m: (m["val_scene"]["neg_mean"] - m["val_scene"]["neg_std"], m["val_scene"]["neg_mean"] + m["val_scene"]["neg_std"])):
        spread.append((f"{k} <q,N>", xs, ys, band))
    train_plots.line_plot(os.path.join(plot_dir, "val_separation.png"), "validation scene: mean +- std of <q,P> and <q,N>", "epoch", spread)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--relocd", help="relocd binary: renders missing scenes and scores heads with `relocd eval vpr`")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="overrides one config value (TOML syntax), checked like the file's; repeatable")
    args = ap.parse_args()
    try:
        cfg = load_config(args.config, args.set)
        run(cfg, args)
    except (ConfigError, td.DataError, RuntimeError, ValueError, OSError) as e:  # each names its file
        sys.exit(f"train: {e}")


def run(cfg, args):
    t0, load0 = time.time(), os.getloadavg()
    rng = np.random.default_rng(cfg["tuples"]["seed"])
    out_dir = cfg["output"]["dir"]
    os.makedirs(out_dir, exist_ok=True)
    train, val = td_split(cfg, args.relocd, "train", rng), td_split(cfg, args.relocd, "val", rng)
    corridor = None
    if cfg["data"]["corridor"]:
        qp, rp, gt = td.read_corridor(cfg["data"]["corridor"])
        feats = td.cached_features(qp + rp, cfg["data"]["backbone"], os.path.join(cfg["data"]["cache_dir"], "features", "corridor.npz"))
        rows = td.corridor_tuples(gt, len(rp), 0, len(qp), cfg["tuples"]["negatives"], cfg["tuples"]["corridor_negative_min_offset"], rng)
        corridor = (feats, len(qp), rows, gt)
    head, _ = rm.load_head(cfg["data"]["init_head"])
    init, alpha = th.coupled_init(head, train.features[:: max(1, len(train.features) // 200)])
    print(f"train: {len(train.features)} training frames ({', '.join(train.names)}), {len(train.tuples)} tuples/epoch; "
          f"{len(val.features)} validation frames ({', '.join(val.names)}), {len(val.tuples)} tuples"
          f"{f'; corridor {len(corridor[2])} queries' if corridor else ''}; coupled init alpha {alpha:.2f}", flush=True)
    results = {}
    for kind in cfg["train"]["losses"]:
        params, history, seconds = train_one(kind, init, cfg, train, train.tuples, val, corridor, cfg["tuples"]["seed"] + 1)
        head_dir = os.path.join(out_dir, kind, "head")
        export_head(params, cfg["data"]["init_head"], head_dir, {
            "trained_loss": kind,
            "init_head": os.path.relpath(cfg["data"]["init_head"], PROJECT),
            "init_alpha_512": alpha,
            "epochs": cfg["train"]["epochs"],
            "frozen": cfg["train"]["frozen"],
            "train_sequences": train.names,
            "backbone_sha256": rm.sha256_file(rm.weights_path()),
            "numpy": np.__version__,
            "trained_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "command": f"relocd model train --config {os.path.relpath(os.path.abspath(args.config), PROJECT)}",
        })
        build.build(head_dir, os.path.join(out_dir, kind, "models"), ("netvlad_512",))
        results[kind] = {"history": history, "train_seconds": seconds}
    if args.relocd and cfg["data"]["corridor"]:
        before_dir = os.path.join(out_dir, "before")
        build.build(cfg["data"]["init_head"], os.path.join(before_dir, "models"), ("netvlad_512",))
        vpr = {"before": eval_vpr(args.relocd, os.path.join(before_dir, "models", rm.MODEL_FILES["netvlad_512"]), cfg["data"]["corridor"], before_dir)}
        for kind in results:
            vpr[kind] = eval_vpr(args.relocd, os.path.join(out_dir, kind, "models", rm.MODEL_FILES["netvlad_512"]), cfg["data"]["corridor"], os.path.join(out_dir, kind))
        for name, v in vpr.items():
            print(f"train: corridor via relocd eval vpr, {name}: R@1 {v['recall_at_1']:.3f} R@5 {v['recall_at_5']:.3f} PR-AUC {v['pr_auc']:.3f}", flush=True)
    else:
        vpr = None
    plot_all(results, os.path.join(out_dir, "plots"))
    summary = {
        "config": cfg,
        "results": results,
        "corridor_eval_vpr": vpr,
        "wall_seconds": time.time() - t0,
        "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
        "cpu_count": os.cpu_count(),
    }
    with open(os.path.join(out_dir, "metrics.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(f"train: done in {summary['wall_seconds']:.0f} s; metrics {os.path.join(out_dir, 'metrics.json')}, plots {os.path.join(out_dir, 'plots')}", flush=True)


def td_split(cfg, relocd, part, rng):
    """The training ("train") or validation ("val") split: its missions and generated rooms.
    Only training frames are augmented."""
    d = cfg["data"]
    sources = [(os.path.splitext(os.path.basename(m))[0], m, None) for m in d[f"{part}_missions"]]
    if d[f"{part}_rooms"]:
        sources += train_scenes.generate(os.path.join(d["cache_dir"], "rooms"), d[f"{part}_rooms"], d[f"{part}_room_seed"], d["textures"], d["fit_images"])
    s = Split(cfg["tuples"]["positives"])
    s.add_sequences(sources, cfg, relocd, cfg["tuples"][f"{part}_tuples"], rng, cfg["augment"] if part == "train" else None)
    return s


if __name__ == "__main__":
    main()
