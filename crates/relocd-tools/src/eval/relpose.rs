//! Evaluation of the loop-pair geometry against ground truth (`relocd eval relpose`); the
//! same pairs feed the timing benchmark ([`crate::bench::relpose`]).
//!
//! Two layouts are read: Kimera-VIO's loop-closure fixture (`left_img_i.png`, `right_img_i.png`,
//! `poses.csv` with `matchK`/`queryK` roles, `sensorLeft.yaml`, `sensorRight.yaml`), whose
//! `matchK`/`queryK` rows are the positive pairs and every other ordered combination a negative;
//! and an EuRoC (ASL) sequence (`mav0/cam0`, `mav0/cam1`, `state_groundtruth_estimate0`), whose
//! frame pairs are positive when the ground truth puts the bodies within
//! [`POSITIVE_MAX_M`]/[`POSITIVE_MAX_DEG`] and negative beyond [`NEGATIVE_MIN_M`] or
//! [`NEGATIVE_MIN_DEG`] (pairs in between are ambiguous and skipped).

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::Isometry3;

use crate::dataset::{DatasetError, GroundTruth};
use crate::image::{ImageError, Mono8, read_mono8};
use relocd_core::params::GeometryParams;
use relocd_core::util::pose::pose_from_parts;
use relocd_flight::geometry::calibration::{CalibrationError, StereoCalibration};
use relocd_flight::geometry::{
    GeometryError, LoopVerdict, StereoFrontend, pose_difference, relative_pose_timed,
};

/// EuRoC frame pairs closer than this (and [`POSITIVE_MAX_DEG`]) must be accepted.
pub const POSITIVE_MAX_M: f64 = 1.0;
pub const POSITIVE_MAX_DEG: f64 = 30.0;
/// EuRoC frame pairs farther apart than this, or turned more than [`NEGATIVE_MIN_DEG`], must be rejected.
pub const NEGATIVE_MIN_M: f64 = 4.0;
pub const NEGATIVE_MIN_DEG: f64 = 90.0;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("cannot read {file}: {source}")]
    Read {
        file: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error("{file}:{line}: {message}")]
    Csv {
        file: String,
        line: usize,
        message: String,
    },
    #[error("{dir}: {message}")]
    Layout { dir: String, message: String },
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Geometry(#[from] GeometryError),
}

/// One stereo keyframe with its ground-truth body pose.
pub struct Frame {
    pub name: String,
    pub left: Vec<u8>,
    pub right: Vec<u8>,
    pub width: u32,
    pub height: u32,
    pub timestamp_ns: Option<i64>,
    /// World ← body (ground truth).
    pub world_from_body: Isometry3<f64>,
    /// World ← IMU body from a second ground truth (see [`PairSet::add_imu_truth`]).
    pub imu_world_from_body: Option<Isometry3<f64>>,
}

/// Frames, their calibration and which ordered pairs must be accepted or rejected.
pub struct PairSet {
    pub calibration: StereoCalibration,
    pub frames: Vec<Frame>,
    pub positives: Vec<(usize, usize)>,
    pub negatives: Vec<(usize, usize)>,
}

/// Outcome of one pair.
#[derive(Clone, Debug)]
pub struct PairResult {
    pub a: String,
    pub b: String,
    pub positive: bool,
    pub verdict: LoopVerdict,
    /// Ground truth body A ← body B.
    pub truth_a_from_b: Isometry3<f64>,
    /// The same from the second (IMU-frame) ground truth, when given.
    pub imu_truth_a_from_b: Option<Isometry3<f64>>,
    /// Time of `relative_pose` alone (features are computed once per frame).
    pub match_ms: f64,
}

impl PairResult {
    /// (PnP translation m, PnP rotation deg, 3-D–3-D translation m, 3-D–3-D rotation deg).
    pub fn errors(&self) -> Option<[f64; 4]> {
        errors_against(&self.verdict, &self.truth_a_from_b)
    }

    /// [`Self::errors`] against the IMU-frame ground truth.
    pub fn imu_errors(&self) -> Option<[f64; 4]> {
        errors_against(&self.verdict, self.imu_truth_a_from_b.as_ref()?)
    }
}

fn errors_against(verdict: &LoopVerdict, truth: &Isometry3<f64>) -> Option<[f64; 4]> {
    match verdict {
        LoopVerdict::Accepted { pnp, icp, .. } => {
            let (pt, pr) = pose_difference(&pnp.a_from_b, truth);
            let (it, ir) = pose_difference(&icp.a_from_b, truth);
            Some([pt, pr, it, ir])
        }
        LoopVerdict::Rejected { .. } => None,
    }
}

pub struct EvalReport {
    pub results: Vec<PairResult>,
    /// Mean time to compute one keyframe's features.
    pub features_ms: f64,
}

impl EvalReport {
    pub fn positives(&self) -> impl Iterator<Item = &PairResult> {
        self.results.iter().filter(|r| r.positive)
    }

    pub fn negatives(&self) -> usize {
        self.results.iter().filter(|r| !r.positive).count()
    }

    pub fn false_accepts(&self) -> usize {
        self.results
            .iter()
            .filter(|r| !r.positive && r.verdict.is_accepted())
            .count()
    }

    pub fn rejected_positives(&self) -> usize {
        self.positives()
            .filter(|r| !r.verdict.is_accepted())
            .count()
    }

    /// Largest error of the accepted (PnP) pose over accepted positives: (m, deg).
    pub fn max_errors(&self) -> (f64, f64) {
        self.positives()
            .filter_map(PairResult::errors)
            .fold((0.0, 0.0), |(t, r), e| {
                (f64::max(t, e[0]), f64::max(r, e[1]))
            })
    }

    pub fn to_json(&self) -> serde_json::Value {
        let (mt, mr) = self.max_errors();
        let per_pair: Vec<serde_json::Value> = self
            .results
            .iter()
            .map(|r| {
                let c = r.verdict.counts();
                let mut o = serde_json::json!({
                    "a": r.a, "b": r.b, "positive": r.positive, "accepted": r.verdict.is_accepted(),
                    "gms_inliers": c.gms_inliers, "pnp_inliers": c.pnp_inliers, "icp_inliers": c.icp_inliers,
                    "ms": r.match_ms,
                });
                if let LoopVerdict::Rejected { reason, .. } = &r.verdict {
                    o["reason"] = reason.code().into();
                }
                for (prefix, e) in [("", r.errors()), ("imu_truth_", r.imu_errors())] {
                    if let Some(e) = e {
                        o[format!("{prefix}pnp_translation_error_m")] = e[0].into();
                        o[format!("{prefix}pnp_rotation_error_deg")] = e[1].into();
                        o[format!("{prefix}icp_translation_error_m")] = e[2].into();
                        o[format!("{prefix}icp_rotation_error_deg")] = e[3].into();
                    }
                }
                o
            })
            .collect();
        let n_pairs = self.results.len().max(1) as f64;
        serde_json::json!({
            "pairs": self.positives().count(),
            "rejected_positives": self.rejected_positives(),
            "max_translation_error_m": mt,
            "max_rotation_error_deg": mr,
            "negatives": self.negatives(),
            "false_accepts": self.false_accepts(),
            "ms_features_per_keyframe": self.features_ms,
            "ms_match_per_pair": self.results.iter().map(|r| r.match_ms).sum::<f64>() / n_pairs,
            "per_pair": per_pair,
        })
    }
}

fn read_text(path: &Path) -> Result<String, EvalError> {
    relocd_core::util::text_file::read_text(path, relocd_core::util::text_file::TABLE_MAX_BYTES)
        .map_err(|source| EvalError::Read {
            file: path.display().to_string(),
            source,
        })
}

fn numbers(fields: &[&str], file: &Path, line: usize) -> Result<Vec<f64>, EvalError> {
    fields
        .iter()
        .map(|f| {
            f.trim().parse::<f64>().map_err(|_| EvalError::Csv {
                file: file.display().to_string(),
                line,
                message: format!("{f:?} is not a number"),
            })
        })
        .collect()
}

/// Loads either layout (see the module docs).
pub fn load_pairs(dir: &Path) -> Result<PairSet, EvalError> {
    if dir.join("poses.csv").is_file() {
        return load_lcd_fixture(dir);
    }
    for mav0 in [dir.join("mav0"), dir.to_path_buf()] {
        if mav0.join("cam0").is_dir() {
            return load_euroc(&mav0);
        }
    }
    Err(EvalError::Layout {
        dir: dir.display().to_string(),
        message: "expected poses.csv (loop-closure fixture) or mav0/cam0 (EuRoC sequence)"
            .to_string(),
    })
}

fn load_lcd_fixture(dir: &Path) -> Result<PairSet, EvalError> {
    let calibration = StereoCalibration::from_euroc_files(
        &dir.join("sensorLeft.yaml"),
        &dir.join("sensorRight.yaml"),
    )?;
    let csv = dir.join("poses.csv");
    let mut frames = Vec::new();
    let mut roles: Vec<String> = Vec::new();
    for (n, line) in read_text(&csv)?.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 10 {
            return Err(EvalError::Csv {
                file: csv.display().to_string(),
                line: n + 1,
                message: format!(
                    "expected 10 fields (role,image_index,timestamp_ns,qw,qx,qy,qz,px,py,pz), found {}",
                    f.len()
                ),
            });
        }
        let v = numbers(&f[3..], &csv, n + 1)?;
        let index = f[1].trim();
        let Mono8 {
            width,
            height,
            data: left,
        } = read_mono8(&dir.join(format!("left_img_{index}.png")))?;
        let Mono8 {
            width: rw,
            height: rh,
            data: right,
        } = read_mono8(&dir.join(format!("right_img_{index}.png")))?;
        if (rw, rh) != (width, height) {
            return Err(EvalError::Layout {
                dir: dir.display().to_string(),
                message: format!(
                    "left_img_{index} is {width}x{height} but right_img_{index} is {rw}x{rh}"
                ),
            });
        }
        let timestamp_ns = f[2].trim().parse::<i64>().map_err(|_| EvalError::Csv {
            file: csv.display().to_string(),
            line: n + 1,
            message: format!("{:?} is not a timestamp in ns", f[2]),
        })?;
        roles.push(f[0].trim().to_string());
        frames.push(Frame {
            name: f[0].trim().to_string(),
            left,
            right,
            width,
            height,
            timestamp_ns: Some(timestamp_ns),
            world_from_body: pose_from_parts([v[4], v[5], v[6]], [v[1], v[2], v[3], v[0]]),
            imu_world_from_body: None,
        });
    }
    let (positives, negatives) = label_pairs(roles.len(), |i, j| {
        let (ri, rj) = (&roles[i], &roles[j]);
        let same = ri
            .strip_prefix("match")
            .is_some_and(|k| rj.strip_prefix("query") == Some(k));
        let same_rev = ri
            .strip_prefix("query")
            .is_some_and(|k| rj.strip_prefix("match") == Some(k));
        // The reversed genuine pair (query -> match) is neither: it is the same place.
        if same {
            Some(true)
        } else if same_rev {
            None
        } else {
            Some(false)
        }
    });
    Ok(PairSet {
        calibration,
        frames,
        positives,
        negatives,
    })
}

/// Reads an EuRoC `state_groundtruth_estimate0/data.csv`, the IMU-frame (body) ground truth.
pub fn load_euroc_ground_truth(gt_file: &Path) -> Result<GroundTruth, EvalError> {
    Ok(crate::dataset::read_groundtruth_csv(gt_file)?)
}

fn load_euroc(mav0: &Path) -> Result<PairSet, EvalError> {
    let calibration = StereoCalibration::from_euroc_files(
        &mav0.join("cam0/sensor.yaml"),
        &mav0.join("cam1/sensor.yaml"),
    )?;
    let root = mav0.parent().unwrap_or(Path::new("."));
    let reader = crate::dataset::AslReader::open(root)?;
    let traj = reader.groundtruth()?;
    let mut frames = Vec::new();
    for frame in reader.camera_frames(0)? {
        let (t, left_path) = (frame.t_ns, frame.image);
        let Some(name) = left_path.file_name() else {
            continue;
        };
        let right_path = mav0.join("cam1/data").join(name);
        let Some(world_from_body) = traj.at(t) else {
            tracing::warn!(t, "frame outside the ground truth; skipped");
            continue;
        };
        if !right_path.is_file() {
            tracing::warn!(file = %right_path.display(), "no right image; frame skipped");
            continue;
        }
        let Mono8 {
            width,
            height,
            data: left,
        } = read_mono8(&left_path)?;
        let right = read_mono8(&right_path)?.data;
        frames.push(Frame {
            name: t.to_string(),
            left,
            right,
            width,
            height,
            timestamp_ns: Some(t),
            world_from_body,
            imu_world_from_body: None,
        });
    }
    let (positives, negatives) = label_pairs(frames.len(), |i, j| {
        let rel = frames[i].world_from_body.inverse() * frames[j].world_from_body;
        let (dt, dr) = (
            rel.translation.vector.norm(),
            rel.rotation.angle().to_degrees(),
        );
        if i < j && dt <= POSITIVE_MAX_M && dr <= POSITIVE_MAX_DEG {
            Some(true)
        } else if dt >= NEGATIVE_MIN_M || dr >= NEGATIVE_MIN_DEG {
            Some(false)
        } else {
            None
        }
    });
    Ok(PairSet {
        calibration,
        frames,
        positives,
        negatives,
    })
}

/// Indices (a, b) of two frames of a [`PairSet`].
type FramePair = (usize, usize);

/// Labels every ordered pair (i, j), i ≠ j, of `n` frames: `Some(true)` a positive,
/// `Some(false)` a negative, `None` neither (too ambiguous to count).
fn label_pairs(
    n: usize,
    label: impl Fn(usize, usize) -> Option<bool>,
) -> (Vec<FramePair>, Vec<FramePair>) {
    let (mut positives, mut negatives) = (Vec::new(), Vec::new());
    for i in 0..n {
        for j in (0..n).filter(|&j| j != i) {
            match label(i, j) {
                Some(true) => positives.push((i, j)),
                Some(false) => negatives.push((i, j)),
                None => {}
            }
        }
    }
    (positives, negatives)
}

impl PairSet {
    /// Looks up every frame's timestamp in a second, IMU-frame ground truth, so errors are also
    /// reported against it (the loop-closure fixture's poses are Vicon marker poses).
    pub fn add_imu_truth(&mut self, traj: &GroundTruth) {
        for f in &mut self.frames {
            f.imu_world_from_body = f.timestamp_ns.and_then(|t| traj.at(t));
        }
    }
}

/// Runs every positive and negative pair of a set.
pub fn evaluate(set: &PairSet, params: &GeometryParams) -> Result<EvalReport, EvalError> {
    let mut frontend = StereoFrontend::new(&set.calibration, params)?;
    let t = Instant::now();
    let features = set
        .frames
        .iter()
        .map(|f| frontend.keyframe_features(&f.left, &f.right, f.width, f.height))
        .collect::<Result<Vec<_>, _>>()?;
    let features_ms = t.elapsed().as_secs_f64() * 1e3 / set.frames.len().max(1) as f64;
    let mut results = Vec::new();
    for (&(i, j), positive) in set
        .positives
        .iter()
        .map(|p| (p, true))
        .chain(set.negatives.iter().map(|p| (p, false)))
    {
        let t = Instant::now();
        let (verdict, _) = relative_pose_timed(&features[i], &features[j], params)?;
        results.push(PairResult {
            a: set.frames[i].name.clone(),
            b: set.frames[j].name.clone(),
            positive,
            verdict,
            truth_a_from_b: set.frames[i].world_from_body.inverse() * set.frames[j].world_from_body,
            imu_truth_a_from_b: match (
                set.frames[i].imu_world_from_body,
                set.frames[j].imu_world_from_body,
            ) {
                (Some(a), Some(b)) => Some(a.inverse() * b),
                _ => None,
            },
            match_ms: t.elapsed().as_secs_f64() * 1e3,
        });
    }
    Ok(EvalReport {
        results,
        features_ms,
    })
}

/// Where `relocd bench relpose` finds its default pairs: `$RELOCD_SHARED_DATA` or `../shared/data`
/// beside the working directory.
pub fn default_pairs_dir() -> PathBuf {
    std::env::var_os("RELOCD_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared/data"))
        .join("euroc/lcd_pairs")
}
