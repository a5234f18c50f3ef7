//! The daemon, wired in one place: iceoryx2 input → validation → kidnap detection and worlds →
//! correction of the VIO pose → the flight-controller link, on the `vio-input` thread; accepted
//! keyframes go to the image stages ([`crate::keyframe_stages`]) through a queue that never
//! blocks, and their pose-graph corrections come back on a watch channel that is only read.
//!
//! `reset_counter` steps exactly when the pose we send jumps for a reason of ours: a VIO
//! re-initialisation (new session id, hence a new world frame), a change of the frame the pose
//! is expressed in (a world joined an older one), or a correction change above
//! `pose_graph.reset_jump_m` / `_deg`. Several reasons on one sample make one step.

// Frames are spelled as in the maths: `a_T_b` is the pose of frame b in frame a.
#![allow(non_snake_case)]

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavSeverity;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use tokio::sync::{mpsc, watch};

use crate::calibration::StereoCalibration;
use crate::descriptor::Descriptor;
use crate::fc_link::{
    self, Event, LinkConfig, LinkInputs, LinkProgress, LinkState, LinkStats, PoseOut,
};
use crate::ipc::{self, IpcError, KeyframeHeader, Progress, Validator, VioSample};
use crate::keyframe_stages::{
    Completion, ImageStages, KeyframeJob, StageError, StageItem, StageOutcome, StageStats, settled,
};
use crate::metrics::{self, LatencyHistogram, LatencySummary};
use crate::params::Params;
use crate::pose_graph::{
    CorrectedKeyframe, Corrections, OutputDecision, PoseCorrector, output_decision,
};
use crate::worlds::{KidnapDetector, KidnapSignal, NewWorldCause, TrackingState, WorldId};

/// Counters of the VIO path, printed in the shutdown summary.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct InputStats {
    pub vio_received: u64,
    pub vio_accepted: u64,
    pub keyframes_received: u64,
    pub keyframes_accepted: u64,
    /// Accepted keyframes not processed because the VIO had lost track (or they belonged to a
    /// VIO session that had already ended).
    pub keyframes_skipped: u64,
    /// Keyframes fully handled (processed and fused, dropped, or skipped).
    pub keyframes_handled: u64,
    pub dropped: std::collections::BTreeMap<String, u64>,
    pub vio_sessions: u64,
    pub worlds_started: u64,
    pub reset_counter: u8,
    /// `reset_counter` steps by cause: a VIO re-initialisation, or a jump of our correction
    /// (frame change or beyond the thresholds) without one.
    pub reset_steps_vio: u64,
    pub reset_steps_correction: u64,
    pub kidnaps: u64,
    /// Samples not sent because the VIO had lost track (`mavlink.kidnap_output: stop`).
    pub poses_withheld: u64,
    /// Enqueue to settled (graph updated), per keyframe.
    pub keyframe_latency: LatencySummary,
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Stages(#[from] StageError),
    #[error("cannot start the VIO input thread: {0}")]
    Thread(std::io::Error),
}

/// Tracks what makes `reset_counter` step.
#[derive(Default)]
struct ResetTracker {
    session: Option<u32>,
    counter: u8,
    steps_vio: u64,
    steps_correction: u64,
}

impl ResetTracker {
    /// The counter for a sent sample of `session` whose correction did (`jump`) or did not
    /// make the pose jump.
    fn update(&mut self, session: u32, jump: bool) -> u8 {
        let new_session = self.session.is_some_and(|s| s != session);
        self.session = Some(session);
        if new_session {
            self.steps_vio += 1;
        } else if jump {
            self.steps_correction += 1;
        }
        if new_session || jump {
            self.counter = self.counter.wrapping_add(1);
        }
        self.counter
    }
}

/// Which world the VIO samples and keyframes belong to. A world started by a feature collapse
/// is blind; the VIO's re-initialisation that follows is adopted into it rather than starting
/// yet another world, as long as it has no keyframes.
#[derive(Default)]
struct WorldTracker {
    current: Option<WorldId>,
    blind: bool,
    has_keyframes: bool,
}

impl WorldTracker {
    /// Applies a new-world signal; returns the world to announce when one starts.
    fn start(&mut self, cause: NewWorldCause) -> Option<WorldId> {
        if matches!(cause, NewWorldCause::SessionChange { .. }) && self.blind && !self.has_keyframes
        {
            self.blind = false;
            return None;
        }
        let next = WorldId(self.current.map_or(0, |w| w.0 + 1));
        self.current = Some(next);
        self.blind = matches!(cause, NewWorldCause::FeatureCollapse { .. });
        self.has_keyframes = false;
        Some(next)
    }
}

/// Builds the pose to send from a validated VIO sample, `T_ref←world` of its world and the
/// counter.
pub fn corrected_pose(
    s: &VioSample,
    ref_T_world: &Isometry3<f64>,
    received: Instant,
    reset_counter: u8,
) -> PoseOut {
    let t_ref_body = ref_T_world * world_T_body(s);
    let v = Vector3::from(s.velocity_world_mps);
    PoseOut {
        received,
        vio_t_ns: s.timestamp_ns as i64,
        seq: 0,
        position_enu_m: t_ref_body.translation.vector,
        attitude_enu_flu: t_ref_body.rotation,
        velocity_enu_mps: ref_T_world.rotation * v,
        covariance_diag: s.pose_covariance_diag,
        reset_counter,
        quality_percent: 100,
    }
}

fn pose_from_parts(p: [f64; 3], q: [f64; 4]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2])),
    )
}

/// `T_world←body` of a VIO sample.
fn world_T_body(s: &VioSample) -> Isometry3<f64> {
    pose_from_parts(s.position_world_m, s.orientation_world_body_xyzw)
}

/// How long the input thread sleeps when no message is waiting. Bounded latency (well under the
/// 2 ms goal) at a few percent of a core.
const IDLE_POLL: Duration = Duration::from_micros(200);

/// How often the input thread removes the resources of dead iceoryx2 nodes.
const DEAD_NODE_CLEANUP: Duration = Duration::from_secs(2);

/// How often the input thread logs the pipeline's figures.
const STATUS_LOG_PERIOD: Duration = Duration::from_secs(10);

/// Everything the daemon needs to start.
pub struct DaemonConfig {
    pub params: Params,
    pub params_file: Option<PathBuf>,
    /// The descriptor model and stereo calibration of the image stages; `None` runs the VIO
    /// path alone (keyframes are validated and counted, no loops are closed).
    pub image_stages: Option<(Descriptor, StereoCalibration)>,
}

/// CPU and memory of the whole process over the run.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct ProcessStats {
    pub wall_s: f64,
    pub cpu_s: f64,
    /// `cpu_s / wall_s`: cores kept busy on average.
    pub cpu_cores: f64,
    pub peak_rss_mb: f64,
}

/// Summary of a daemon run, printed on shutdown.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct RunSummary {
    pub input: InputStats,
    pub link: LinkStats,
    /// `None` when the image stages were off.
    pub stages: Option<StageStats>,
    pub process: ProcessStats,
}

/// What a daemon run leaves behind.
pub struct RunOutcome {
    pub summary: RunSummary,
    /// Every keyframe of the pose graph after its last update (empty without image stages).
    pub trajectory: Vec<CorrectedKeyframe>,
}

/// Runs the daemon until `shutdown` becomes true.
pub async fn run_daemon(
    config: DaemonConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<RunOutcome, PipelineError> {
    let started = Instant::now();
    let cpu_at_start = metrics::process_cpu_seconds().unwrap_or(0.0);
    let params = config.params;
    let (params_tx, params_rx) = watch::channel(params.clone());
    let (pose_tx, pose_rx) = watch::channel::<Option<PoseOut>>(None);
    let (state_tx, state_rx) = watch::channel(LinkState::Standby);
    let (event_tx, event_rx) = mpsc::channel::<Event>(64);
    let link_progress = Arc::new(LinkProgress::default());
    let link_shutdown = shutdown.clone();

    let stages = match config.image_stages {
        Some((descriptor, calibration)) => Some(ImageStages::start(
            params_rx.clone(),
            descriptor,
            &calibration,
            event_tx.clone(),
        )?),
        None => {
            tracing::warn!(
                "camera.calibration is empty: keyframes are validated and counted, but no loops are closed"
            );
            None
        }
    };

    // The input thread must have its services before we report started.
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let input = {
        let ends = InputEnds {
            params: params_rx.clone(),
            pose_tx,
            link_progress: link_progress.clone(),
            state_tx,
            event_tx,
            stop: stop.clone(),
        };
        std::thread::Builder::new()
            .name("vio-input".to_string())
            .spawn(move || input_thread(ends, stages, ready_tx))
            .map_err(PipelineError::Thread)?
    };
    match ready_rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e.into()),
        Err(_) => {
            return Err(PipelineError::Thread(std::io::Error::other(
                "input thread ended during start-up",
            )));
        }
    }
    tracing::info!(
        vio = %params.ipc.vio_service,
        keyframes = %params.ipc.keyframe_service,
        mavlink = %params.mavlink.connection,
        "relocd running"
    );

    let link = tokio::spawn(fc_link::run(
        LinkConfig {
            connection: params.mavlink.connection.clone(),
            system_id: params.mavlink.system_id,
            component_id: params.mavlink.component_id,
            params_file: config.params_file,
        },
        LinkInputs {
            pose: pose_rx,
            state: state_rx,
            events: event_rx,
            progress: link_progress,
            params: params_tx,
            shutdown: link_shutdown,
        },
    ));
    let _ = shutdown.wait_for(|s| *s).await;
    stop.store(true, Ordering::Relaxed);
    // A stage that panicked loses only its counters; say so rather than report zeros silently.
    let link_stats = link.await.unwrap_or_else(|e| {
        tracing::error!(error = %e, "MAVLink link task failed; its counters are lost");
        LinkStats::default()
    });
    let (input_stats, outcome) = tokio::task::spawn_blocking(move || input.join())
        .await
        .ok()
        .and_then(Result::ok)
        .unwrap_or_else(|| {
            tracing::error!("VIO input thread failed; its counters are lost");
            (InputStats::default(), None)
        });
    let wall_s = started.elapsed().as_secs_f64();
    let cpu_s = metrics::process_cpu_seconds().unwrap_or(0.0) - cpu_at_start;
    let process = ProcessStats {
        wall_s,
        cpu_s,
        cpu_cores: if wall_s > 0.0 { cpu_s / wall_s } else { 0.0 },
        peak_rss_mb: metrics::peak_rss_mb().unwrap_or(0.0),
    };
    let (stages, trajectory) = match outcome {
        Some(o) => (Some(o.stats), o.trajectory),
        None => (None, Vec::new()),
    };
    Ok(RunOutcome {
        summary: RunSummary {
            input: input_stats,
            link: link_stats,
            stages,
            process,
        },
        trajectory,
    })
}

/// The channels the input thread feeds.
struct InputEnds {
    params: watch::Receiver<Params>,
    pose_tx: watch::Sender<Option<PoseOut>>,
    link_progress: Arc<LinkProgress>,
    state_tx: watch::Sender<LinkState>,
    event_tx: mpsc::Sender<Event>,
    stop: Arc<AtomicBool>,
}

type Service = iceoryx2::service::ipc::Service;
type Subscriber<P, H> = iceoryx2::port::subscriber::Subscriber<Service, P, H>;
type Publisher<P> = iceoryx2::port::publisher::Publisher<Service, P, ()>;

/// The input thread's iceoryx2 ports.
struct Ports {
    node: iceoryx2::node::Node<Service>,
    vio: Subscriber<VioSample, ()>,
    keyframes: Subscriber<[u8], KeyframeHeader>,
    progress: Publisher<Progress>,
}

fn open_ports(params: &Params) -> Result<Ports, IpcError> {
    let names = &params.ipc;
    let port_err = |what: &'static str, service: &str| {
        let service = service.to_string();
        move |e: String| IpcError::Port {
            what,
            service: service.clone(),
            message: e,
        }
    };
    let node = ipc::node()?;
    let vio = ipc::vio_service(&node, &names.vio_service)?
        .subscriber_builder()
        .create()
        .map_err(|e| port_err("subscriber creation", &names.vio_service)(format!("{e:?}")))?;
    let keyframes = ipc::keyframe_service(&node, &names.keyframe_service)?
        .subscriber_builder()
        .create()
        .map_err(|e| port_err("subscriber creation", &names.keyframe_service)(format!("{e:?}")))?;
    let progress_name = names.progress_service_name();
    let progress = ipc::progress_service(&node, &progress_name)?
        .publisher_builder()
        .create()
        .map_err(|e| port_err("publisher creation", &progress_name)(format!("{e:?}")))?;
    Ok(Ports {
        node,
        vio,
        keyframes,
        progress,
    })
}

/// State of the input thread between messages.
struct InputState {
    stats: InputStats,
    validator: Validator,
    resets: ResetTracker,
    detector: KidnapDetector,
    worlds: WorldTracker,
    corrector: PoseCorrector,
    session: Option<u32>,
    /// `seq` of the last pose handed to the link, and the number of the last sample received.
    last_put: u64,
    keyframe_latency: LatencyHistogram,
    /// The last value published (`None`: nothing yet, so the first loop announces the daemon).
    progress: Option<Progress>,
}

fn input_thread(
    ends: InputEnds,
    stages: Option<ImageStages>,
    ready: std::sync::mpsc::Sender<Result<(), IpcError>>,
) -> (InputStats, Option<StageOutcome>) {
    let ports = match open_ports(&ends.params.borrow()) {
        Ok(p) => {
            let _ = ready.send(Ok(()));
            p
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return (InputStats::default(), stages.map(ImageStages::finish));
        }
    };
    // Without image stages every world keeps its own, uncorrected frame.
    let (_identity_tx, identity_rx) = watch::channel(Arc::new(Corrections::default()));
    let corrections = stages
        .as_ref()
        .map_or(identity_rx, |s| s.corrections.clone());
    let mut st = {
        let p = ends.params.borrow();
        InputState {
            stats: InputStats::default(),
            validator: Validator::default(),
            resets: ResetTracker::default(),
            detector: KidnapDetector::new(&p.vio),
            worlds: WorldTracker::default(),
            corrector: PoseCorrector::new(&p.pose_graph),
            session: None,
            last_put: 0,
            keyframe_latency: LatencyHistogram::default(),
            progress: None,
        }
    };
    let mut last_cleanup = Instant::now();
    let mut last_status = Instant::now();
    while !ends.stop.load(Ordering::Relaxed) {
        if last_cleanup.elapsed() >= DEAD_NODE_CLEANUP {
            // A publisher that crashed leaves its port behind; removing it lets its restarted
            // self (or a C++ publisher that does no cleanup of its own) connect again.
            last_cleanup = Instant::now();
            let report = ports.node.try_cleanup_dead_nodes();
            if report.cleanups > 0 {
                tracing::info!(
                    cleaned = report.cleanups,
                    "iceoryx2: removed dead publisher nodes"
                );
            }
        }
        let mut idle = true;
        loop {
            let sample = match ports.vio.receive() {
                Ok(Some(s)) => *s.payload(),
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "VIO receive failed");
                    break;
                }
            };
            idle = false;
            on_vio_sample(&mut st, &ends, &stages, &corrections, sample);
        }
        loop {
            match ports.keyframes.receive() {
                Ok(Some(kf)) => {
                    idle = false;
                    on_keyframe(&mut st, &ends, &stages, kf.user_header(), kf.payload());
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "keyframe receive failed");
                    break;
                }
            }
        }
        if let Some(stages) = &stages {
            let inputs = corrections.borrow().inputs;
            for c in settled(&stages.completions, inputs) {
                settle(&mut st, &c);
            }
        }
        publish_progress(&mut st, &ends, &ports.progress);
        if last_status.elapsed() >= STATUS_LOG_PERIOD {
            last_status = Instant::now();
            let latency = st.keyframe_latency.summary();
            tracing::info!(
                vio_accepted = st.stats.vio_accepted,
                keyframes_accepted = st.stats.keyframes_accepted,
                keyframes_handled = st.stats.keyframes_handled,
                queue_depth = stages.as_ref().map_or(0, |s| s.queue.depth()),
                keyframe_p50_ms = latency.p50_ms,
                keyframe_p99_ms = latency.p99_ms,
                "pipeline status"
            );
        }
        if idle {
            std::thread::sleep(IDLE_POLL);
        }
    }
    let outcome = stages.map(ImageStages::finish);
    let mut stats = st.stats;
    stats.dropped = st
        .validator
        .dropped
        .iter()
        .map(|(k, v)| (k.to_string(), *v))
        .collect();
    stats.reset_counter = st.resets.counter;
    stats.reset_steps_vio = st.resets.steps_vio;
    stats.reset_steps_correction = st.resets.steps_correction;
    stats.keyframe_latency = st.keyframe_latency.summary();
    (stats, outcome)
}

fn settle(st: &mut InputState, c: &Completion) {
    st.stats.keyframes_handled += 1;
    st.keyframe_latency.record(c.enqueued.elapsed());
}

/// Publishes how far the daemon got, when that changed.
fn publish_progress(st: &mut InputState, ends: &InputEnds, publisher: &Publisher<Progress>) {
    // A sample is handled once the link took it or a later one (the watch keeps the newest).
    let taken = ends.link_progress.taken.load(Ordering::Acquire);
    let vio_handled = if taken >= st.last_put {
        st.stats.vio_received
    } else {
        st.last_put - 1
    };
    let now = Progress {
        vio_handled,
        keyframes_handled: st.stats.keyframes_handled,
        poses_sent: ends.link_progress.sent.load(Ordering::Acquire),
    };
    if st.progress == Some(now) {
        return;
    }
    match publisher.send_copy(now) {
        Ok(_) => st.progress = Some(now),
        Err(e) => tracing::debug!(error = ?e, "progress not published"),
    }
}

fn world_event(text: String, severity: MavSeverity, ends: &InputEnds) {
    tracing::warn!(%text, "world change");
    let _ = ends.event_tx.try_send(Event { severity, text });
}

fn on_vio_sample(
    st: &mut InputState,
    ends: &InputEnds,
    stages: &Option<ImageStages>,
    corrections: &watch::Receiver<Arc<Corrections>>,
    sample: VioSample,
) {
    let received = Instant::now();
    st.stats.vio_received += 1;
    let max_speed = ends.params.borrow().vio.max_speed_mps;
    let Ok(sample) = st.validator.vio(&sample, max_speed) else {
        return;
    };
    st.stats.vio_accepted += 1;
    if st.session != Some(sample.session_id) {
        st.session = Some(sample.session_id);
        st.stats.vio_sessions += 1;
    }
    let t_ns = sample.timestamp_ns as i64;
    let mut new_world = None;
    if st.worlds.current.is_none() {
        new_world = st
            .worlds
            .start(NewWorldCause::Start)
            .map(|w| (w, NewWorldCause::Start));
    }
    match st
        .detector
        .update(t_ns, u64::from(sample.session_id), sample.tracked_features)
    {
        Ok(Some(KidnapSignal::NewWorld { cause, .. })) => {
            let (severity, text) = match cause {
                NewWorldCause::FeatureCollapse {
                    features,
                    below_for_s,
                } => {
                    st.stats.kidnaps += 1;
                    (
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        format!(
                            "relocd: kidnap detected ({features} features for {below_for_s:.1} s)"
                        ),
                    )
                }
                NewWorldCause::SessionChange { to, .. } => (
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("relocd: VIO re-initialised (session {to})"),
                ),
                NewWorldCause::Start => (
                    MavSeverity::MAV_SEVERITY_INFO,
                    "relocd: first world".to_string(),
                ),
            };
            world_event(text, severity, ends);
            if let Some(w) = st.worlds.start(cause) {
                new_world = Some((w, cause));
            }
        }
        Ok(Some(KidnapSignal::Recovered { .. })) => {
            let _ = ends.event_tx.try_send(Event {
                severity: MavSeverity::MAV_SEVERITY_NOTICE,
                text: "relocd: VIO tracking again".to_string(),
            });
        }
        Ok(None) => {}
        // The validator already dropped samples that go back in time.
        Err(e) => tracing::debug!(error = %e, "kidnap detector"),
    }
    if let Some((world, cause)) = new_world {
        st.stats.worlds_started += 1;
        if let Some(stages) = stages {
            stages
                .queue
                .push(StageItem::NewWorld { world, t_ns, cause });
        }
    }
    let tracking = st.detector.state();
    let link_state = match tracking {
        TrackingState::Tracking => LinkState::Active,
        TrackingState::Kidnapped => LinkState::Critical,
    };
    ends.state_tx.send_if_modified(|s| {
        let changed = *s != link_state;
        *s = link_state;
        changed
    });
    let policy = ends.params.borrow().mavlink.kidnap_output;
    let decision = output_decision(tracking, policy);
    if decision == OutputDecision::Withhold {
        st.stats.poses_withheld += 1;
        return;
    }
    let world = st.worlds.current.unwrap_or(WorldId(0));
    let corrections = corrections.borrow().clone();
    let vio_pose = world_T_body(&sample);
    let corrected = st.corrector.correct(&corrections, world, &vio_pose);
    let counter = st.resets.update(sample.session_id, corrected.reset);
    let ref_T_world = corrected.ref_T_body * vio_pose.inverse();
    let mut pose = corrected_pose(&sample, &ref_T_world, received, counter);
    pose.seq = st.stats.vio_received;
    if decision == OutputDecision::SendDegraded {
        pose.quality_percent = 1;
    }
    st.last_put = pose.seq;
    ends.pose_tx.send_replace(Some(pose));
}

fn on_keyframe(
    st: &mut InputState,
    ends: &InputEnds,
    stages: &Option<ImageStages>,
    header: &KeyframeHeader,
    payload: &[u8],
) {
    st.stats.keyframes_received += 1;
    if st.validator.keyframe(header, payload.len()).is_err() {
        return;
    }
    st.stats.keyframes_accepted += 1;
    let min_features = ends.params.borrow().vio.kidnap_min_feat;
    let usable = st.detector.state() == TrackingState::Tracking
        && header.tracked_features >= min_features
        && st.session == Some(header.session_id);
    let (Some(stages), true, Some(world)) = (stages, usable, st.worlds.current) else {
        if !usable {
            st.stats.keyframes_skipped += 1;
        }
        st.stats.keyframes_handled += 1;
        return;
    };
    let (w, h, stride) = (
        header.width as usize,
        header.height as usize,
        header.stride_bytes as usize,
    );
    let unpad = |image: &[u8]| -> Vec<u8> {
        image
            .chunks_exact(stride)
            .flat_map(|row| &row[..w])
            .copied()
            .collect()
    };
    let (left, right) = payload.split_at(stride * h);
    let job = KeyframeJob {
        seq: st.stats.keyframes_accepted,
        t_ns: header.timestamp_ns as i64,
        world,
        vio_session: u64::from(header.session_id),
        world_T_body: pose_from_parts(
            header.position_world_m,
            normalised(header.orientation_world_body_xyzw),
        ),
        width: header.width,
        height: header.height,
        left: unpad(left),
        right: unpad(right),
        enqueued: Instant::now(),
    };
    st.worlds.has_keyframes = true;
    if let Some(dropped) = stages.queue.push(StageItem::Keyframe(job)) {
        tracing::debug!(
            keyframe = dropped,
            "image stages behind: oldest keyframe dropped"
        );
        st.stats.keyframes_handled += 1;
    }
}

fn normalised(q: [f64; 4]) -> [f64; 4] {
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    if n > 0.0 { q.map(|x| x / n) } else { q }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reset_counter_steps_on_session_change_and_jumps_only() {
        let mut r = ResetTracker::default();
        assert_eq!(r.update(1, false), 0);
        assert_eq!(r.update(1, false), 0);
        assert_eq!(r.update(2, false), 1, "VIO re-initialised");
        assert_eq!(r.update(2, false), 1);
        assert_eq!(r.update(2, true), 2, "correction jump");
        assert_eq!(r.update(2, false), 2);
        // A re-initialisation that also changes the correction's frame is one jump.
        assert_eq!(r.update(3, true), 3);
        assert_eq!((r.steps_vio, r.steps_correction), (2, 1));
    }

    #[test]
    fn correction_is_applied_before_the_body_pose() {
        let s = VioSample {
            timestamp_ns: 1,
            session_id: 1,
            tracked_features: 100,
            position_world_m: [1.0, 0.0, 0.0],
            orientation_world_body_xyzw: [0.0, 0.0, 0.0, 1.0],
            velocity_world_mps: [1.0, 0.0, 0.0],
            pose_covariance_diag: [f32::NAN; 6],
        };
        // The world is rotated 90° about z and shifted by (0, 0, 2) in the reference frame.
        let c = Isometry3::new(
            Vector3::new(0.0, 0.0, 2.0),
            Vector3::z() * std::f64::consts::FRAC_PI_2,
        );
        let p = corrected_pose(&s, &c, Instant::now(), 0);
        assert!((p.position_enu_m - Vector3::new(0.0, 1.0, 2.0)).norm() < 1e-12);
        assert!((p.velocity_enu_mps - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
    }
}

#[cfg(test)]
mod world_tests {
    use super::*;

    #[test]
    fn a_reinitialisation_after_a_collapse_stays_in_the_blind_world() {
        let mut w = WorldTracker::default();
        assert_eq!(w.start(NewWorldCause::Start), Some(WorldId(0)));
        w.has_keyframes = true;
        let collapse = NewWorldCause::FeatureCollapse {
            features: 0,
            below_for_s: 0.5,
        };
        let reinit = NewWorldCause::SessionChange { from: 1, to: 2 };
        assert_eq!(w.start(collapse), Some(WorldId(1)));
        assert_eq!(w.start(reinit), None, "adopted by the blind world");
        w.has_keyframes = true;
        // A re-initialisation with no collapse before it is a world of its own.
        assert_eq!(w.start(reinit), Some(WorldId(2)));
    }
}
