//! The image side of the daemon, as Kuse & Shen's producer-consumer threads:
//!
//! 1. accepted keyframes wait in a bounded [`StageQueue`]; when it is full the oldest waiting
//!    keyframe is dropped and counted, so the VIO path that fills it never waits;
//! 2. the `describe` thread computes the whole-image descriptor and the stereo ORB features of a
//!    keyframe side by side, frees its images and asks the loop detector for a candidate;
//! 3. the `verify` thread keeps every keyframe's features, checks candidates geometrically and
//!    feeds keyframes and verified loops to the pose-graph thread ([`GraphSolver`]), whose
//!    corrections the VIO path applies.
//!
//! Frames: the VIO's body is FLU; the calibration's body (often the IMU) sits in it at
//! `camera.body_*`, and loop poses are moved into the VIO body before they reach the graph.

// Frames are spelled as in the maths: `a_T_b` is the pose of frame b in frame a.
#![allow(non_snake_case)]

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

use mavlink::dialects::ardupilotmega::MavSeverity;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use opencv::core::{Mat, MatTraitConst};
use tokio::sync::{mpsc, watch};

use crate::calibration::{CalibrationError, StereoCalibration};
use crate::descriptor::Descriptor;
use crate::fc_link;
use crate::geometry::{
    GeometryError, KeyframeFeatures, LoopVerdict, StereoFrontend, relative_pose,
};
use crate::metrics::{LatencySummary, StageLatencies};
use crate::params::{CameraParams, Params};
use crate::place_recognition::{KeyframeRef, LoopCandidate, LoopDetector};
use crate::pose_graph::{
    CorrectedKeyframe, Corrections, Event, GraphInput, GraphSolver, Keyframe, LoopMeasurement,
    PoseGraphError,
};
use crate::worlds::{MergeLink, NewWorldCause, WorldId};

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("camera.calibration {path}: {source}")]
    Calibration {
        path: String,
        source: CalibrationError,
    },
    #[error("camera.calibration {path}: {source}")]
    Geometry { path: String, source: GeometryError },
    #[error("cannot start the {stage} thread: {source}")]
    Thread {
        stage: &'static str,
        source: std::io::Error,
    },
    #[error(transparent)]
    Graph(#[from] PoseGraphError),
    #[error(transparent)]
    Place(#[from] crate::place_recognition::PlaceError),
}

/// One accepted keyframe on its way through the stages; the images are freed in `describe`.
pub struct KeyframeJob {
    /// Accepted-keyframe number from 1; also the keyframe's id in the detector and the graph.
    pub seq: u64,
    pub t_ns: i64,
    pub world: WorldId,
    pub vio_session: u64,
    /// VIO pose at the exposure: FLU body in the VIO world (ENU).
    pub world_T_body: Isometry3<f64>,
    pub width: u32,
    pub height: u32,
    /// Row-major mono8 without padding.
    pub left: Vec<u8>,
    pub right: Vec<u8>,
    pub enqueued: Instant,
}

/// What flows through the stages, in order.
pub enum StageItem {
    Keyframe(KeyframeJob),
    /// A new world starts; never dropped, so the graph sees worlds in order with keyframes.
    NewWorld {
        world: WorldId,
        t_ns: i64,
        cause: NewWorldCause,
    },
}

struct QueueState {
    items: VecDeque<StageItem>,
    keyframes: usize,
    closed: bool,
    dropped: u64,
    max_depth: usize,
}

/// The bounded queue in front of the image stages: pushing never blocks; when `capacity`
/// keyframes wait, the oldest is dropped (world markers are kept).
pub struct StageQueue {
    state: Mutex<QueueState>,
    ready: Condvar,
    capacity: usize,
}

impl StageQueue {
    pub fn new(capacity: usize) -> Self {
        Self {
            state: Mutex::new(QueueState {
                items: VecDeque::new(),
                keyframes: 0,
                closed: false,
                dropped: 0,
                max_depth: 0,
            }),
            ready: Condvar::new(),
            capacity: capacity.max(1),
        }
    }

    fn lock(&self) -> MutexGuard<'_, QueueState> {
        // A panicking stage leaves plain data behind; the queue stays usable.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues an item; returns the `seq` of a keyframe dropped to make room.
    pub fn push(&self, item: StageItem) -> Option<u64> {
        let mut s = self.lock();
        let mut dropped = None;
        if let StageItem::Keyframe(_) = item {
            if s.keyframes >= self.capacity
                && let Some(i) = s
                    .items
                    .iter()
                    .position(|x| matches!(x, StageItem::Keyframe(_)))
                && let Some(StageItem::Keyframe(old)) = s.items.remove(i)
            {
                s.keyframes -= 1;
                s.dropped += 1;
                dropped = Some(old.seq);
            }
            s.keyframes += 1;
        }
        s.items.push_back(item);
        s.max_depth = s.max_depth.max(s.keyframes);
        drop(s);
        self.ready.notify_one();
        dropped
    }

    /// The next item; `None` once closed and empty.
    fn pop(&self) -> Option<StageItem> {
        let mut s = self.lock();
        loop {
            if let Some(item) = s.items.pop_front() {
                if let StageItem::Keyframe(_) = item {
                    s.keyframes -= 1;
                }
                return Some(item);
            }
            if s.closed {
                return None;
            }
            s = self.ready.wait(s).unwrap_or_else(|p| p.into_inner());
        }
    }

    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Keyframes waiting now.
    pub fn depth(&self) -> usize {
        self.lock().keyframes
    }

    fn figures(&self) -> (u64, usize) {
        let s = self.lock();
        (s.dropped, s.max_depth)
    }
}

/// A keyframe that has left the `verify` stage: it is settled once the graph has taken
/// `graph_inputs` inputs in all.
#[derive(Clone, Copy, Debug)]
pub struct Completion {
    pub seq: u64,
    pub graph_inputs: u64,
    pub enqueued: Instant,
}

struct Described {
    job_seq: u64,
    t_ns: i64,
    world: WorldId,
    vio_session: u64,
    world_T_body: Isometry3<f64>,
    enqueued: Instant,
    /// `None` when the keyframe could not be processed (logged and counted).
    features: Option<KeyframeFeatures>,
    candidate: Option<LoopCandidate>,
}

enum Verified {
    Keyframe(Box<Described>),
    NewWorld { t_ns: i64, cause: NewWorldCause },
}

/// A verified loop, for the report.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct LoopRecord {
    pub query_id: u64,
    pub matched_id: u64,
    pub query_t_ns: i64,
    pub matched_t_ns: i64,
    pub query_world: u32,
    pub matched_world: u32,
    pub score: f32,
    pub pnp_inliers: u32,
}

/// A world that joined another set.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct MergeRecord {
    pub world: u32,
    pub previous_reference: u32,
    pub reference: u32,
    /// Time of the query keyframe of the merging loop (ns, VIO clock).
    pub t_ns: i64,
    pub query_id: u64,
    pub matched_id: u64,
    /// `direct` or `chained` (breadth-first through other worlds).
    pub link: String,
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
    pub loops_switched_off: u64,
    pub worlds: u32,
    pub loops: Vec<LoopRecord>,
    pub merges: Vec<MergeRecord>,
    /// What the stored keyframes keep (features, descriptors, records), bytes per keyframe.
    pub bytes_per_keyframe: f64,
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
    pub queue: Arc<StageQueue>,
    pub completions: Arc<Mutex<VecDeque<Completion>>>,
    pub corrections: watch::Receiver<Arc<Corrections>>,
    describe: JoinHandle<DescribeOutcome>,
    verify: JoinHandle<VerifyOutcome>,
}

struct DescribeOutcome {
    latency: StageLatencies,
    failed: u64,
    queued: u64,
    descriptor_bytes: usize,
}

struct VerifyOutcome {
    stats: StageStats,
    latency: StageLatencies,
    trajectory: Vec<CorrectedKeyframe>,
    feature_bytes: usize,
}

/// `T_vio_body←calibration_body` from `camera.body_*`.
pub fn vio_body_t_calibration(c: &CameraParams) -> Isometry3<f64> {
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
    let path = crate::descriptor::resolve_model_path(raw);
    StereoCalibration::load(&path)
        .map(Some)
        .map_err(|source| StageError::Calibration {
            path: path.display().to_string(),
            source,
        })
}

/// Completed keyframes the graph has caught up with, removed from the front of `completions`.
pub fn settled(completions: &Mutex<VecDeque<Completion>>, graph_inputs: u64) -> Vec<Completion> {
    let mut q = completions.lock().unwrap_or_else(|p| p.into_inner());
    let mut out = Vec::new();
    while q.front().is_some_and(|c| c.graph_inputs <= graph_inputs) {
        out.extend(q.pop_front());
    }
    out
}

impl ImageStages {
    /// Starts the stages; fails when the calibration cannot be rectified or a thread cannot
    /// start.
    pub fn start(
        params: watch::Receiver<Params>,
        descriptor: Descriptor,
        calibration: &StereoCalibration,
        events: mpsc::Sender<fc_link::Event>,
    ) -> Result<ImageStages, StageError> {
        let p = params.borrow().clone();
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
        // Two keyframes in hand between the stages: enough to overlap them, little memory.
        let (to_verify, verify_rx) = sync_channel::<Verified>(2);
        let describe = {
            let queue = queue.clone();
            let params = params.clone();
            std::thread::Builder::new()
                .name("describe".to_string())
                .spawn(move || describe_loop(&queue, params, descriptor, frontend, to_verify))
                .map_err(|source| StageError::Thread {
                    stage: "describe",
                    source,
                })?
        };
        let verify = {
            let completions = completions.clone();
            std::thread::Builder::new()
                .name("verify".to_string())
                .spawn(move || verify_loop(verify_rx, params, solver, events, &completions))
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
        })
    }

    /// Lets the stages finish what is queued, stops them and collects their figures.
    pub fn finish(self) -> StageOutcome {
        self.queue.close();
        let d = self.describe.join().ok();
        let v = self.verify.join().ok();
        let (dropped, max_depth) = self.queue.figures();
        let Some(v) = v else {
            tracing::error!("the verify stage panicked; its figures are lost");
            return StageOutcome {
                stats: StageStats::default(),
                trajectory: Vec::new(),
            };
        };
        let mut stats = v.stats;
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
        if stats.keyframes_in_graph > 0 {
            stats.bytes_per_keyframe = bytes as f64 / stats.keyframes_in_graph as f64;
        }
        stats.latency = latency.summaries();
        StageOutcome {
            stats,
            trajectory: v.trajectory,
        }
    }
}

fn describe_loop(
    queue: &StageQueue,
    mut params: watch::Receiver<Params>,
    mut descriptor: Descriptor,
    mut frontend: StereoFrontend,
    out: SyncSender<Verified>,
) -> DescribeOutcome {
    let mut detector = LoopDetector::new(descriptor.dim(), &params.borrow().place_recognition);
    let mut latency = StageLatencies::default();
    let (mut failed, mut queued) = (0, 0);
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
        let (features, candidate) = match describe_one(
            &job,
            &mut descriptor,
            &mut frontend,
            &mut detector,
            &mut latency,
        ) {
            Ok(x) => x,
            Err(e) => {
                failed += 1;
                tracing::warn!(keyframe = job.seq, error = %e, "keyframe not processed");
                (None, None)
            }
        };
        let described = Described {
            job_seq: job.seq,
            t_ns: job.t_ns,
            world: job.world,
            vio_session: job.vio_session,
            world_T_body: job.world_T_body,
            enqueued: job.enqueued,
            features,
            candidate,
        };
        // The images go with the job here.
        drop(job);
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
    Descriptor(#[from] crate::descriptor::DescriptorError),
    #[error("features: {0}")]
    Geometry(#[from] GeometryError),
    #[error("loop detector: {0}")]
    Place(#[from] crate::place_recognition::PlaceError),
    #[error("image as OpenCV matrix: {0}")]
    OpenCv(#[from] opencv::Error),
}

type DescribeResult = (Option<KeyframeFeatures>, Option<LoopCandidate>);

fn describe_one(
    job: &KeyframeJob,
    descriptor: &mut Descriptor,
    frontend: &mut StereoFrontend,
    detector: &mut LoopDetector,
    latency: &mut StageLatencies,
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
    let t = Instant::now();
    let candidate = detector.add(
        KeyframeRef {
            id: job.seq,
            world: job.world.0,
            t_ns: job.t_ns,
        },
        &d,
    )?;
    latency.record("detect", t.elapsed());
    Ok((Some(features), candidate))
}

/// Where a stored keyframe came from, for loop and merge records.
struct StoredKeyframe {
    features: KeyframeFeatures,
    t_ns: i64,
    world: WorldId,
}

fn verify_loop(
    rx: Receiver<Verified>,
    params: watch::Receiver<Params>,
    solver: GraphSolver,
    events: mpsc::Sender<fc_link::Event>,
    completions: &Mutex<VecDeque<Completion>>,
) -> VerifyOutcome {
    let vio_t_calib = vio_body_t_calibration(&params.borrow().camera);
    let mut store: HashMap<u64, StoredKeyframe> = HashMap::new();
    let mut stats = StageStats::default();
    let mut latency = StageLatencies::default();
    let mut sent: u64 = 0;
    let mut feature_bytes = 0usize;
    // Inputs of one keyframe (and the world starts before it) go to the graph as one batch.
    let mut batch: Vec<GraphInput> = Vec::new();
    let handle_events = |list: Vec<Event>,
                         stats: &mut StageStats,
                         store: &HashMap<u64, StoredKeyframe>| {
        for e in list {
            match e {
                Event::WorldsMerged(m) => {
                    let t_ns = store.get(&m.via_loop.0).map_or(0, |k| k.t_ns);
                    let link = match m.link {
                        MergeLink::Direct => "direct",
                        MergeLink::Indirect => "chained",
                    };
                    let text = format!(
                        "relocd: world {} joined world {} ({link})",
                        m.world.0, m.reference.0
                    );
                    tracing::info!(%text, query = m.via_loop.0, matched = m.via_loop.1, "merge");
                    let _ = events.try_send(fc_link::Event {
                        severity: MavSeverity::MAV_SEVERITY_NOTICE,
                        text,
                    });
                    stats.merges.push(MergeRecord {
                        world: m.world.0,
                        previous_reference: m.previous_reference.0,
                        reference: m.reference.0,
                        t_ns,
                        query_id: m.via_loop.0,
                        matched_id: m.via_loop.1,
                        link: link.to_string(),
                    });
                }
                Event::LoopSwitchedOff {
                    query,
                    matched,
                    switch,
                } => {
                    stats.loops_switched_off += 1;
                    let _ = events.try_send(fc_link::Event {
                        severity: MavSeverity::MAV_SEVERITY_WARNING,
                        text: format!("relocd: loop {query}-{matched} switched off ({switch:.2})"),
                    });
                }
                Event::InputRejected { reason } => {
                    stats.loops_refused_by_graph += 1;
                    tracing::debug!(%reason, "graph refused an input");
                }
                Event::WorldCreated { world, .. } => stats.worlds = stats.worlds.max(world.0 + 1),
                Event::KidnapDetected { .. } => {}
            }
        }
    };
    while let Ok(item) = rx.recv() {
        let kf = match item {
            Verified::NewWorld { t_ns, cause } => {
                batch.push(GraphInput::NewWorld { t_ns, cause });
                continue;
            }
            Verified::Keyframe(kf) => kf,
        };
        let Described {
            job_seq,
            t_ns,
            world,
            vio_session,
            world_T_body,
            enqueued,
            features,
            candidate,
        } = *kf;
        if let Some(features) = features {
            batch.push(GraphInput::Keyframe(Keyframe {
                id: job_seq,
                t_ns,
                vio_session,
                world_T_body,
            }));
            stats.keyframes_in_graph += 1;
            feature_bytes += features.stored_bytes();
            store.insert(
                job_seq,
                StoredKeyframe {
                    features,
                    t_ns,
                    world,
                },
            );
            if let Some(c) = candidate {
                stats.candidates += 1;
                let t = Instant::now();
                let geometry = params.borrow().geometry.clone();
                let verdict = match (store.get(&c.query.id), store.get(&c.matched.id)) {
                    (Some(q), Some(m)) => Some(relative_pose(&q.features, &m.features, &geometry)),
                    _ => None,
                };
                latency.record("geometry", t.elapsed());
                match verdict {
                    Some(Ok(LoopVerdict::Accepted { a_t_b, pnp, .. })) => {
                        stats.loops_accepted += 1;
                        let query_T_matched = vio_t_calib * a_t_b * vio_t_calib.inverse();
                        let matched = store.get(&c.matched.id);
                        stats.loops.push(LoopRecord {
                            query_id: c.query.id,
                            matched_id: c.matched.id,
                            query_t_ns: c.query.t_ns,
                            matched_t_ns: c.matched.t_ns,
                            query_world: c.query.world,
                            matched_world: matched.map_or(c.matched.world, |m| m.world.0),
                            score: c.score,
                            pnp_inliers: pnp.inliers as u32,
                        });
                        batch.push(GraphInput::Loop(LoopMeasurement {
                            query: c.query.id,
                            matched: c.matched.id,
                            query_T_matched,
                            inliers: pnp.inliers as u32,
                        }));
                    }
                    Some(Ok(LoopVerdict::Rejected { reason, .. })) => {
                        *stats
                            .loops_rejected
                            .entry(reason.code().to_string())
                            .or_default() += 1;
                    }
                    Some(Err(e)) => {
                        *stats.loops_rejected.entry("error".to_string()).or_default() += 1;
                        tracing::warn!(error = %e, "geometric check failed");
                    }
                    None => {
                        *stats
                            .loops_rejected
                            .entry("features_missing".to_string())
                            .or_default() += 1;
                    }
                }
            }
        }
        if !batch.is_empty() {
            let n = batch.len() as u64;
            match solver.send_batch(std::mem::take(&mut batch)) {
                Ok(()) => sent += n,
                Err(e) => {
                    tracing::error!(error = %e, "pose graph gone; keyframes are no longer fused")
                }
            }
        }
        handle_events(solver.drain_events(), &mut stats, &store);
        completions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push_back(Completion {
                seq: job_seq,
                graph_inputs: sent,
                enqueued,
            });
    }
    // Everything sent is applied before the graph is handed back.
    let trajectory = match solver.finish() {
        Ok((graph, events)) => {
            handle_events(events, &mut stats, &store);
            graph.corrected_keyframes()
        }
        Err(e) => {
            tracing::error!(error = %e, "pose graph lost; no final trajectory");
            Vec::new()
        }
    };
    VerifyOutcome {
        stats,
        latency,
        trajectory,
        feature_bytes,
    }
}

/// Figures of `relocd bench memory`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MemoryReport {
    pub keyframes: usize,
    pub features_per_keyframe: usize,
    /// What the stores say they hold, per keyframe.
    pub bytes_per_keyframe: f64,
    /// Resident memory before and after filling the stores, and the process's peak (MiB).
    pub rss_before_mb: f64,
    pub rss_after_mb: f64,
    pub peak_rss_mb: f64,
}

/// Fills the stores a long flight fills (the loop detector's descriptors, the `verify` stage's
/// keyframe features, the pose graph's keyframes) with `keyframes` keyframes of the given
/// size, with the daemon's own types, and measures the process's resident memory.
pub fn bench_memory(
    params: &Params,
    keyframes: usize,
    features: usize,
    dim: usize,
) -> Result<MemoryReport, StageError> {
    let before = crate::metrics::rss_mb().unwrap_or(0.0);
    let camera = crate::calibration::RectifiedCamera {
        width_px: 752,
        height_px: 480,
        f_px: 435.0,
        cx_px: 367.0,
        cy_px: 252.0,
        baseline_m: 0.11,
        body_t_cam: Isometry3::identity(),
    };
    let mut rng = crate::trajectory::SimRng::new(7);
    let mut detector = LoopDetector::new(dim, &params.place_recognition);
    let mut graph = crate::pose_graph::PoseGraph::new(params.pose_graph.clone());
    let mut store: HashMap<u64, StoredKeyframe> = HashMap::new();
    let mut feature_bytes = 0;
    for k in 0..keyframes {
        let mut d: Vec<f32> = (0..dim).map(|_| rng.normal() as f32).collect();
        let n = d.iter().map(|x| x * x).sum::<f32>().sqrt();
        d.iter_mut().for_each(|x| *x /= n);
        let t_ns = k as i64 * 100_000_000;
        let kf = KeyframeRef {
            id: k as u64,
            world: 0,
            t_ns,
        };
        detector.add(kf, &d)?;
        graph.add_keyframe(Keyframe {
            id: k as u64,
            t_ns,
            vio_session: 1,
            world_T_body: Isometry3::translation(k as f64 * 0.1, 0.0, 0.0),
        })?;
        let f = KeyframeFeatures::from_parts(
            camera.clone(),
            (0..features)
                .map(|_| {
                    [
                        (rng.uniform() * 751.0) as f32,
                        (rng.uniform() * 479.0) as f32,
                    ]
                })
                .collect(),
            (0..features).map(|_| [rng.below(256) as u8; 32]).collect(),
            (0..features)
                .map(|i| {
                    if i % 2 == 0 {
                        1.0 + rng.uniform() as f32
                    } else {
                        f32::NAN
                    }
                })
                .collect(),
        )
        .map_err(|source| StageError::Geometry {
            path: "bench".to_string(),
            source,
        })?;
        feature_bytes += f.stored_bytes();
        store.insert(
            k as u64,
            StoredKeyframe {
                features: f,
                t_ns,
                world: WorldId(0),
            },
        );
    }
    let held = feature_bytes + detector.memory_bytes();
    let after = crate::metrics::rss_mb().unwrap_or(0.0);
    Ok(MemoryReport {
        keyframes,
        features_per_keyframe: features,
        bytes_per_keyframe: held as f64 / keyframes.max(1) as f64,
        rss_before_mb: before,
        rss_after_mb: after,
        peak_rss_mb: crate::metrics::peak_rss_mb().unwrap_or(after),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(seq: u64) -> StageItem {
        StageItem::Keyframe(KeyframeJob {
            seq,
            t_ns: seq as i64,
            world: WorldId(0),
            vio_session: 1,
            world_T_body: Isometry3::identity(),
            width: 1,
            height: 1,
            left: vec![0],
            right: vec![0],
            enqueued: Instant::now(),
        })
    }

    #[test]
    fn a_full_queue_drops_the_oldest_keyframe_and_keeps_world_markers() {
        let q = StageQueue::new(2);
        assert_eq!(q.push(job(1)), None);
        q.push(StageItem::NewWorld {
            world: WorldId(1),
            t_ns: 2,
            cause: NewWorldCause::Start,
        });
        assert_eq!(q.push(job(2)), None);
        assert_eq!(q.push(job(3)), Some(1), "oldest keyframe dropped");
        assert_eq!(q.depth(), 2);
        q.close();
        let order: Vec<String> = std::iter::from_fn(|| q.pop())
            .map(|i| match i {
                StageItem::Keyframe(j) => format!("kf{}", j.seq),
                StageItem::NewWorld { world, .. } => format!("{world}"),
            })
            .collect();
        assert_eq!(order, ["w1", "kf2", "kf3"]);
        assert_eq!(q.figures(), (1, 2));
    }
}
