//! Evaluation of place recognition: VPR recall and PR-AUC on a VPR-Bench folder, the same folder
//! replayed as a flight through the loop detector, and loop-detection precision and recall on an
//! EuRoC sequence with ground truth.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::Vector3;
use opencv::prelude::*;

use crate::dataset::{AslReader, DatasetError};
use crate::plot::{self, PlotError};
use relocd_core::params::{IndexMode, PlaceRecognitionParams};
use relocd_flight::geometry::calibration::{CalibrationError, CameraCalibration};
use relocd_flight::place::descriptor::{Descriptor, DescriptorError};
use relocd_flight::place::detector::{DescriptorIndex, KeyframeRef, LoopDetector, PlaceError};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{path}: {message}")]
    Dataset { path: PathBuf, message: String },
    #[error(transparent)]
    Descriptor(#[from] DescriptorError),
    #[error(transparent)]
    Index(#[from] PlaceError),
    #[error("OpenCV failed while {what}: {message}")]
    OpenCv { what: String, message: String },
    #[error(transparent)]
    Sequence(#[from] DatasetError),
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    #[error("{name} is {value}, expected {expected}")]
    Setting {
        name: &'static str,
        value: f64,
        expected: &'static str,
    },
}

fn dataset_err(path: &Path, message: impl Into<String>) -> EvalError {
    EvalError::Dataset {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

const IMAGE_SUFFIXES: &[&str] = &["jpg", "jpeg", "png", "bmp", "pgm"];

/// Image files of a folder in name order (VPR-Bench numbers them; the order is the index).
fn list_images(dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
    let entries =
        std::fs::read_dir(dir).map_err(|e| dataset_err(dir, format!("cannot list: {e}")))?;
    let mut files: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| IMAGE_SUFFIXES.contains(&x.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(dataset_err(
            dir,
            format!("no images ({})", IMAGE_SUFFIXES.join(", ")),
        ));
    }
    Ok(files)
}

/// `ground_truth.csv`: `query_index,ref indices separated by spaces`; `#` starts a comment.
fn read_ground_truth(
    path: &Path,
    queries: usize,
    refs: usize,
) -> Result<Vec<HashSet<usize>>, EvalError> {
    let text = relocd_core::util::text_file::read_text(
        path,
        relocd_core::util::text_file::TABLE_MAX_BYTES,
    )
    .map_err(|e| dataset_err(path, format!("cannot read: {e}")))?;
    let mut gt = vec![HashSet::new(); queries];
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |what: &str| dataset_err(path, format!("line {}: {what}: {line:?}", n + 1));
        let (q, r) = line
            .split_once(',')
            .ok_or_else(|| bad("expected query_index,ref_indices"))?;
        let q: usize = q
            .trim()
            .parse()
            .map_err(|_| bad("query index is not a number"))?;
        if q >= queries {
            return Err(bad(&format!(
                "query index beyond the {queries} query images"
            )));
        }
        for r in r.split_whitespace() {
            let r: usize = r.parse().map_err(|_| bad("ref index is not a number"))?;
            if r >= refs {
                return Err(bad(&format!(
                    "ref index beyond the {refs} reference images"
                )));
            }
            gt[q].insert(r);
        }
    }
    Ok(gt)
}

fn describe_file(d: &mut Descriptor, path: &Path) -> Result<Vec<f32>, EvalError> {
    let img = opencv::imgcodecs::imread(path.as_os_str(), opencv::imgcodecs::IMREAD_GRAYSCALE)
        .map_err(|e| EvalError::OpenCv {
            what: format!("reading {}", path.display()),
            message: e.to_string(),
        })?;
    if img.empty() {
        return Err(dataset_err(path, "not a readable image"));
    }
    Ok(d.describe(&img)?)
}

/// Recall and precision-recall figures of `eval vpr`.
#[derive(Clone, Debug)]
pub struct VprReport {
    /// Queries with at least one ground-truth reference.
    pub queries: usize,
    pub recall_at_1: f64,
    pub recall_at_5: f64,
    /// Area under the precision-recall curve of accepting each query's best match when its score
    /// exceeds a threshold (step integration over the thresholds, i.e. average precision).
    pub pr_auc: f64,
    /// (recall, precision) for descending thresholds.
    pub pr_curve: Vec<(f64, f64)>,
    /// Recall@1 and @5 with the references' descriptors as a fleet peer receives them (f16,
    /// docs/fleet.md) and the queries' at f32.
    pub recall_at_1_f16_refs: f64,
    pub recall_at_5_f16_refs: f64,
}

/// A VPR-Bench folder: its query and reference images and, per query, the matching references.
struct VprSet {
    queries: Vec<PathBuf>,
    refs: Vec<PathBuf>,
    truth: Vec<HashSet<usize>>,
}

impl VprSet {
    fn open(dataset: &Path) -> Result<Self, EvalError> {
        let queries = list_images(&dataset.join("query"))?;
        let refs = list_images(&dataset.join("ref"))?;
        let truth =
            read_ground_truth(&dataset.join("ground_truth.csv"), queries.len(), refs.len())?;
        Ok(VprSet {
            queries,
            refs,
            truth,
        })
    }
}

/// Describes every query and reference image and ranks the references for each query.
pub fn eval_vpr(d: &mut Descriptor, dataset: &Path) -> Result<VprReport, EvalError> {
    let VprSet {
        queries: query_files,
        refs: ref_files,
        truth: gt,
    } = VprSet::open(dataset)?;
    let mut index = DescriptorIndex::new(d.dim(), IndexMode::Exact, 1);
    let mut index_f16 = DescriptorIndex::new(d.dim(), IndexMode::Exact, 1);
    for f in &ref_files {
        let v = describe_file(d, f)?;
        let halved: Vec<f32> = v.iter().map(|x| half::f16::from_f32(*x).to_f32()).collect();
        index.push(&v)?;
        index_f16.push(&halved)?;
    }
    let (mut hit1, mut hit5, mut best) = (0usize, 0usize, Vec::new());
    let (mut hit1_f16, mut hit5_f16) = (0usize, 0usize);
    for (q, f) in query_files.iter().enumerate() {
        if gt[q].is_empty() {
            continue;
        }
        let v = describe_file(d, f)?;
        let hits = index.search(&v, 5, |_| true)?;
        let correct = |i: usize| hits.get(i).is_some_and(|h| gt[q].contains(&h.row));
        hit1 += usize::from(correct(0));
        hit5 += usize::from((0..5).any(correct));
        if let Some(h) = hits.first() {
            best.push((h.score, correct(0)));
        }
        let hits = index_f16.search(&v, 5, |_| true)?;
        let correct = |i: usize| hits.get(i).is_some_and(|h| gt[q].contains(&h.row));
        hit1_f16 += usize::from(correct(0));
        hit5_f16 += usize::from((0..5).any(correct));
    }
    let n = best.len();
    if n == 0 {
        return Err(dataset_err(
            dataset,
            "no query has a ground-truth reference",
        ));
    }
    let (pr_auc, pr_curve) = precision_recall(best, n);
    Ok(VprReport {
        queries: n,
        recall_at_1: hit1 as f64 / n as f64,
        recall_at_5: hit5 as f64 / n as f64,
        recall_at_1_f16_refs: hit1_f16 as f64 / n as f64,
        recall_at_5_f16_refs: hit5_f16 as f64 / n as f64,
        pr_auc,
        pr_curve,
    })
}

/// Figures of `eval vpr-flight`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct VprFlightReport {
    pub keyframes: usize,
    /// Second-traversal keyframes that have a ground-truth reference.
    pub revisits: usize,
    pub candidates: usize,
    pub correct: usize,
    /// Correct candidates over all candidates.
    pub precision: f64,
    /// Revisits that got a correct candidate.
    pub recall: f64,
    pub exclude_recent: u32,
    pub threshold: f64,
    pub consistent_queries: u32,
}

/// Replays a VPR set as one flight through the [`LoopDetector`]: the reference traversal, then
/// the query traversal, one world, one keyframe per image (monocular, no geometric check). A
/// candidate is correct when its query image's ground truth lists the matched reference.
pub fn eval_vpr_flight(
    d: &mut Descriptor,
    dataset: &Path,
    params: &PlaceRecognitionParams,
) -> Result<VprFlightReport, EvalError> {
    let VprSet {
        queries: query_files,
        refs: ref_files,
        truth: gt,
    } = VprSet::open(dataset)?;
    let mut detector = LoopDetector::new(d.dim(), params);
    let (mut candidates, mut correct) = (0, 0);
    let mut found = HashSet::new();
    let n_ref = ref_files.len();
    for (i, f) in ref_files.iter().chain(&query_files).enumerate() {
        let kf = KeyframeRef {
            id: i as u64,
            world: 0,
            t_ns: i as i64 * 100_000_000,
        };
        for c in detector.add(kf, &describe_file(d, f)?)? {
            candidates += 1;
            let (q, m) = (c.query.id as usize, c.matched.id as usize);
            if q >= n_ref && m < n_ref && gt[q - n_ref].contains(&m) {
                correct += 1;
                found.insert(q);
            }
        }
    }
    let revisits = gt.iter().filter(|g| !g.is_empty()).count();
    Ok(VprFlightReport {
        keyframes: n_ref + query_files.len(),
        revisits,
        candidates,
        correct,
        precision: if candidates == 0 {
            0.0
        } else {
            correct as f64 / candidates as f64
        },
        recall: found.len() as f64 / revisits.max(1) as f64,
        exclude_recent: params.exclude_recent,
        threshold: params.threshold,
        consistent_queries: params.consistent_queries,
    })
}

/// Precision-recall of accepting a query's best match when its score reaches a threshold, swept
/// over every score: `best` holds one (score, match is correct) per query, `positives` counts the
/// queries that have a correct answer at all. Returns the step-integrated area (average
/// precision) and the (recall, precision) points for descending thresholds.
fn precision_recall(mut best: Vec<(f32, bool)>, positives: usize) -> (f64, Vec<(f64, f64)>) {
    best.sort_by(|a, b| b.0.total_cmp(&a.0));
    let positives = positives.max(1) as f64;
    let (mut tp, mut auc, mut prev_recall) = (0usize, 0.0, 0.0);
    let mut curve = Vec::with_capacity(best.len());
    for (i, &(_, ok)) in best.iter().enumerate() {
        tp += usize::from(ok);
        let (recall, precision) = (tp as f64 / positives, tp as f64 / (i + 1) as f64);
        auc += (recall - prev_recall) * precision;
        prev_recall = recall;
        curve.push((recall, precision));
    }
    (auc, curve)
}

/// Default ground-truth "same place" distance of two left-camera centres, metres: a fraction of
/// the 3-5 m scene depth of the EuRoC rooms, so two such views overlap mostly.
pub const SAME_PLACE_MAX_DISTANCE_M: f64 = 1.0;
/// Default ground-truth "same place" angle between two left-camera optical axes, degrees: with
/// the EuRoC cam0's roughly 80-degree horizontal field of view, views this close share most of
/// the image.
pub const SAME_PLACE_MAX_ANGLE_DEG: f64 = 30.0;

/// When two frames show the same place by ground truth: camera centres within
/// `max_distance_m` and optical axes within `max_angle_deg`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SamePlace {
    pub max_distance_m: f64,
    pub max_angle_deg: f64,
}

impl Default for SamePlace {
    fn default() -> Self {
        SamePlace {
            max_distance_m: SAME_PLACE_MAX_DISTANCE_M,
            max_angle_deg: SAME_PLACE_MAX_ANGLE_DEG,
        }
    }
}

/// A left camera in the ground-truth world frame: its centre (m) and its optical axis (the
/// sensor's +z, unit length).
#[derive(Clone, Copy, Debug)]
struct CameraView {
    centre_m: Vector3<f64>,
    axis: Vector3<f64>,
}

impl CameraView {
    fn angle_deg(&self, other: &CameraView) -> f64 {
        self.axis
            .dot(&other.axis)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    }
}

impl SamePlace {
    /// Whether two left cameras, `world_from_cam` in one ground-truth frame, see the same place.
    pub fn cameras(&self, a: &nalgebra::Isometry3<f64>, b: &nalgebra::Isometry3<f64>) -> bool {
        let view = |t: &nalgebra::Isometry3<f64>| CameraView {
            centre_m: t.translation.vector,
            axis: t.rotation * Vector3::z(),
        };
        self.holds(&view(a), &view(b))
    }

    fn holds(&self, a: &CameraView, b: &CameraView) -> bool {
        (a.centre_m - b.centre_m).norm() <= self.max_distance_m
            && a.angle_deg(b) <= self.max_angle_deg
    }
}

/// Figures of `eval loops`.
#[derive(Clone, Debug)]
pub struct LoopsReport {
    /// cam0 frames with ground truth, each one a keyframe.
    pub frames: usize,
    /// cam0 frames outside the ground truth (or in a gap of it), left out.
    pub skipped_frames: usize,
    /// Queries with a same-place frame among the searchable ones (older than the latest T).
    pub queries_with_revisit: usize,
    /// (query, searchable earlier frame) pairs that are the same place.
    pub same_place_pairs: usize,
    /// Loop candidates of the detector at the configured threshold and consistency rule.
    pub candidates: usize,
    pub correct_candidates: usize,
    /// Correct / all candidates; `None` when there is no candidate.
    pub precision: Option<f64>,
    /// Queries with a revisit that got a correct candidate / queries with a revisit.
    pub recall: f64,
    /// Area under the precision-recall curve of the best match per query with the score
    /// threshold swept (no consistency rule), step-integrated.
    pub pr_auc: f64,
    /// (recall, precision) for descending thresholds.
    pub pr_curve: Vec<(f64, f64)>,
    /// Mean descriptor time per frame (image reading included).
    pub ms_per_frame: f64,
}

/// Runs the loop detector over every cam0 frame of an EuRoC sequence in `sequence/mav0` and
/// scores it against ground truth: each frame is a keyframe of one world, described with `d` and
/// fed to a [`LoopDetector`] with `params` (threshold, exclusion of the latest T, consistency
/// rule); a candidate is correct when its two frames are the same place by `same`. Prints the
/// set-up and progress lines through `print`.
pub fn eval_loops(
    d: &mut Descriptor,
    sequence: &Path,
    params: &PlaceRecognitionParams,
    same: SamePlace,
    print: &mut dyn FnMut(&str),
) -> Result<LoopsReport, EvalError> {
    for (name, value, max) in [
        ("--max-distance-m", same.max_distance_m, f64::INFINITY),
        ("--max-angle-deg", same.max_angle_deg, 180.0),
    ] {
        if !(value > 0.0 && value <= max) {
            return Err(EvalError::Setting {
                name,
                value,
                expected: "a positive number (angles at most 180 degrees)",
            });
        }
    }
    let reader = AslReader::open(sequence)?;
    let camera = CameraCalibration::from_euroc_file(&reader.sensor_yaml(0))?;
    let truth = reader.groundtruth()?;
    let all = reader.camera_frames(0)?;
    let mut frames = Vec::with_capacity(all.len());
    for f in &all {
        if let Some(world_from_body) = truth.at(f.t_ns) {
            let world_from_cam = world_from_body * camera.body_from_sensor;
            let view = CameraView {
                centre_m: world_from_cam.translation.vector,
                axis: world_from_cam.rotation * Vector3::z(),
            };
            frames.push((f, view));
        }
    }
    let skipped_frames = all.len() - frames.len();
    if frames.is_empty() {
        return Err(dataset_err(
            sequence,
            format!(
                "none of the {} cam0 frames lies within the ground truth's time span",
                all.len()
            ),
        ));
    }
    let recent = params.exclude_recent as usize;
    print(&format!(
        "{}: {} cam0 frames with ground truth ({skipped_frames} outside it, left out); same place: \
         cameras within {} m and {} deg; exclude_recent {recent}, threshold {}, {} consistent queries",
        sequence.display(),
        frames.len(),
        same.max_distance_m,
        same.max_angle_deg,
        params.threshold,
        params.consistent_queries
    ));
    let mut detector = LoopDetector::new(d.dim(), params);
    let mut best = Vec::with_capacity(frames.len());
    let (mut candidates, mut correct_candidates) = (0usize, 0usize);
    let step = (frames.len() / 10).max(1);
    let started = Instant::now();
    let mut describe_s = 0.0;
    for (i, (f, view)) in frames.iter().enumerate() {
        let t = Instant::now();
        let descriptor = describe_file(d, &f.image)?;
        describe_s += t.elapsed().as_secs_f64();
        let keyframe = KeyframeRef {
            id: i as u64,
            world: 0,
            t_ns: f.t_ns,
        };
        if let Some(hit) = detector.best_match(&keyframe, &descriptor)? {
            best.push((hit.score, same.holds(view, &frames[hit.row].1)));
        }
        for c in detector.add(keyframe, &descriptor)? {
            let matched = &frames[c.matched.id as usize].1;
            let correct = same.holds(view, matched);
            candidates += 1;
            correct_candidates += usize::from(correct);
            tracing::debug!(
                query = i,
                matched = c.matched.id,
                score = c.score,
                distance_m = (view.centre_m - matched.centre_m).norm(),
                angle_deg = view.angle_deg(matched),
                correct,
                "loop candidate against ground truth"
            );
        }
        if frames.len() >= 100 && ((i + 1) % step == 0 || i + 1 == frames.len()) {
            print(&format!(
                "  {}/{} frames, {:.1} ms per frame, {candidates} loop candidates, {:.0} s",
                i + 1,
                frames.len(),
                describe_s * 1e3 / (i + 1) as f64,
                started.elapsed().as_secs_f64()
            ));
        }
    }
    // Searchable as in `LoopDetector::best_match` for one world: older than the latest T.
    let (mut queries_with_revisit, mut same_place_pairs) = (0usize, 0usize);
    for (q, (_, view)) in frames.iter().enumerate() {
        let pairs = frames[..q.saturating_sub(recent)]
            .iter()
            .filter(|(_, earlier)| same.holds(view, earlier))
            .count();
        same_place_pairs += pairs;
        queries_with_revisit += usize::from(pairs > 0);
    }
    if queries_with_revisit == 0 {
        return Err(dataset_err(
            sequence,
            format!(
                "no frame revisits a place seen more than {recent} frames (exclude_recent) before it, \
                 so precision and recall are undefined; same place: cameras within {} m and {} deg",
                same.max_distance_m, same.max_angle_deg
            ),
        ));
    }
    let (pr_auc, pr_curve) = precision_recall(best, queries_with_revisit);
    Ok(LoopsReport {
        frames: frames.len(),
        skipped_frames,
        queries_with_revisit,
        same_place_pairs,
        candidates,
        correct_candidates,
        precision: (candidates > 0).then(|| correct_candidates as f64 / candidates as f64),
        recall: correct_candidates as f64 / queries_with_revisit as f64,
        pr_auc,
        pr_curve,
        ms_per_frame: describe_s * 1e3 / frames.len() as f64,
    })
}

/// Draws a precision-recall curve (recall on x, precision on y) as a PNG.
pub fn plot_pr_curve(curve: &[(f64, f64)], title: &str, path: &Path) -> Result<(), PlotError> {
    let series = [plot::Series {
        label: "best match per query, threshold swept".to_string(),
        colour: plot::colour(0),
        width_px: 2,
        lines: vec![curve.to_vec()],
    }];
    let chart = plot::Chart {
        title,
        x_label: "recall",
        y_label: "precision",
        x_range: 0.0..1.0,
        y_range: 0.0..1.02,
        size_px: (640, 520),
    };
    plot::draw(path, &chart, &[], &series)
}
