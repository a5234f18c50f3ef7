//! The image side of the daemon, as Kuse & Shen's producer-consumer threads:
//!
//! 1. accepted keyframes wait in a bounded [`StageQueue`] ([`super::queue`]); when it is full the
//!    oldest waiting keyframe is dropped and counted, so the VIO path that fills it never waits;
//! 2. the `describe` thread computes the whole-image descriptor and the stereo ORB features of a
//!    keyframe side by side, frees its images and asks the loop detector for a candidate;
//! 3. the `verify` thread keeps every keyframe's features, checks candidates geometrically and
//!    feeds keyframes and verified loops to the pose-graph thread ([`GraphSolver`]), whose
//!    corrections the VIO path applies ([`super::verify`]).

use std::collections::{BTreeMap, VecDeque};
use std::sync::mpsc::{SyncSender, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use opencv::core::{Mat, MatTraitConst};
use tokio::sync::watch;

use super::map::{self, MapSession, MapStats, MapThread, PriorDescriptor};
use super::metrics::{LatencySummary, StageLatencies};
use super::queue::{Completion, KeyframeJob, StageItem, StageQueue, settled};
use super::verify::{Described, Verified, VerifyOutcome, verify_loop};
use crate::fc_link::EventSender;
use crate::geometry::calibration::{CalibrationError, StereoCalibration};
use crate::geometry::{GeometryError, KeyframeFeatures, StereoFrontend, TurnedView};
use crate::params::{CameraParams, Params};
use crate::place::descriptor::Descriptor;
use crate::place::detector::{CandidateRule, KeyframeRef, LoopCandidate, LoopDetector};
use crate::pose_graph::{CorrectedKeyframe, Corrections, GraphSolver, PoseGraphError};
use crate::record::messages::{LoopRecord, MergeRecord};

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("camera.calibration {path}: {source}")]
    Calibration {
        path: String,
        source: CalibrationError,
    },
    #[error("camera.calibration {path}: {source}")]
    Geometry { path: String, source: GeometryError },
    #[error("image stages: {0}")]
    OpenCv(GeometryError),
    #[error("cannot start the {stage} thread: {source}")]
    Thread {
        stage: &'static str,
        source: std::io::Error,
    },
    #[error(transparent)]
    Graph(#[from] PoseGraphError),
    #[error(transparent)]
    Place(#[from] crate::place::detector::PlaceError),
    #[error(transparent)]
    Map(#[from] map::MapError),
}

/// Figures of the image stages, in the shutdown summary.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct StageStats {
    pub keyframes_queued: u64,
    pub keyframes_dropped: u64,
    pub keyframes_failed: u64,
    pub keyframes_in_graph: u64,
    pub queue_max_depth: usize,
    pub candidates: u64,
    pub loops_accepted: u64,
    pub loops_rejected: BTreeMap<String, u64>,
    /// Verified loops the graph refused (duplicates, too close in one world).
    pub loops_refused_by_graph: u64,
    /// Verified loops between unjoined worlds that waited for another to agree
    /// (`pose_graph.merge_min_loops`).
    pub loops_held: u64,
    pub loops_switched_off: u64,
    pub worlds: u32,
    pub loops: Vec<LoopRecord>,
    pub merges: Vec<MergeRecord>,
    /// What the stored keyframes keep (features, descriptors, records), bytes per keyframe.
    pub bytes_per_keyframe: f64,
    /// The map file, when `map.path` is set.
    pub map: Option<MapStats>,
    pub latency: BTreeMap<String, LatencySummary>,
}

/// What the stages hand back when they stop.
pub struct StageOutcome {
    pub stats: StageStats,
    /// Every graph keyframe after the last solve, in the reference frame of its set.
    pub trajectory: Vec<CorrectedKeyframe>,
}

/// The running image stages.
pub struct ImageStages {
    queue: Arc<StageQueue>,
    completions: Arc<Mutex<VecDeque<Completion>>>,
    corrections: watch::Receiver<Arc<Corrections>>,
    describe: JoinHandle<DescribeOutcome>,
    verify: JoinHandle<VerifyOutcome>,
    map: Option<JoinHandle<MapStats>>,
    first_world: u32,
}

struct DescribeOutcome {
    latency: StageLatencies,
    failed: u64,
    queued: u64,
    descriptor_bytes: usize,
}

/// `T_vio_body←calibration_body` from `camera.body_*`.
pub fn vio_body_from_calibration(c: &CameraParams) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(c.body_x_m, c.body_y_m, c.body_z_m),
        UnitQuaternion::from_euler_angles(
            c.body_roll_deg.to_radians(),
            c.body_pitch_deg.to_radians(),
            c.body_yaw_deg.to_radians(),
        ),
    )
}

/// Loads `camera.calibration`; `None` when it is empty (loop closure off).
pub fn load_calibration(params: &Params) -> Result<Option<StereoCalibration>, StageError> {
    let raw = params.camera.calibration.trim();
    if raw.is_empty() {
        return Ok(None);
    }
    // A parameters file's relative path was made absolute when it was loaded.
    let path = std::path::Path::new(raw);
    StereoCalibration::load(path)
        .map(Some)
        .map_err(|source| StageError::Calibration {
            path: path.display().to_string(),
            source,
        })
}

impl ImageStages {
    /// Starts the stages (and the map thread, with a map); fails when the calibration cannot
    /// be rectified or a thread cannot start. `fatal` gets an error found later that must stop
    /// the daemon.
    pub fn start(
        params: watch::Receiver<Params>,
        descriptor: Descriptor,
        calibration: &StereoCalibration,
        events: EventSender,
        map: Option<MapSession>,
        fatal: watch::Sender<Option<String>>,
        recorder: crate::record::Recorder,
    ) -> Result<ImageStages, StageError> {
        let p = params.borrow().clone();
        crate::geometry::single_threaded_opencv().map_err(StageError::OpenCv)?;
        let frontend = StereoFrontend::new(calibration, &p.geometry).map_err(|source| {
            StageError::Geometry {
                path: p.camera.calibration.clone(),
                source,
            }
        })?;
        let solver = GraphSolver::spawn(p.pose_graph.clone())?;
        let corrections = solver.corrections();
        let queue = Arc::new(StageQueue::new(p.camera.queue_keyframes as usize));
        let completions = Arc::new(Mutex::new(VecDeque::new()));
        let verified = Arc::new(Mutex::new(VerifyProgress::default()));
        let first_world = map.as_ref().map_or(0, MapSession::first_world);
        let (map_thread, map_ends) = match map {
            Some(session) => {
                let (t, ends) = map::start(session, events.clone(), fatal)?;
                (Some(t), Some(ends))
            }
            None => (None, None),
        };
        let (map_handle, map_records) = match map_thread {
            Some(MapThread { handle, records }) => (Some(handle), records),
            None => (None, None),
        };
        let (prior_descriptors, prior_features) = match map_ends {
            Some(e) => (e.describe, e.verify),
            None => (None, None),
        };
        let keep_descriptors = map_records.is_some();
        // Two keyframes in hand between the stages: enough to overlap them, little memory.
        let (to_verify, verify_rx) = sync_channel::<Verified>(2);
        let describe = {
            let queue = queue.clone();
            let params = params.clone();
            let worlds = corrections.clone();
            let verified = verified.clone();
            std::thread::Builder::new()
                .name("describe".to_string())
                .spawn(move || {
                    let ends = DescribeEnds {
                        prior: prior_descriptors,
                        keep_descriptors,
                        verified,
                    };
                    describe_loop(
                        &queue, params, worlds, descriptor, frontend, to_verify, ends,
                    )
                })
                .map_err(|source| StageError::Thread {
                    stage: "describe",
                    source,
                })?
        };
        let verify = {
            let completions = completions.clone();
            std::thread::Builder::new()
                .name("verify".to_string())
                .spawn(move || {
                    let ends = super::verify::VerifyEnds {
                        events,
                        prior: prior_features,
                        map: map_records,
                        first_world,
                        recorder,
                    };
                    verify_loop(verify_rx, params, solver, ends, &completions, &verified)
                })
                .map_err(|source| StageError::Thread {
                    stage: "verify",
                    source,
                })?
        };
        Ok(ImageStages {
            queue,
            completions,
            corrections,
            describe,
            verify,
            map: map_handle,
            first_world,
        })
    }

    /// This run's first world: the worlds before it are a loaded map's.
    pub fn first_world(&self) -> u32 {
        self.first_world
    }

    /// Queues an item for the stages without waiting; returns the `seq` of a keyframe dropped
    /// to make room.
    pub fn push(&self, item: StageItem) -> Option<u64> {
        self.queue.push(item)
    }

    /// Keyframes waiting now.
    pub fn depth(&self) -> usize {
        self.queue.depth()
    }

    /// A receiver of the pose graph's newest corrections.
    pub fn corrections(&self) -> watch::Receiver<Arc<Corrections>> {
        self.corrections.clone()
    }

    /// Keyframes the graph has caught up with (`graph_inputs` inputs taken), oldest first.
    pub fn settled(&self, graph_inputs: u64) -> Vec<Completion> {
        settled(&self.completions, graph_inputs)
    }

    /// Lets the stages finish what is queued, stops them and collects their figures.
    pub fn finish(self) -> StageOutcome {
        self.queue.close();
        let d = self.describe.join().ok();
        let v = self.verify.join().ok();
        // The verify stage hung up on the map thread: it commits what is pending and ends.
        let map = self.map.map(|h| {
            h.join().unwrap_or_else(|_| {
                tracing::error!("the map thread panicked; its figures are lost");
                MapStats::default()
            })
        });
        let (dropped, max_depth) = self.queue.figures();
        let Some(v) = v else {
            tracing::error!("the verify stage panicked; its figures are lost");
            return StageOutcome {
                stats: StageStats::default(),
                trajectory: Vec::new(),
            };
        };
        let mut stats = v.stats;
        stats.map = map.map(|mut m| {
            m.relocalized_t_ns = v.relocalized_t_ns;
            m
        });
        let mut latency = v.latency;
        stats.keyframes_dropped = dropped;
        stats.queue_max_depth = max_depth;
        let mut bytes = v.feature_bytes;
        if let Some(d) = d {
            latency.merge(&d.latency);
            stats.keyframes_failed = d.failed;
            stats.keyframes_queued = d.queued + dropped;
            bytes += d.descriptor_bytes;
        } else {
            tracing::error!("the describe stage panicked; its figures are lost");
        }
        // The stores also hold the prior map's keyframes.
        let held = stats.keyframes_in_graph + stats.map.as_ref().map_or(0, |m| m.loaded_keyframes);
        if held > 0 {
            stats.bytes_per_keyframe = bytes as f64 / held as f64;
        }
        stats.latency = latency.summaries();
        StageOutcome {
            stats,
            trajectory: v.trajectory,
        }
    }
}

/// The `describe` stage's ends to the map thread.
struct DescribeEnds {
    /// The prior map's descriptors, sent once.
    prior: Option<std::sync::mpsc::Receiver<Vec<PriorDescriptor>>>,
    /// Hand each keyframe's descriptor on, for the map file.
    keep_descriptors: bool,
    /// How far the `verify` stage got.
    verified: Arc<Mutex<VerifyProgress>>,
}

/// The last keyframe the `verify` stage finished, and the graph inputs it had sent by then.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct VerifyProgress {
    pub(super) seq: u64,
    pub(super) graph_inputs: u64,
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
fn describe_loop(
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
