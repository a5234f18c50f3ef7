"""Data for model/train.py: rendered sequences with ground-truth camera poses, their view
overlap (wall footprints), camera augmentations, the VPR-Bench corridor, cached backbone
features, and the (query, positives, negatives) tuples.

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


def read_camera(sensor_yaml):
    """cam0 of an ASL sensor.yaml: (T_BS 4x4, intrinsics fu fv cu cv, resolution w h). OpenCV
    YAML, so parsed by pattern."""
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
    lists = {}
    for key, count in (("intrinsics", 4), ("resolution", 2)):
        m = re.search(key + r":\s*\[([^\]]*)\]", text)
        got = [float(v) for v in m.group(1).split(",")] if m else []
        if len(got) != count:
            raise DataError(f"{sensor_yaml}: {key} must be a list of {count} numbers")
        lists[key] = np.array(got)
    return np.array(values).reshape(4, 4), lists["intrinsics"], lists["resolution"]


def read_sequence(seq_dir):
    """Frames of an ASL sequence with ground truth: (image paths, times s, camera centres [F, 3],
    camera-to-world rotations [F, 3, 3] (columns: the camera's x right, y down, z optical axis),
    intrinsics, resolution). Frames without a ground-truth row within 1 ms are left out."""
    mav0 = os.path.join(seq_dir, "mav0")
    frames_csv = os.path.join(mav0, "cam0", "data.csv")
    gt_csv = os.path.join(mav0, "state_groundtruth_estimate0", "data.csv")
    for f in (frames_csv, gt_csv):
        if not os.path.isfile(f):
            raise DataError(f"{f} is missing (expected an EuRoC ASL sequence in {seq_dir})")
    t_bs, intrinsics, resolution = read_camera(os.path.join(mav0, "cam0", "sensor.yaml"))
    gt = np.loadtxt(gt_csv, delimiter=",", comments="#", ndmin=2)
    if gt.shape[1] < 8:
        raise DataError(f"{gt_csv}: expected at least 8 columns (t, p xyz, q wxyz)")
    paths, times, centres, rotations = [], [], [], []
    for line in open(frames_csv):
        if line.startswith("#") or not line.strip():
            continue
        stamp, name = (s.strip() for s in line.split(",", 1))
        i = int(np.argmin(np.abs(gt[:, 0] - float(stamp))))
        if abs(gt[i, 0] - float(stamp)) > 1e6:
            continue
        r_wb = quat_wxyz_to_matrix(gt[i, 4:8])
        centres.append(gt[i, 1:4] + r_wb @ t_bs[:3, 3])
        rotations.append(r_wb @ t_bs[:3, :3])
        paths.append(os.path.join(mav0, "cam0", "data", name))
        times.append(float(stamp) * 1e-9)
    if not paths:
        raise DataError(f"{frames_csv}: no frame has a ground-truth pose in {gt_csv}")
    return paths, np.array(times), np.array(centres), np.array(rotations), intrinsics, resolution


def room_size(mission):
    """The scene's room_size_m (x, y, z in metres) of a mission file."""
    m = re.search(r"room_size_m:\s*\[([^\]]*)\]", open(mission).read())
    size = [float(v) for v in m.group(1).split(",")] if m else []
    if len(size) != 3 or min(size) <= 0:
        raise DataError(f"{mission}: scene.room_size_m must be three positive numbers")
    return np.array(size)


# Image points whose wall footprints measure view overlap: a 5 x 4 grid inside the frame.
_GRID = np.stack(np.meshgrid(np.linspace(0.1, 0.9, 5), np.linspace(0.1, 0.9, 4)), -1).reshape(-1, 2)


def wall_points(centres, rotations, intrinsics, resolution, size):
    """Where each frame's grid rays meet the room's box [0, size] (world, [F, G, 3]). Obstacles
    are ignored: overlap is a property of the views, not of what stands in them."""
    fu, fv, cu, cv = intrinsics
    px = _GRID * resolution
    rays_c = np.stack([(px[:, 0] - cu) / fu, (px[:, 1] - cv) / fv, np.ones(len(px))], -1)  # [G, 3]
    rays = np.einsum("fij,gj->fgi", rotations, rays_c)  # [F, G, 3]
    c = centres[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rays > 0, (size - c) / rays, np.where(rays < 0, -c / rays, np.inf))
    return c + rays * t.min(-1, keepdims=True)


def view_overlap(points, centres, rotations, intrinsics, resolution, chunk=64):
    """overlap[a, b]: the share of frame a's wall points that frame b sees inside its image."""
    fu, fv, cu, cv = intrinsics
    w, h = resolution
    n = len(centres)
    out = np.zeros((n, n), np.float32)
    for a0 in range(0, n, chunk):
        p = points[a0:a0 + chunk]  # [A, G, 3]
        rel = p[:, None, :, :] - centres[None, :, None, :]  # [A, F, G, 3]
        cam = np.einsum("fji,afgj->afgi", rotations, rel)
        z = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = fu * cam[..., 0] / z + cu, fv * cam[..., 1] / z + cv
        inside = (z > 0.05) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        out[a0:a0 + chunk] = inside.mean(-1)
    return out


def render_mission(relocd, mission, out_dir, textures=None):
    """Renders a mission with `relocd sitl render` (textures: its texture folder, default the
    renderer's) unless out_dir already holds it."""
    done = os.path.join(out_dir, ".rendered-from")
    stamp = hashlib.sha256(open(mission, "rb").read()).hexdigest()
    if os.path.isfile(done) and open(done).read() == stamp:
        return
    if not relocd:
        raise DataError(f"{out_dir} is not rendered yet and no relocd binary was given to render {mission}")
    print(f"train: rendering {mission} into {out_dir}", flush=True)
    cmd = [relocd, "sitl", "render", mission, "--out", out_dir] + (["--textures", textures] if textures else [])
    r = subprocess.run(cmd, capture_output=True, text=True)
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


def resized_gray(path):
    """An image file as the daemon sees it: grey, resized to 320x240 (area averaging when
    shrinking, bilinear when enlarging, like crates/relocd-flight/src/place/descriptor.rs)."""
    gray = Image.open(path).convert("L")
    shrink = gray.width > INPUT_SIZE[0] or gray.height > INPUT_SIZE[1]
    return gray.resize(INPUT_SIZE, Image.BOX if shrink else Image.BILINEAR)


def to_input(path):
    """An image file as the daemon feeds it: resized_gray in all three channels."""
    return rm.gray_to_input(np.asarray(resized_gray(path)))


def augment(gray, rng, spec):
    """What real cameras add to an image (PIL grey in, uint8 array out), each with its own
    strength drawn up to the spec's maximum: a small roll, defocus blur, gain and gamma,
    vignetting (radial fall-off to the corners) and sensor noise."""
    from PIL import ImageFilter

    roll = rng.uniform(-1, 1) * spec["roll_deg_max"]
    img = gray.rotate(roll, resample=Image.BILINEAR, expand=False, fillcolor=0) if roll else gray
    sigma = rng.uniform(0, spec["blur_sigma_px_max"])
    if sigma > 0.3:
        img = img.filter(ImageFilter.GaussianBlur(sigma))
    x = np.asarray(img, np.float64) / 255.0
    gain = np.exp(rng.uniform(-1, 1) * np.log(spec["gain_max"]))
    gamma = np.exp(rng.uniform(-1, 1) * np.log(spec["gamma_max"]))
    x = np.clip(x * gain, 0, 1) ** gamma
    h, w = x.shape
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    x = x * (1 - rng.uniform(0, spec["vignette_max"]) * r2 / 2)
    x = x + rng.normal(0, rng.uniform(0, spec["noise_std_dn_max"]) / 255.0, x.shape)
    return np.clip(np.round(x * 255), 0, 255).astype(np.uint8)


def cached_features(paths, backbone_onnx, cache_file, augmentation=None):
    """Backbone features of each image as float32 [F, h*w, C], cached in cache_file (keyed by
    the backbone file's hash, the image list and the augmentation). augmentation = (spec, seed):
    each image is augmented with probability spec["probability"], by a draw seeded from (seed,
    image index), so a cache rebuilds identically."""
    import onnxruntime as ort

    if not os.path.isfile(backbone_onnx):
        raise DataError(f"{backbone_onnx} is missing: run ./setup.sh (or relocd model build)")
    key = hashlib.sha256((rm.sha256_file(backbone_onnx) + "\n".join(paths) + repr(augmentation)).encode()).hexdigest()
    if os.path.isfile(cache_file):
        with np.load(cache_file) as z:
            if str(z["key"]) == key:
                return z["features"]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(backbone_onnx, opts, providers=["CPUExecutionProvider"])
    rows = []
    for i, p in enumerate(paths):
        gray = resized_gray(p)
        if augmentation:
            spec, seed = augmentation
            rng = np.random.default_rng([seed, i])
            pixels = augment(gray, rng, spec) if rng.uniform() < spec["probability"] else np.asarray(gray)
        else:
            pixels = np.asarray(gray)
        (f,) = sess.run(None, {"image": rm.gray_to_input(pixels)})
        rows.append(f[0].reshape(f.shape[1], -1).T)
        if (i + 1) % 200 == 0:
            print(f"train: backbone features {i + 1}/{len(paths)} for {os.path.basename(cache_file)}", flush=True)
    feats = np.stack(rows).astype(np.float32)
    os.makedirs(os.path.dirname(cache_file), exist_ok=True)
    np.savez(cache_file + ".tmp.npz", features=feats, key=key)
    os.replace(cache_file + ".tmp.npz", cache_file)
    return feats


def place_relations(times, centres, rotations, overlap, rule):
    """Boolean matrices (positive [F, F], negative [F, F]) of a sequence by the tuple rule:
    positive = both views show at least positive_min_overlap of each other, camera centres
    within positive_max_distance_m, optical axes within positive_max_angle_deg, and at least
    positive_min_gap_s apart in time (another pass, not the next frame); negative = the views
    share at most negative_max_overlap."""
    axes = rotations[:, :, 2]
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    angle = np.degrees(np.arccos(np.clip(axes @ axes.T, -1.0, 1.0)))
    gap = np.abs(times[:, None] - times[None])
    both = np.minimum(overlap, overlap.T)
    pos = (both >= rule["positive_min_overlap"]) & (dist <= rule["positive_max_distance_m"])
    pos &= (angle <= rule["positive_max_angle_deg"]) & (gap >= rule["positive_min_gap_s"])
    neg = np.maximum(overlap, overlap.T) <= rule["negative_max_overlap"]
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


def other_room_negatives(tuples, first_negative, ranges, share, rng):
    """Replaces each negative (columns from first_negative on) with probability `share` by a
    random frame of another sequence (ranges: (first frame, end) of each), so that negatives
    are other places of the same room and other rooms. Needs at least two sequences."""
    if share <= 0 or len(ranges) < 2:
        return tuples
    out = tuples.copy()
    starts = np.array([r[0] for r in ranges])
    for row in out:
        own = int(np.searchsorted(starts, row[0], side="right") - 1)
        for j in range(first_negative, len(row)):
            if rng.uniform() < share:
                other = rng.choice([i for i in range(len(ranges)) if i != own])
                row[j] = rng.integers(*ranges[other])
    return out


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
