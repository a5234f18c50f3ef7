"""Data for model/train.py: rendered sequences with ground-truth camera poses, the VPR-Bench
corridor, cached backbone features, and the (query, positives, negatives) tuples.

A frame's place is its left camera's centre and optical axis in the ground-truth world frame
(EuRoC ASL layout: the body pose of state_groundtruth_estimate0 composed with cam0's T_BS).
"""

import hashlib
import os
import re
import subprocess

import numpy as np
from PIL import Image

import relocd_model as rm

INPUT_SIZE = (320, 240)  # descriptor.input_width/height of params/default.yaml
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


class DataError(Exception):
    """Bad or missing training data; the message names the file."""


def quat_wxyz_to_matrix(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def read_t_bs(sensor_yaml):
    """cam0's T_BS (4x4) from an ASL sensor.yaml (OpenCV YAML, so parsed by pattern)."""
    try:
        text = open(sensor_yaml).read()
    except OSError as e:
        raise DataError(f"{sensor_yaml}: {e.strerror}") from None
    m = re.search(r"T_BS:.*?data:\s*\[([^\]]*)\]", text, re.S)
    if not m:
        raise DataError(f"{sensor_yaml}: no T_BS data list")
    values = [float(v) for v in m.group(1).replace("\n", " ").split(",") if v.strip()]
    if len(values) != 16:
        raise DataError(f"{sensor_yaml}: T_BS has {len(values)} values, expected 16")
    return np.array(values).reshape(4, 4)


def read_sequence(seq_dir):
    """Frames of an ASL sequence with ground truth: (image paths, times s, camera centres [F, 3],
    optical axes [F, 3]). Frames without a ground-truth row within 1 ms are left out."""
    mav0 = os.path.join(seq_dir, "mav0")
    frames_csv = os.path.join(mav0, "cam0", "data.csv")
    gt_csv = os.path.join(mav0, "state_groundtruth_estimate0", "data.csv")
    for f in (frames_csv, gt_csv):
        if not os.path.isfile(f):
            raise DataError(f"{f} is missing (expected an EuRoC ASL sequence in {seq_dir})")
    t_bs = read_t_bs(os.path.join(mav0, "cam0", "sensor.yaml"))
    gt = np.loadtxt(gt_csv, delimiter=",", comments="#", ndmin=2)
    if gt.shape[1] < 8:
        raise DataError(f"{gt_csv}: expected at least 8 columns (t, p xyz, q wxyz)")
    paths, times, centres, axes = [], [], [], []
    for line in open(frames_csv):
        if line.startswith("#") or not line.strip():
            continue
        stamp, name = (s.strip() for s in line.split(",", 1))
        i = int(np.argmin(np.abs(gt[:, 0] - float(stamp))))
        if abs(gt[i, 0] - float(stamp)) > 1e6:
            continue
        r_wb = quat_wxyz_to_matrix(gt[i, 4:8])
        centres.append(gt[i, 1:4] + r_wb @ t_bs[:3, 3])
        axes.append(r_wb @ t_bs[:3, :3] @ np.array([0.0, 0.0, 1.0]))
        paths.append(os.path.join(mav0, "cam0", "data", name))
        times.append(float(stamp) * 1e-9)
    if not paths:
        raise DataError(f"{frames_csv}: no frame has a ground-truth pose in {gt_csv}")
    return paths, np.array(times), np.array(centres), np.array(axes)


def render_mission(relocd, mission, out_dir):
    """Renders a mission with `relocd sitl render` unless out_dir already holds it."""
    done = os.path.join(out_dir, ".rendered-from")
    stamp = hashlib.sha256(open(mission, "rb").read()).hexdigest()
    if os.path.isfile(done) and open(done).read() == stamp:
        return
    if not relocd:
        raise DataError(f"{out_dir} is not rendered yet and no relocd binary was given to render {mission}")
    print(f"train: rendering {mission} into {out_dir}", flush=True)
    r = subprocess.run([relocd, "sitl", "render", mission, "--out", out_dir], capture_output=True, text=True)
    if r.returncode != 0:
        raise DataError(f"rendering {mission} failed:\n{r.stderr[-2000:]}")
    with open(done, "w") as f:
        f.write(stamp)


def list_images(folder):
    if not os.path.isdir(folder):
        raise DataError(f"{folder} is not a folder")
    files = sorted(f for f in os.listdir(folder) if f.lower().endswith(IMAGE_SUFFIXES))
    if not files:
        raise DataError(f"no images in {folder}")
    return [os.path.join(folder, f) for f in files]


def read_corridor(folder):
    """VPR-Bench folder: (query paths, ref paths, {query index: set of ref indices})."""
    queries, refs = list_images(os.path.join(folder, "query")), list_images(os.path.join(folder, "ref"))
    gt_file = os.path.join(folder, "ground_truth.csv")
    if not os.path.isfile(gt_file):
        raise DataError(f"{gt_file} is missing")
    gt = {}
    for n, line in enumerate(open(gt_file), 1):
        if line.startswith("#") or not line.strip():
            continue
        try:
            q, matches = line.split(",", 1)
            gt[int(q)] = {int(r) for r in matches.split()}
        except ValueError:
            raise DataError(f"{gt_file}:{n}: expected 'query_index,ref indices'") from None
    return queries, refs, gt


def to_input(path):
    """An image file as the daemon feeds it: grey, resized to 320x240 (area averaging when
    shrinking, bilinear when enlarging, like src/descriptor.rs), grey in all three channels."""
    gray = Image.open(path).convert("L")
    shrink = gray.width > INPUT_SIZE[0] or gray.height > INPUT_SIZE[1]
    gray = gray.resize(INPUT_SIZE, Image.BOX if shrink else Image.BILINEAR)
    return rm.gray_to_input(np.asarray(gray))


def cached_features(paths, backbone_onnx, cache_file):
    """Backbone features.13 of each image as float32 [F, h*w, 96], cached in cache_file (keyed
    by the backbone file's hash and the image list)."""
    import onnxruntime as ort

    if not os.path.isfile(backbone_onnx):
        raise DataError(f"{backbone_onnx} is missing: run ./setup.sh (or relocd model build)")
    key = hashlib.sha256((rm.sha256_file(backbone_onnx) + "\n".join(paths)).encode()).hexdigest()
    if os.path.isfile(cache_file):
        with np.load(cache_file) as z:
            if str(z["key"]) == key:
                return z["features"]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(backbone_onnx, opts, providers=["CPUExecutionProvider"])
    rows = []
    for i, p in enumerate(paths):
        (f,) = sess.run(None, {"image": to_input(p)})
        rows.append(f[0].reshape(f.shape[1], -1).T)
        if (i + 1) % 100 == 0:
            print(f"train: backbone features {i + 1}/{len(paths)} for {os.path.basename(cache_file)}", flush=True)
    feats = np.stack(rows).astype(np.float32)
    os.makedirs(os.path.dirname(cache_file), exist_ok=True)
    np.savez(cache_file + ".tmp.npz", features=feats, key=key)
    os.replace(cache_file + ".tmp.npz", cache_file)
    return feats


def place_relations(times, centres, axes, rule):
    """Boolean matrices (positive [F, F], negative [F, F]) of a sequence by the tuple rule:
    positive = within pos_distance_m and pos_angle_deg and at least min_gap_s apart in time;
    negative = at least neg_distance_m apart or viewing directions neg_angle_deg apart."""
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    angle = np.degrees(np.arccos(np.clip(axes @ axes.T, -1.0, 1.0)))
    gap = np.abs(times[:, None] - times[None])
    pos = (dist <= rule["positive_max_distance_m"]) & (angle <= rule["positive_max_angle_deg"])
    pos &= gap >= rule["positive_min_gap_s"]
    neg = (dist >= rule["negative_min_distance_m"]) | (angle >= rule["negative_min_angle_deg"])
    return pos, neg


def draw_tuples(pos, neg, offset, count, m, n, rng):
    """`count` tuples (q, m positives, n negatives) as global frame indices (local + offset),
    queries drawn without replacement while possible, from those with >= m positives and >= n
    negatives."""
    eligible = np.flatnonzero((pos.sum(1) >= m) & (neg.sum(1) >= n))
    if len(eligible) == 0:
        return np.zeros((0, 1 + m + n), np.int64)
    qs = rng.permutation(np.resize(rng.permutation(eligible), count))
    out = np.empty((len(qs), 1 + m + n), np.int64)
    for row, q in enumerate(qs):
        out[row, 0] = q
        out[row, 1:1 + m] = rng.choice(np.flatnonzero(pos[q]), m, replace=False)
        out[row, 1 + m:] = rng.choice(np.flatnonzero(neg[q]), n, replace=False)
    return out + offset


def corridor_tuples(gt, n_refs, offset_q, offset_r, n, min_offset, rng):
    """One validation tuple per corridor query with ground truth: its ground-truth references as
    positives (their number varies, so the rows are a list) and n references at least
    min_offset indices away from every match as negatives."""
    rows = []
    for q in sorted(gt):
        matches = sorted(gt[q])
        if not matches:
            continue
        far = [r for r in range(n_refs) if min(abs(r - g) for g in matches) >= min_offset]
        negs = rng.choice(far, n, replace=False)
        rows.append((q + offset_q, np.array(matches) + offset_r, negs + offset_r))
    return rows
