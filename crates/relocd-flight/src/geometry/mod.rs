//! Loop-pair geometry: the metric relative pose between two stereo keyframes, or a rejection.
//!
//! This is the "feature matching and pose computation" stage of Kuse & Shen: it must work under
//! large viewpoint differences, where the VIO's tracked features give nothing, and it must never
//! hand a pose for a wrong candidate to the pose graph. Work is split so that the expensive part
//! runs once per keyframe:
//! - [`StereoFrontend::keyframe_features`] (on arrival): rectification, ORB on both images, stereo
//!   depth of the left features, stored compactly as [`KeyframeFeatures`];
//! - [`relative_pose`] (per loop candidate): brute-force Hamming matching, GMS filtering, PnP
//!   RANSAC from A's 3-D points to B's pixels, with each error measured against the point's
//!   stereo depth uncertainty as seen from B (when too few of them hold, a guided search
//!   around that first pose and PnP again), the view agreement, a 3-D–3-D fit as an
//!   independent check, and the body pose `a_from_b` when both agree;
//! - [`relative_pose_turned`] for a relocalising query that also brings [`TurnedView`]s
//!   ([`StereoFrontend::turned_views`]: its left image as the camera turned ±45° and ±25° would
//!   see it): when the plain check falls short of inliers or like features, the same check
//!   runs from B to each turned view.
//!
//! Frames: `body` is the vehicle's IMU frame of the calibration; `cam` is the rectified left
//! camera (x right, y down, z forward). `a_from_b` maps points of body B into body A.
//!
//! | file | part |
//! |---|---|
//! | `calibration.rs` | EuRoC/Kalibr calibration, rectification, the camera's place in the body |
//! | `frontend.rs` | [`StereoFrontend`]: one keyframe's rectification, ORB and stereo depth |
//! | `keyframe_features.rs` | [`KeyframeFeatures`], what a keyframe keeps |
//! | `orb.rs` | ORB level by level over relocd's pyramid |
//! | `corners.rs` | sub-pixel keypoints: Harris maximum, then the corner point |
//! | `stereo.rs` | left-right matching and disparity by patch search |
//! | `turned.rs` | [`TurnedView`]s of a relocalising query |
//! | `hamming.rs`, `gms.rs` | descriptor matching and GMS filtering |
//! | `pose.rs` | PnP RANSAC, the guided search, the 3-D–3-D check |

pub mod calibration;
mod corners;
mod frontend;
pub mod gms;
pub mod hamming;
mod keyframe_features;
mod orb;
mod pose;
mod stereo;
mod turned;

pub use frontend::StereoFrontend;
pub use keyframe_features::KeyframeFeatures;
pub use orb::{ORB_FAST_THRESHOLD, orb_pyramid, pyramid_level};
pub use turned::TurnedView;

use std::time::Instant;

use nalgebra::{Isometry3, Vector3};

use relocd_core::params::GeometryParams;
use relocd_core::util::stats::PointSpread;

#[derive(Debug, thiserror::Error)]
pub enum GeometryError {
    #[error("{which} image has {found} bytes, expected {expected} (mono8 {width}x{height})")]
    ImageBytes {
        which: &'static str,
        found: usize,
        expected: usize,
        width: u32,
        height: u32,
    },
    #[error("images are {width}x{height} but the calibration is for {calib_width}x{calib_height}")]
    ImageSize {
        width: u32,
        height: u32,
        calib_width: u32,
        calib_height: u32,
    },
    #[error("geometry parameters: {0}")]
    Params(String),
    #[error("keyframe features are inconsistent: {0}")]
    Features(String),
    #[error(transparent)]
    Calibration(#[from] calibration::CalibrationError),
    #[error("OpenCV failed while {stage}: {source}")]
    OpenCv {
        stage: &'static str,
        source: opencv::Error,
    },
}

pub fn cv_err(stage: &'static str) -> impl Fn(opencv::Error) -> GeometryError {
    move |source| GeometryError::OpenCv { stage, source }
}

/// Makes OpenCV run each call on the calling thread (process-wide). The daemon spreads its work
/// over its own stage threads; Debian's OpenCV hands `remap`, `resize` and ORB to a TBB pool
/// whose workers spin while they wait, taking the core the other stage needs (measured in
/// docs/viewpoint.md, "What was tried").
pub fn single_threaded_opencv() -> Result<(), GeometryError> {
    opencv::core::set_num_threads(1).map_err(cv_err("making OpenCV single-threaded"))
}

pub use crate::geometry::calibration::RectifiedCamera;

/// Why a candidate was rejected. Rejections are normal outcomes, not errors.
#[derive(Clone, Debug, PartialEq)]
pub enum RejectReason {
    /// A keyframe has fewer features than the PnP inlier minimum.
    TooFewFeatures,
    /// GMS kept fewer matches than the PnP inlier minimum.
    TooFewMatches,
    /// Fewer matches with a 3-D point in A than the PnP inlier minimum.
    TooFewPoints3d,
    /// PnP RANSAC found no pose.
    PnpFailed,
    TooFewPnpInliers,
    /// Under the PnP pose, too few of A's features land on a like feature of B
    /// (`min_view_agreement`): the pose explains one object (a picture that also hangs
    /// elsewhere), not the view around it.
    ViewDisagrees {
        agreement: f64,
    },
    /// The 3-D–3-D fit found no pose or too few inliers.
    TooFewIcpInliers,
    /// PnP and the 3-D–3-D fit disagree beyond `max_disagree_m` / `max_disagree_deg`.
    SolversDisagree {
        translation_m: f64,
        rotation_deg: f64,
    },
}

impl RejectReason {
    /// Stable short code for logs and JSON.
    pub fn code(&self) -> &'static str {
        match self {
            RejectReason::TooFewFeatures => "too_few_features",
            RejectReason::TooFewMatches => "too_few_matches",
            RejectReason::TooFewPoints3d => "too_few_points_3d",
            RejectReason::PnpFailed => "pnp_failed",
            RejectReason::TooFewPnpInliers => "too_few_pnp_inliers",
            RejectReason::ViewDisagrees { .. } => "view_disagrees",
            RejectReason::TooFewIcpInliers => "too_few_icp_inliers",
            RejectReason::SolversDisagree { .. } => "solvers_disagree",
        }
    }
}

/// How far (px) from where the PnP pose puts a feature of A a like feature of B may lie.
pub const VIEW_AGREEMENT_RADIUS_PX: f32 = 6.0;
/// Largest ORB distance (bits) of two features that count as alike in the view agreement.
const LIKE_FEATURE_HAMMING: u32 = 64;
/// Largest ORB distance (bits) the guided search accepts: where the pose already says where a
/// feature must be, a looser descriptor test suffices (ORB-SLAM's projection search: 100).
const GUIDED_HAMMING: u32 = 100;
/// Search radius (px) of the guided search around where a seed pose puts a feature: the seed
/// rests on few inliers, so it is looser than the view agreement's. ORB-SLAM's relocalisation
/// searches 10 px around its first pose too (Mur-Artal et al., T-RO 2015).
const GUIDED_RADIUS_PX: f32 = 10.0;

/// B's keypoints bucketed on a square grid, to find those near a pixel.
struct KeypointGrid<'a> {
    keypoints_px: &'a [[f32; 2]],
    cell_px: f32,
    cols: usize,
    rows: usize,
    cells: Vec<Vec<usize>>,
}

impl<'a> KeypointGrid<'a> {
    fn new(b: &'a KeyframeFeatures, cell_px: f32) -> Self {
        let cam = b.camera();
        let cols = (cam.width_px as f32 / cell_px).ceil() as usize + 1;
        let rows = (cam.height_px as f32 / cell_px).ceil() as usize + 1;
        let mut cells: Vec<Vec<usize>> = vec![Vec::new(); cols * rows];
        for (j, k) in b.keypoints_px().iter().enumerate() {
            let (c, r) = ((k[0] / cell_px) as usize, (k[1] / cell_px) as usize);
            if c < cols && r < rows {
                cells[r * cols + c].push(j);
            }
        }
        KeypointGrid {
            keypoints_px: b.keypoints_px(),
            cell_px,
            cols,
            rows,
            cells,
        }
    }

    /// B's features within one cell size of `px`.
    fn near(&self, px: [f32; 2]) -> impl Iterator<Item = usize> + '_ {
        let (c, r) = (
            (px[0] / self.cell_px) as usize,
            (px[1] / self.cell_px) as usize,
        );
        let cols = self.cols;
        (r.saturating_sub(1)..=(r + 1).min(self.rows - 1))
            .flat_map(move |r| {
                (c.saturating_sub(1)..=(c + 1).min(cols - 1)).map(move |c| r * cols + c)
            })
            .flat_map(|g| self.cells[g].iter().copied())
            .filter(move |&j| {
                let k = self.keypoints_px[j];
                (k[0] - px[0]).hypot(k[1] - px[1]) <= self.cell_px
            })
    }
}

/// Where `cam_b_from_cam_a` puts feature `i` of A in B's image, when it has a 3-D point that
/// lands in front of B and inside its image.
fn predicted_px(
    a: &KeyframeFeatures,
    i: usize,
    cam_b: &RectifiedCamera,
    cam_b_from_cam_a: &Isometry3<f64>,
) -> Option<[f32; 2]> {
    let q = (cam_b_from_cam_a * nalgebra::Point3::from(a.point_cam_m(i)?)).coords;
    let [u, v] = pose::project(cam_b, &q).filter(|_| q.z > 0.05)?;
    let (u, v) = (u as f32, v as f32);
    (u >= 0.0 && v >= 0.0 && u < cam_b.width_px as f32 && v < cam_b.height_px as f32)
        .then_some([u, v])
}

/// Moves every feature of A that has a 3-D point into B's image with `cam_b_from_cam_a`:
/// (how many land inside it, how many of those land on a like feature of B). A true revisit
/// repeats the whole shared view; a pose fitted to one object repeated elsewhere explains that
/// object and little around it.
/// `b_covers` says which parts of B's image could hold features at all (all of it, but for
/// a turned view).
fn view_agreement(
    a: &KeyframeFeatures,
    b: &KeyframeFeatures,
    b_covers: &dyn Fn([f32; 2]) -> bool,
    cam_b_from_cam_a: &Isometry3<f64>,
) -> (usize, usize) {
    let grid = KeypointGrid::new(b, VIEW_AGREEMENT_RADIUS_PX);
    let (mut predicted, mut confirmed) = (0, 0);
    for i in 0..a.len() {
        let Some(px) = predicted_px(a, i, b.camera(), cam_b_from_cam_a).filter(|&p| b_covers(p))
        else {
            continue;
        };
        predicted += 1;
        let found = grid.near(px).any(|j| {
            hamming::hamming(&a.descriptors()[i], &b.descriptors()[j]) <= LIKE_FEATURE_HAMMING
        });
        confirmed += usize::from(found);
    }
    (predicted, confirmed)
}

/// Correspondences found around a seed pose: each feature of A with a 3-D point is paired with
/// the most alike feature of B within [`GUIDED_RADIUS_PX`] of where the pose puts it, and each
/// feature of B keeps only its most alike partner. Under a large viewpoint change the
/// brute-force nearest neighbour of most features is wrong, so GMS keeps few matches; those few
/// fix the pose well enough to look for the rest where they must be.
fn guided_matches(
    a: &KeyframeFeatures,
    b: &KeyframeFeatures,
    cam_b_from_cam_a: &Isometry3<f64>,
) -> Vec<(usize, usize)> {
    let grid = KeypointGrid::new(b, GUIDED_RADIUS_PX);
    let mut partner: Vec<Option<(usize, u32)>> = vec![None; b.len()];
    for i in 0..a.len() {
        let Some(px) = predicted_px(a, i, b.camera(), cam_b_from_cam_a) else {
            continue;
        };
        let best = grid
            .near(px)
            .map(|j| {
                (
                    j,
                    hamming::hamming(&a.descriptors()[i], &b.descriptors()[j]),
                )
            })
            .filter(|&(_, d)| d <= GUIDED_HAMMING)
            .min_by_key(|&(_, d)| d);
        if let Some((j, d)) = best
            && partner[j].is_none_or(|(_, held)| d < held)
        {
            partner[j] = Some((i, d));
        }
    }
    partner
        .iter()
        .enumerate()
        .filter_map(|(j, p)| p.map(|(i, _)| (i, j)))
        .collect()
}

/// How many correspondences survived each step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MatchCounts {
    pub features_a: usize,
    pub features_b: usize,
    /// Brute-force nearest neighbours (one per feature of A).
    pub matches: usize,
    pub gms_inliers: usize,
    /// GMS matches with a 3-D point in A (PnP input).
    pub pnp_input: usize,
    /// Inliers of the pose that was kept (after the guided search, when it ran).
    pub pnp_inliers: usize,
    /// Yaw (deg, rounded) of the turned view of A that the loop was verified on, from B to A
    /// (see [`relative_pose_turned`]); 0: the plain check.
    pub turned_yaw_deg: i32,
    /// Correspondences the guided search found around a seed pose short of
    /// `geometry.min_pnp_inliers` (0 when it did not run).
    pub guided_matches: usize,
    /// Features of A with a 3-D point that the PnP pose puts inside B's image, and those of
    /// them that land within [`VIEW_AGREEMENT_RADIUS_PX`] of a B feature with a like
    /// descriptor.
    pub view_predicted: usize,
    pub view_confirmed: usize,
    /// Matches kept (GMS's, or the guided search's) with 3-D points in both (3-D–3-D input).
    pub icp_input: usize,
    pub icp_inliers: usize,
}

/// One solver's body pose.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseSolution {
    /// Body A ← body B.
    pub a_from_b: Isometry3<f64>,
    pub inliers: usize,
}

/// What the geometric check says of one candidate.
#[derive(Clone, Debug, PartialEq)]
#[allow(
    clippy::large_enum_variant,
    reason = "a few verdicts per keyframe, each read once: boxing would buy nothing"
)]
pub enum LoopVerdict {
    Accepted {
        /// Body A ← body B: the PnP solution (it uses only A's depths, so it is the less noisy one).
        a_from_b: Isometry3<f64>,
        pnp: PoseSolution,
        icp: PoseSolution,
        /// Difference between the two solutions.
        disagreement_m: f64,
        disagreement_deg: f64,
        counts: MatchCounts,
        /// Where the PnP inliers lie: their 3-D points in A's body frame (m). A loop that rests
        /// on one small object (a poster that also hangs elsewhere) reaches little of the scene.
        support: PointSpread,
    },
    Rejected {
        reason: RejectReason,
        counts: MatchCounts,
    },
}

impl LoopVerdict {
    pub fn counts(&self) -> &MatchCounts {
        match self {
            LoopVerdict::Accepted { counts, .. } | LoopVerdict::Rejected { counts, .. } => counts,
        }
    }

    pub fn is_accepted(&self) -> bool {
        matches!(self, LoopVerdict::Accepted { .. })
    }
}

/// Wall time of each stage (ms), for `relocd bench relpose`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    pub rectify_ms: f64,
    pub orb_ms: f64,
    pub stereo_ms: f64,
    pub match_ms: f64,
    pub gms_ms: f64,
    pub pnp_ms: f64,
    pub icp_ms: f64,
}

impl StageTimes {
    pub fn total_ms(&self) -> f64 {
        self.rectify_ms
            + self.orb_ms
            + self.stereo_ms
            + self.match_ms
            + self.gms_ms
            + self.pnp_ms
            + self.icp_ms
    }

    pub fn scaled(&self, k: f64) -> StageTimes {
        StageTimes {
            rectify_ms: self.rectify_ms * k,
            orb_ms: self.orb_ms * k,
            stereo_ms: self.stereo_ms * k,
            match_ms: self.match_ms * k,
            gms_ms: self.gms_ms * k,
            pnp_ms: self.pnp_ms * k,
            icp_ms: self.icp_ms * k,
        }
    }

    pub fn add(&mut self, o: &StageTimes) {
        self.rectify_ms += o.rectify_ms;
        self.orb_ms += o.orb_ms;
        self.stereo_ms += o.stereo_ms;
        self.match_ms += o.match_ms;
        self.gms_ms += o.gms_ms;
        self.pnp_ms += o.pnp_ms;
        self.icp_ms += o.icp_ms;
    }
}

pub fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Translation (m) and rotation (deg) between two poses.
pub fn pose_difference(x: &Isometry3<f64>, y: &Isometry3<f64>) -> (f64, f64) {
    let d = x.inverse() * y;
    (
        (x.translation.vector - y.translation.vector).norm(),
        d.rotation.angle().to_degrees(),
    )
}

/// Body A ← body B from a solver's rectified-camera pose `cam_b_from_cam_a`.
fn body_pose(
    a: &KeyframeFeatures,
    b: &KeyframeFeatures,
    cam_b_from_cam_a: &Isometry3<f64>,
) -> Isometry3<f64> {
    a.camera().body_from_cam * cam_b_from_cam_a.inverse() * b.camera().body_from_cam.inverse()
}

/// Verifies a loop candidate and computes the body pose of B in A. See the module docs.
pub fn relative_pose(
    a: &KeyframeFeatures,
    b: &KeyframeFeatures,
    params: &GeometryParams,
) -> Result<LoopVerdict, GeometryError> {
    relative_pose_timed(a, b, params).map(|(v, _)| v)
}

/// [`relative_pose`] for a query `a` that also brings turned views of itself ([`TurnedView`]:
/// the relocalisation rule's queries). When the plain check finds too few inliers, or too few
/// like features where its pose puts them (both what foreshortening does to ORB), each turned
/// view gets the same check the other way round: B's 3-D features against the turned view's
/// features, placed in A's image with their own stereo depth. The thresholds are the same; the
/// verdict is turned back into A ← B.
pub fn relative_pose_turned(
    a: &KeyframeFeatures,
    a_turned: &[TurnedView],
    b: &KeyframeFeatures,
    params: &GeometryParams,
) -> Result<LoopVerdict, GeometryError> {
    let plain = relative_pose(a, b, params)?;
    let short = matches!(
        &plain,
        LoopVerdict::Rejected {
            reason: RejectReason::TooFewMatches
                | RejectReason::TooFewPoints3d
                | RejectReason::PnpFailed
                | RejectReason::TooFewPnpInliers
                | RejectReason::ViewDisagrees { .. }
                | RejectReason::TooFewIcpInliers,
            ..
        }
    );
    if !short {
        return Ok(plain);
    }
    for view in a_turned {
        let (reverse, _) = check_pair(b, &view.features, &|px| view.covers(px), params)?;
        if let LoopVerdict::Rejected { reason, counts } = &reverse {
            tracing::debug!(
                yaw_deg = view.yaw_deg,
                reason = reason.code(),
                ?counts,
                "turned view rejected"
            );
        }
        if let LoopVerdict::Accepted {
            a_from_b,
            pnp,
            icp,
            disagreement_m,
            disagreement_deg,
            mut counts,
            support,
        } = reverse
        {
            // That verdict is B's body ← A's; its support lies in B's body frame.
            let b_from_a = a_from_b;
            let a_from_b = b_from_a.inverse();
            counts.turned_yaw_deg = view.yaw_deg.round() as i32;
            tracing::debug!(
                yaw_deg = view.yaw_deg,
                ?counts,
                "loop verified on a turned view"
            );
            return Ok(LoopVerdict::Accepted {
                a_from_b,
                pnp: PoseSolution {
                    a_from_b: pnp.a_from_b.inverse(),
                    inliers: pnp.inliers,
                },
                icp: PoseSolution {
                    a_from_b: icp.a_from_b.inverse(),
                    inliers: icp.inliers,
                },
                disagreement_m,
                disagreement_deg,
                counts,
                support: support.transformed(&a_from_b),
            });
        }
    }
    Ok(plain)
}

/// [`relative_pose`] with the time of each stage.
pub fn relative_pose_timed(
    a: &KeyframeFeatures,
    b: &KeyframeFeatures,
    params: &GeometryParams,
) -> Result<(LoopVerdict, StageTimes), GeometryError> {
    check_pair(a, b, &|_| true, params)
}

/// The check of A against B, where `b_covers` says which parts of B's image could hold
/// features (all of it, but for a turned view).
fn check_pair(
    a: &KeyframeFeatures,
    b: &KeyframeFeatures,
    b_covers: &dyn Fn([f32; 2]) -> bool,
    params: &GeometryParams,
) -> Result<(LoopVerdict, StageTimes), GeometryError> {
    let mut times = StageTimes::default();
    let mut counts = MatchCounts {
        features_a: a.len(),
        features_b: b.len(),
        ..MatchCounts::default()
    };
    let min_inliers = params.min_pnp_inliers as usize;
    let reject = |reason, counts, times| Ok((LoopVerdict::Rejected { reason, counts }, times));
    if a.len() < min_inliers || b.len() < min_inliers {
        return reject(RejectReason::TooFewFeatures, counts, times);
    }

    let t = Instant::now();
    let nearest: Vec<(usize, usize)> =
        hamming::nearest_neighbours(a.descriptors(), b.descriptors())
            .into_iter()
            .map(|(i, j, _)| (i, j))
            .collect();
    counts.matches = nearest.len();
    times.match_ms = ms_since(t);

    let t = Instant::now();
    let point_matches: Vec<gms::PointMatch> = nearest
        .iter()
        .map(|&(ia, ib)| gms::PointMatch {
            a_px: a.keypoints_px()[ia],
            b_px: b.keypoints_px()[ib],
        })
        .collect();
    let cfg = gms::GmsConfig {
        threshold_factor: params.gms_threshold,
        with_rotation: params.gms_rotation,
        with_scale: params.gms_scale,
    };
    let keep = gms::filter(
        &point_matches,
        (a.camera().width_px, a.camera().height_px),
        (b.camera().width_px, b.camera().height_px),
        &cfg,
    );
    let mut good: Vec<(usize, usize)> = nearest
        .iter()
        .zip(&keep)
        .filter(|(_, k)| **k)
        .map(|(m, _)| *m)
        .collect();
    counts.gms_inliers = good.len();
    times.gms_ms = ms_since(t);
    // A first pose short of min_pnp_inliers may still seed the guided search.
    let seed_min = match params.guided_min_inliers as usize {
        0 => min_inliers,
        g => g.min(min_inliers),
    };
    if good.len() < seed_min {
        return reject(RejectReason::TooFewMatches, counts, times);
    }

    let t = Instant::now();
    // PnP on the pairs whose A feature has a 3-D point; those points go back with the solution.
    let depth_sigma = |z: f64| depth_sigma_m(a.camera(), z, params.pnp_disparity_sigma_px);
    let pnp_on = |pairs: &[(usize, usize)]| {
        let (mut pts_a, mut sigma_a, mut px_b) = (Vec::new(), Vec::new(), Vec::new());
        for &(ia, ib) in pairs {
            if let Some(p) = a.point_cam_m(ia) {
                pts_a.push(p);
                sigma_a.push(depth_sigma(p.z));
                let k = b.keypoints_px()[ib];
                px_b.push([f64::from(k[0]), f64::from(k[1])]);
            }
        }
        let solved = pose::pnp_ransac(
            &pose::PnpPoints {
                at_m: &pts_a,
                depth_sigma_m: &sigma_a,
                pixels_b: &px_b,
            },
            b.camera(),
            params.pnp_reprojection_px,
            params.pnp_iterations,
        );
        (pts_a, solved)
    };
    let (mut pnp_points, pnp) = pnp_on(&good);
    let pnp_input = pnp_points.len();
    counts.pnp_input = pnp_input;
    if pnp_input < seed_min {
        times.pnp_ms = ms_since(t);
        return reject(RejectReason::TooFewPoints3d, counts, times);
    }
    let Some(mut pnp) = pnp else {
        times.pnp_ms = ms_since(t);
        return reject(RejectReason::PnpFailed, counts, times);
    };
    counts.pnp_inliers = pnp.inliers.len();
    if counts.pnp_inliers < min_inliers && counts.pnp_inliers >= seed_min {
        let guided = guided_matches(a, b, &pnp.cam_b_from_cam_a);
        counts.guided_matches = guided.len();
        if let (points, Some(again)) = pnp_on(&guided)
            && again.inliers.len() > counts.pnp_inliers
        {
            counts.pnp_inliers = again.inliers.len();
            pnp = again;
            good = guided;
            pnp_points = points;
        }
    }
    times.pnp_ms = ms_since(t);
    if counts.pnp_inliers < min_inliers {
        return reject(RejectReason::TooFewPnpInliers, counts, times);
    }
    (counts.view_predicted, counts.view_confirmed) =
        view_agreement(a, b, b_covers, &pnp.cam_b_from_cam_a);
    let agreement = counts.view_confirmed as f64 / counts.view_predicted.max(1) as f64;
    if agreement < params.min_view_agreement {
        return reject(RejectReason::ViewDisagrees { agreement }, counts, times);
    }

    let t = Instant::now();
    let (mut a3, mut b3) = (Vec::new(), Vec::new());
    for &(ia, ib) in &good {
        if let (Some(pa), Some(pb)) = (a.point_cam_m(ia), b.point_cam_m(ib)) {
            a3.push(pa);
            b3.push(pb);
        }
    }
    counts.icp_input = a3.len();
    let icp = pose::rigid_ransac(
        &a3,
        &b3,
        a.camera(),
        b.camera(),
        params.icp_error_px,
        params.icp_iterations,
    );
    times.icp_ms = ms_since(t);
    let icp = match icp {
        Some(s) if s.inliers.len() >= params.min_icp_inliers as usize => s,
        other => {
            counts.icp_inliers = other.map_or(0, |s| s.inliers.len());
            return reject(RejectReason::TooFewIcpInliers, counts, times);
        }
    };
    counts.icp_inliers = icp.inliers.len();

    let pnp_pose = body_pose(a, b, &pnp.cam_b_from_cam_a);
    let icp_pose = body_pose(a, b, &icp.cam_b_from_cam_a);
    let (dt, dr) = pose_difference(&pnp_pose, &icp_pose);
    if dt > params.max_disagree_m || dr > params.max_disagree_deg {
        return reject(
            RejectReason::SolversDisagree {
                translation_m: dt,
                rotation_deg: dr,
            },
            counts,
            times,
        );
    }
    let body_from_cam_a = a.camera().body_from_cam;
    let support = PointSpread::of(pnp.inliers.iter().filter_map(|&i| {
        let p = pnp_points.get(i)?;
        Some((body_from_cam_a * nalgebra::Point3::from(*p)).coords)
    }));
    tracing::debug!(
        ?counts,
        dt,
        dr,
        support_m = support.main_axis_std(),
        "loop pair accepted"
    );
    Ok((
        LoopVerdict::Accepted {
            a_from_b: pnp_pose,
            pnp: PoseSolution {
                a_from_b: pnp_pose,
                inliers: counts.pnp_inliers,
            },
            icp: PoseSolution {
                a_from_b: icp_pose,
                inliers: counts.icp_inliers,
            },
            disagreement_m: dt,
            disagreement_deg: dr,
            counts,
            support,
        },
        times,
    ))
}

/// Standard deviation (m) of a stereo depth `z_m` from a disparity `f·b/z` measured with
/// `disparity_sigma_px`: z²·σ/(f·b), along the camera's ray.
fn depth_sigma_m(cam: &RectifiedCamera, z_m: f64, disparity_sigma_px: f64) -> f64 {
    z_m * z_m * disparity_sigma_px / (cam.f_px * cam.baseline_m)
}

/// Back-projects a rectified pixel with depth into the camera frame.
fn back_project(cam: &RectifiedCamera, px: [f32; 2], depth_m: f32) -> Vector3<f64> {
    let z = f64::from(depth_m);
    Vector3::new(
        (f64::from(px[0]) - cam.cx_px) * z / cam.f_px,
        (f64::from(px[1]) - cam.cy_px) * z / cam.f_px,
        z,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use pose::tests::camera;
    use relocd_core::util::rng::SimRng;

    /// 400 features on a grid, 2 m away, with random descriptors.
    fn features(rng: &mut SimRng) -> (Vec<[f32; 2]>, Vec<[u8; 32]>) {
        let px = (0..400)
            .map(|i| [20.0 + (i % 25) as f32 * 28.0, 20.0 + (i / 25) as f32 * 28.0])
            .collect();
        let desc = (0..400)
            .map(|_| std::array::from_fn(|_| rng.below(256) as u8))
            .collect();
        (px, desc)
    }

    /// Stored features at `px` with `desc`, every one 2 m deep.
    fn at_2m(px: Vec<[f32; 2]>, desc: Vec<[u8; 32]>) -> KeyframeFeatures {
        let n = px.len();
        KeyframeFeatures::from_parts(camera(), px, desc, vec![2.0; n]).expect("features")
    }

    #[test]
    fn view_agreement_counts_features_that_land_on_like_ones() {
        let mut rng = SimRng::new(3);
        let (px, desc) = features(&mut rng);
        let a = at_2m(px.clone(), desc.clone());
        // The same view: every feature lands on itself.
        let same = at_2m(px.clone(), desc.clone());
        assert_eq!(
            view_agreement(&a, &same, &|_| true, &Isometry3::identity()),
            (400, 400)
        );
        // One object repeated (the first 100 features alike), the view around it not.
        let (_, other) = features(&mut rng);
        let mixed: Vec<[u8; 32]> = desc[..100].iter().chain(&other[100..]).copied().collect();
        let b = at_2m(px, mixed);
        assert_eq!(
            view_agreement(&a, &b, &|_| true, &Isometry3::identity()),
            (400, 100)
        );
        // A pose 10 px off (2 cm at 2 m, f = 450 px) finds nothing within 6 px.
        let shifted = Isometry3::translation(0.045, 0.0, 0.0);
        assert_eq!(view_agreement(&a, &same, &|_| true, &shifted).1, 0);
    }

    #[test]
    fn guided_search_pairs_each_feature_with_the_like_one_near_its_prediction() {
        let mut rng = SimRng::new(4);
        let (px, desc) = features(&mut rng);
        let a = at_2m(px.clone(), desc.clone());
        // B holds A's features in reverse order, each 3 px right of where the seed pose puts it.
        let moved = |dx: f32| -> KeyframeFeatures {
            let b_px = px.iter().rev().map(|p| [p[0] + dx, p[1]]).collect();
            let b_desc = desc.iter().rev().copied().collect();
            at_2m(b_px, b_desc)
        };
        let pairs = guided_matches(&a, &moved(3.0), &Isometry3::identity());
        assert_eq!(pairs.len(), 400);
        assert!(pairs.iter().all(|&(i, j)| j == 399 - i), "{pairs:?}");
        // 12 px away is outside the search radius (the grid's neighbours are 16 px away then).
        assert!(guided_matches(&a, &moved(12.0), &Isometry3::identity()).is_empty());
        // Unlike descriptors at the right places are no match.
        let (_, other) = features(&mut rng);
        let b = at_2m(px, other);
        assert!(guided_matches(&a, &b, &Isometry3::identity()).is_empty());
    }
}
