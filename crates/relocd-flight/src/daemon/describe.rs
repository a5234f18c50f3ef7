//! The `describe` stage: for each queued keyframe, the whole-image descriptor and the stereo
//! ORB features side by side, its images freed, then the loop detector's candidates, brought
//! to the world joins the pose graph stands at ([`sync_world_joins`]).

use std::sync::mpsc::SyncSender;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use opencv::core::{Mat, MatTraitConst};
use tokio::sync::watch;

use super::map::PriorDescriptor;
use super::metrics::StageLatencies;
use super::queue::{KeyframeJob, StageItem, StageQueue};
use super::verify::{Described, Verified, VerifyProgress};
use crate::geometry::{GeometryError, KeyframeFeatures, StereoFrontend, TurnedView};
use crate::place::descriptor::Descriptor;
use crate::place::detector::{CandidateRule, KeyframeRef, LoopCandidate, LoopDetector};
use crate::pose_graph::Corrections;
use relocd_core::params::Params;

pub(super) struct DescribeOutcome {
    pub(super) latency: StageLatencies,
    pub(super) failed: u64,
    pub(super) queued: u64,
    pub(super) descriptor_bytes: usize,
}

/// The `describe` stage's ends to the map thread.
pub(super) struct DescribeEnds {
    /// The prior map's descriptors, sent once.
    pub(super) prior: Option<std::sync::mpsc::Receiver<Vec<PriorDescriptor>>>,
    /// Hand each keyframe's descriptor on, for the map file.
    pub(super) keep_descriptors: bool,
    /// How far the `verify` stage got.
    pub(super) verified: Arc<Mutex<VerifyProgress>>,
}

/// How long the `describe` stage waits for the graph to apply the previous keyframe before it
/// goes on with the joins it has (a stage that stopped must not stall the others).
const JOIN_WAIT_LIMIT: Duration = Duration::from_secs(2);

/// Brings the detector's world joins to where the pose graph stands once the keyframe sent
/// before has been verified and applied, so that the candidates of a keyframe do not depend on
/// how the threads were scheduled: a flight and its lockstep replay (`relocd sitl
/// --recording`) propose the same ones. Called after the descriptor and the features, so they
/// still overlap the previous keyframe's verification. Returns how long it waited.
fn sync_world_joins(
    detector: &mut LoopDetector,
    worlds: &mut watch::Receiver<Arc<Corrections>>,
    verified: &Mutex<VerifyProgress>,
    last_sent: Option<u64>,
) -> Duration {
    let start = Instant::now();
    if let Some(prev) = last_sent {
        loop {
            let v = *verified.lock().unwrap_or_else(|p| p.into_inner());
            if v.seq >= prev && worlds.borrow().inputs >= v.graph_inputs {
                break;
            }
            if start.elapsed() > JOIN_WAIT_LIMIT {
                tracing::warn!(
                    keyframe = prev,
                    "the pose graph did not catch up; candidates use the joins known so far"
                );
                break;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    if worlds.has_changed().unwrap_or(false) {
        let c = worlds.borrow_and_update();
        detector.set_world_references(c.worlds.iter().map(|w| w.reference.0));
    }
    start.elapsed()
}

/// The `describe` stage; `worlds` tells it which worlds the pose graph has joined.
pub(super) fn describe_loop(
    queue: &StageQueue,
    mut params: watch::Receiver<Params>,
    mut worlds: watch::Receiver<Arc<Corrections>>,
    mut descriptor: Descriptor,
    mut frontend: StereoFrontend,
    out: SyncSender<Verified>,
    ends: DescribeEnds,
) -> DescribeOutcome {
    let mut detector = LoopDetector::new(descriptor.dim(), &params.borrow().place_recognition);
    // The map's keyframes are searchable before the first live keyframe is described; until
    // the map thread has them, keyframes wait in the queue (the VIO path does not).
    if let Some(prior) = ends.prior.and_then(|rx| rx.recv().ok()) {
        let mut refused = 0usize;
        for p in prior {
            let r = KeyframeRef {
                id: p.graph_id,
                world: 0,
                t_ns: p.t_ns,
            };
            if let Err(e) = detector.add_prior(r, &p.descriptor) {
                refused += 1;
                tracing::debug!(keyframe = p.graph_id, error = %e, "map keyframe not searchable");
            }
        }
        if refused > 0 {
            tracing::warn!(
                refused,
                "map keyframes whose descriptor does not fit the model are not searchable"
            );
        }
    }
    let mut latency = StageLatencies::default();
    let (mut failed, mut queued) = (0, 0);
    let mut last_sent = None;
    while let Some(item) = queue.pop() {
        let job = match item {
            StageItem::NewWorld { t_ns, cause, .. } => {
                if out.send(Verified::NewWorld { t_ns, cause }).is_err() {
                    break;
                }
                continue;
            }
            StageItem::Keyframe(job) => job,
        };
        queued += 1;
        latency.record("queue_wait", job.enqueued.elapsed());
        if params.has_changed().unwrap_or(false) {
            let p = params.borrow_and_update();
            detector.set_params(&p.place_recognition);
            if let Err(e) = frontend.set_params(&p.geometry) {
                tracing::warn!(error = %e, "new geometry parameters not applied");
            }
        }
        // Each turn set (0: off) gives a left and a right view.
        let turn_yaws_deg: Vec<f64> = {
            let g = &params.borrow().geometry;
            [g.turn_yaw_deg, g.turn_yaw_inner_deg]
                .into_iter()
                .filter(|y| *y > 0.0)
                .flat_map(|y| [y, -y])
                .collect()
        };
        let DescribeResult {
            features,
            candidates,
            turned,
            descriptor: whole_image,
        } = match describe_one(
            &job,
            (&mut descriptor, &mut frontend, &mut detector),
            &mut latency,
            &turn_yaws_deg,
            &mut |detector: &mut LoopDetector| {
                sync_world_joins(detector, &mut worlds, &ends.verified, last_sent)
            },
        ) {
            Ok(x) => x,
            Err(e) => {
                failed += 1;
                tracing::warn!(keyframe = job.seq, error = %e, "keyframe not processed");
                DescribeResult {
                    features: None,
                    candidates: Vec::new(),
                    turned: Vec::new(),
                    descriptor: Vec::new(),
                }
            }
        };
        let described = Described {
            seq: job.seq,
            t_ns: job.t_ns,
            world: job.world,
            vio_session: job.vio_session,
            world_from_body: job.world_from_body,
            enqueued: job.enqueued,
            features,
            candidates,
            turned,
            descriptor: if ends.keep_descriptors {
                whole_image
            } else {
                Vec::new()
            },
        };
        // The images go with the job here.
        drop(job);
        last_sent = Some(described.seq);
        if out.send(Verified::Keyframe(Box::new(described))).is_err() {
            break;
        }
    }
    DescribeOutcome {
        latency,
        failed,
        queued,
        descriptor_bytes: detector.memory_bytes(),
    }
}

#[derive(Debug, thiserror::Error)]
enum DescribeError {
    #[error("descriptor: {0}")]
    Descriptor(#[from] crate::place::descriptor::DescriptorError),
    #[error("features: {0}")]
    Geometry(#[from] GeometryError),
    #[error("loop detector: {0}")]
    Place(#[from] crate::place::detector::PlaceError),
    #[error("image as OpenCV matrix: {0}")]
    OpenCv(#[from] opencv::Error),
}

struct DescribeResult {
    features: Option<KeyframeFeatures>,
    candidates: Vec<LoopCandidate>,
    turned: Vec<TurnedView>,
    descriptor: Vec<f32>,
}

/// One keyframe through the `describe` stage; `sync` brings the detector's world joins up to
/// date before it is searched ([`sync_world_joins`]).
fn describe_one(
    job: &KeyframeJob,
    (descriptor, frontend, detector): (&mut Descriptor, &mut StereoFrontend, &mut LoopDetector),
    latency: &mut StageLatencies,
    turn_yaws_deg: &[f64],
    sync: &mut dyn FnMut(&mut LoopDetector) -> Duration,
) -> Result<DescribeResult, DescribeError> {
    let left = Mat::new_rows_cols_with_data(job.height as i32, job.width as i32, &job.left)?
        .try_clone()?;
    // The descriptor network and ORB/stereo are independent: run them on both cores.
    let (d, f) = rayon::join(
        || {
            let t = Instant::now();
            descriptor.describe(&left).map(|d| (d, t.elapsed()))
        },
        || {
            let t = Instant::now();
            frontend
                .keyframe_features(&job.left, &job.right, job.width, job.height)
                .map(|f| (f, t.elapsed()))
        },
    );
    let (d, describe_time) = d?;
    let (features, features_time) = f?;
    latency.record("descriptor", describe_time);
    latency.record("features", features_time);
    latency.record("join_wait", sync(detector));
    let t = Instant::now();
    let candidates = detector.add(
        KeyframeRef {
            id: job.seq,
            world: job.world.0,
            t_ns: job.t_ns,
        },
        &d,
    )?;
    latency.record("detect", t.elapsed());
    // A kidnapped world's queries may see the old place from a large heading change.
    let mut turned = Vec::new();
    if !turn_yaws_deg.is_empty()
        && candidates
            .iter()
            .any(|c| c.rule == CandidateRule::Relocalisation)
    {
        let t = Instant::now();
        // Optional: without them the candidates still get the plain check.
        match frontend.turned_views(&job.left, &job.right, job.width, job.height, turn_yaws_deg) {
            Ok(views) => turned = views,
            Err(e) => tracing::warn!(keyframe = job.seq, error = %e, "no turned views"),
        }
        latency.record("turned_views", t.elapsed());
    }
    Ok(DescribeResult {
        features: Some(features),
        candidates,
        turned,
        descriptor: d,
    })
}
