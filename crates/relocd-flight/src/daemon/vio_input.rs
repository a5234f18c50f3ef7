//! The `vio-input` thread: it polls the iceoryx2 subscribers, validates each VIO sample and
//! keyframe, runs kidnap detection, corrects and hands poses to the link, queues keyframes for
//! the image stages and publishes the daemon's progress.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavSeverity;
use tokio::sync::watch;

use super::InputStats;
use super::image_stages::{ImageStages, StageOutcome};
use super::kidnap::{KidnapDetector, KidnapSignal, TrackingState, WorldTracker};
use super::metrics::LatencyHistogram;
use super::output::{
    OutputDecision, PoseCorrector, ResetTracker, corrected_pose, output_decision, world_from_body,
};
use super::queue::Completion;
use super::queue::{KeyframeJob, StageItem};
use crate::fc_link::{EventKind, EventSender, LinkProgress, LinkState, PoseOut};
use crate::pose_graph::Corrections;
use crate::pose_graph::worlds::{NewWorldCause, WorldId};
use crate::record::{Item, Recorder};
use relocd_core::ipc::{self, IpcError, KeyframeHeader, Progress, Validator, VioSample};
use relocd_core::params::Params;
use relocd_core::util::pose::pose_from_parts;

/// How long the input thread waits for a message before it looks again while a publisher that
/// does not wake it (`ipc::Waker`) is connected: such a publisher's samples are read at most
/// this late, at a few percent of a core (5000 looks a second).
const IDLE_POLL: Duration = Duration::from_micros(200);
/// When every publisher wakes it, the thread still looks this often while keyframes are in the
/// image stages, whose completions it settles and publishes as progress (which the SITL
/// replay's lockstep waits on; nothing else needs them sooner).
const IN_FLIGHT_POLL: Duration = Duration::from_millis(1);
/// When every publisher wakes it and nothing is in flight, it looks this often anyway: for a
/// publisher that connects without a waker, dead-node cleanup, the status log and a stop.
const WOKEN_IDLE_POLL: Duration = Duration::from_millis(10);

/// How often the input thread removes the resources of dead iceoryx2 nodes.
const DEAD_NODE_CLEANUP: Duration = Duration::from_secs(2);

/// How often the input thread logs the pipeline's figures.
const STATUS_LOG_PERIOD: Duration = Duration::from_secs(10);

/// The channels the input thread feeds.
pub(super) struct InputEnds {
    pub(super) params: watch::Receiver<Params>,
    pub(super) pose_tx: watch::Sender<Option<PoseOut>>,
    pub(super) link_progress: Arc<LinkProgress>,
    pub(super) state_tx: watch::Sender<LinkState>,
    pub(super) event_tx: EventSender,
    pub(super) stop: Arc<AtomicBool>,
    /// Where `reset_counter` is kept between daemons (`None`: each run starts at 0).
    pub(super) reset_counter_file: Option<std::path::PathBuf>,
    /// One more per loop: the watchdog's sign that this thread is not stuck.
    pub(super) beats: Arc<std::sync::atomic::AtomicU64>,
    /// Input as received and the poses handed to the link are recorded here (when on).
    pub(super) recorder: Recorder,
}

type Service = iceoryx2::service::ipc::Service;
type Subscriber<P, H> = iceoryx2::port::subscriber::Subscriber<Service, P, H>;
type Publisher<P> = iceoryx2::port::publisher::Publisher<Service, P, ()>;

type Listener = iceoryx2::port::listener::Listener<Service>;
type PubSub<P, H> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Service, P, H>;
type Event = iceoryx2::service::port_factory::event::PortFactory<Service>;

/// The input thread's iceoryx2 ports.
struct Ports {
    node: iceoryx2::node::Node<Service>,
    vio_service: PubSub<VioSample, ()>,
    keyframe_service: PubSub<[u8], KeyframeHeader>,
    vio: Subscriber<VioSample, ()>,
    keyframes: Subscriber<[u8], KeyframeHeader>,
    /// Wake-ups from publishers that notify after sending (`ipc::wake_service`).
    vio_wake_service: Event,
    keyframe_wake_service: Event,
    vio_wake: Listener,
    keyframe_wake: Listener,
    progress: Publisher<Progress>,
}

impl Ports {
    /// Whether each service has a notifier for every publisher, so that waiting for wake-ups
    /// misses no sample. Counted on every wait, because publishers come and go.
    fn all_publishers_wake(&self) -> bool {
        use iceoryx2::service::port_factory::PortFactory;
        let vio = self.vio_service.dynamic_config().number_of_publishers();
        let kf = self
            .keyframe_service
            .dynamic_config()
            .number_of_publishers();
        vio <= self.vio_wake_service.dynamic_config().number_of_notifiers()
            && kf
                <= self
                    .keyframe_wake_service
                    .dynamic_config()
                    .number_of_notifiers()
    }
}

fn open_ports(params: &Params) -> Result<Ports, IpcError> {
    let names = &params.ipc;
    let node = ipc::node()?;
    let vio_service = ipc::vio_service(&node, &names.vio_service)?;
    let vio = vio_service
        .subscriber_builder()
        .create()
        .map_err(ipc::port_err("subscriber creation", &names.vio_service))?;
    let keyframe_service = ipc::keyframe_service(&node, &names.keyframe_service)?;
    let keyframes = keyframe_service
        .subscriber_builder()
        .create()
        .map_err(ipc::port_err(
            "subscriber creation",
            &names.keyframe_service,
        ))?;
    let listener = |name: &str| -> Result<(Event, Listener), IpcError> {
        let service = ipc::wake_service(&node, name)?;
        let listener = service
            .listener_builder()
            .create()
            .map_err(ipc::port_err("listener creation", name))?;
        Ok((service, listener))
    };
    let (vio_wake_service, vio_wake) = listener(&names.vio_service)?;
    let (keyframe_wake_service, keyframe_wake) = listener(&names.keyframe_service)?;
    let progress_name = names.progress_service_name();
    let progress = ipc::progress_service(&node, &progress_name)?
        .publisher_builder()
        .create()
        .map_err(ipc::port_err("publisher creation", &progress_name))?;
    Ok(Ports {
        node,
        vio_service,
        keyframe_service,
        vio,
        keyframes,
        vio_wake_service,
        keyframe_wake_service,
        vio_wake,
        keyframe_wake,
        progress,
    })
}

/// A VIO session as the stages see it: a clock restart within a publisher's session is a
/// re-initialisation like a new session id, so it gets a session of its own.
fn effective_session(session_id: u32, clock_restarts: u32) -> u64 {
    u64::from(clock_restarts) << 32 | u64::from(session_id)
}

/// State of the input thread between messages.
struct InputState {
    stats: InputStats,
    validator: Validator,
    resets: ResetTracker,
    detector: KidnapDetector,
    worlds: WorldTracker,
    corrector: PoseCorrector,
    /// The VIO session as the stages see it: the publisher's session id in the low 32 bits and
    /// the number of clock restarts within it above ([`effective_session`]).
    session: Option<u64>,
    clock_restarts: u32,
    /// The features collapsed and neither tracking nor a new session has come since: a
    /// re-initialisation now ends that kidnap rather than being one of its own.
    in_collapse: bool,
    /// `seq` of the last pose handed to the link, and the number of the last sample received.
    last_put: u64,
    keyframe_latency: LatencyHistogram,
    /// The last value published (`None`: nothing yet, so the first loop announces the daemon).
    progress: Option<Progress>,
}

pub(super) fn input_thread(
    ends: InputEnds,
    stages: Option<ImageStages>,
    ready: std::sync::mpsc::Sender<Result<(), IpcError>>,
) -> (InputStats, Option<StageOutcome>) {
    let opened = {
        let p = ends.params.borrow();
        relocd_core::util::process::set_pose_priority(p.ipc.pose_priority, "vio-input")
            .map_err(IpcError::from)
            .and_then(|()| open_ports(&p))
    };
    let ports = match opened {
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
        .map_or(identity_rx, ImageStages::corrections);
    let mut st = {
        let p = ends.params.borrow();
        InputState {
            stats: InputStats::default(),
            validator: Validator::default(),
            resets: ends
                .reset_counter_file
                .clone()
                .map_or_else(ResetTracker::default, ResetTracker::continued),
            detector: KidnapDetector::new(&p.vio),
            worlds: WorldTracker::starting_at(stages.as_ref().map_or(0, ImageStages::first_world)),
            corrector: PoseCorrector::new(&p.pose_graph),
            session: None,
            clock_restarts: 0,
            in_collapse: false,
            last_put: 0,
            keyframe_latency: LatencyHistogram::default(),
            progress: None,
        }
    };
    let set = wait_set();
    let mut waiting = match set.as_ref().map_err(Clone::clone).and_then(|set| {
        let guards = attach(set, &ports)?;
        Ok((set, guards))
    }) {
        Ok(w) => Some(w),
        Err(e) => {
            tracing::warn!(error = %e, "iceoryx2 wait set not available: polling every {IDLE_POLL:?}");
            None
        }
    };
    let mut last_cleanup = Instant::now();
    let mut last_status = Instant::now();
    while !ends.stop.load(Ordering::Relaxed) {
        ends.beats.fetch_add(1, Ordering::Relaxed);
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
            for c in stages.settled(inputs) {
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
                queue_depth = stages.as_ref().map_or(0, ImageStages::depth),
                keyframe_p50_ms = latency.p50_ms,
                keyframe_p99_ms = latency.p99_ms,
                "pipeline status"
            );
        }
        if idle {
            let in_flight = st.stats.keyframes_accepted > st.stats.keyframes_handled;
            let timeout = match (ports.all_publishers_wake(), in_flight) {
                (false, _) => IDLE_POLL,
                (true, true) => IN_FLIGHT_POLL,
                (true, false) => WOKEN_IDLE_POLL,
            };
            match &waiting {
                Some((set, guards)) => match wait_for_input(set, guards, &ports, timeout) {
                    Ok(true) => st.stats.wakeups += 1,
                    Ok(false) => {}
                    Err(e) => {
                        tracing::warn!(error = %e, "iceoryx2 wait failed: polling every {IDLE_POLL:?}");
                        waiting = None;
                    }
                },
                None => std::thread::sleep(IDLE_POLL),
            }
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

type WaitSet = iceoryx2::waitset::WaitSet<Service>;
type WaitGuard<'w, 'a> = iceoryx2::waitset::WaitSetGuard<'w, 'a, Service>;

/// A wait set for the publishers' wake-ups; the daemon handles SIGTERM itself (a clean stop
/// with a summary), so the set leaves signals alone.
fn wait_set() -> Result<WaitSet, String> {
    iceoryx2::waitset::WaitSetBuilder::new()
        .signal_handling_mode(iceoryx2::prelude::SignalHandlingMode::Disabled)
        .create::<Service>()
        .map_err(|e| format!("{e:?}"))
}

/// Both wake-up listeners attached to `set`.
fn attach<'w, 'a>(set: &'w WaitSet, ports: &'a Ports) -> Result<[WaitGuard<'w, 'a>; 2], String> {
    let attach = |l: &'a Listener| set.attach_notification(l).map_err(|e| format!("{e:?}"));
    Ok([attach(&ports.vio_wake)?, attach(&ports.keyframe_wake)?])
}

/// Returns once a publisher wakes the thread (`true`, its wake-ups consumed) or `timeout` has
/// passed (`false`).
fn wait_for_input(
    set: &WaitSet,
    guards: &[WaitGuard<'_, '_>; 2],
    ports: &Ports,
    timeout: Duration,
) -> Result<bool, String> {
    let mut woken = false;
    let mut failure = None;
    set.wait_and_process_once_with_timeout(
        |id| {
            for (guard, listener) in guards.iter().zip([&ports.vio_wake, &ports.keyframe_wake]) {
                if id.has_event_from(guard) {
                    woken = true;
                    if let Err(e) = listener.try_wait(|_| {}) {
                        failure = Some(format!("{e:?}"));
                    }
                }
            }
            iceoryx2::prelude::CallbackProgression::Continue
        },
        timeout,
    )
    .map_err(|e| format!("{e:?}"))?;
    failure.map_or(Ok(woken), Err)
}

/// The `w` × `h` pixels of an image whose rows are `stride` bytes apart (the validator checked
/// `stride >= w` and the length). Row by row, so that each row is one copy (a byte iterator
/// showed in the daemon's profile: docs/deployment.md).
fn unpadded(image: &[u8], stride: usize, w: usize, h: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(w * h);
    for row in image.chunks_exact(stride).take(h) {
        out.extend_from_slice(&row[..w]);
    }
    out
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

fn world_event(kind: EventKind, text: String, severity: MavSeverity, ends: &InputEnds) {
    tracing::warn!(%text, "world change");
    ends.event_tx.send(kind, severity, text);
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
    ends.recorder.record(Item::VioIn(sample));
    let (max_speed, restart_s) = {
        let p = ends.params.borrow();
        (p.vio.max_speed_mps, p.vio.clock_restart_s)
    };
    let Ok((sample, clock_restarted)) =
        st.validator
            .vio(&sample, max_speed, (restart_s * 1e9) as u64)
    else {
        return;
    };
    st.stats.vio_accepted += 1;
    if clock_restarted {
        st.clock_restarts += 1;
        st.stats.vio_clock_restarts += 1;
    }
    let session = effective_session(sample.session_id, st.clock_restarts);
    if st.session != Some(session) {
        st.session = Some(session);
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
    match st.detector.update(t_ns, session, sample.tracked_features) {
        Ok(Some(KidnapSignal::NewWorld { cause, .. })) => {
            let (severity, text) = match cause {
                NewWorldCause::FeatureCollapse {
                    features,
                    below_for_s,
                } => {
                    st.stats.kidnaps += 1;
                    st.stats.kidnaps_by_feature_collapse += 1;
                    st.in_collapse = true;
                    (
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        format!(
                            "relocd: kidnap detected ({features} features for {below_for_s:.1} s)"
                        ),
                    )
                }
                NewWorldCause::SessionChange { to, .. } if clock_restarted => (
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!(
                        "relocd: VIO clock restarted in session {}: re-initialised",
                        to as u32
                    ),
                ),
                NewWorldCause::SessionChange { to, .. } => (
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("relocd: VIO re-initialised (session {})", to as u32),
                ),
                NewWorldCause::Start | NewWorldCause::PriorMap | NewWorldCause::FleetFrame => (
                    MavSeverity::MAV_SEVERITY_INFO,
                    "relocd: first world".to_string(),
                ),
            };
            let kind = match cause {
                NewWorldCause::FeatureCollapse { .. } => EventKind::Kidnap,
                _ => EventKind::VioSession,
            };
            if let NewWorldCause::SessionChange { .. } = cause {
                // A VIO that restarts while still tracking lost the vehicle's place as surely
                // as one whose features collapsed (the ROS 2 bridge reports a kidnap this way).
                if !std::mem::take(&mut st.in_collapse) {
                    st.stats.kidnaps += 1;
                    st.stats.kidnaps_by_vio_restart += 1;
                }
            }
            world_event(kind, text, severity, ends);
            if let Some(w) = st.worlds.start(cause) {
                new_world = Some((w, cause));
            }
        }
        Ok(Some(KidnapSignal::Recovered { .. })) => {
            st.in_collapse = false;
            ends.event_tx.send(
                EventKind::Kidnap,
                MavSeverity::MAV_SEVERITY_NOTICE,
                "relocd: VIO tracking again".to_string(),
            );
        }
        Ok(None) => {}
        // The validator already dropped samples that go back in time.
        Err(e) => tracing::debug!(error = %e, "kidnap detector"),
    }
    if let Some((world, cause)) = new_world {
        st.stats.worlds_started += 1;
        if let Some(stages) = stages {
            stages.push(StageItem::NewWorld { world, t_ns, cause });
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
    let vio_pose = world_from_body(&sample);
    let corrected = st.corrector.correct(&corrections, world, &vio_pose);
    let counter = st.resets.update(session, corrected.reset);
    let ref_from_world = corrected.ref_from_body * vio_pose.inverse();
    let mut pose = corrected_pose(&sample, &ref_from_world, received, counter);
    if ends.recorder.is_on() {
        let q = pose.attitude_enu_flu.coords;
        ends.recorder.record(Item::Pose {
            t_ns,
            reference_world: corrections.get(world).map_or(world.0, |c| c.reference.0),
            position_m: pose.position_enu_m.into(),
            orientation_xyzw: [q.x, q.y, q.z, q.w],
        });
    }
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
    let valid = st.validator.keyframe(header, payload.len()).is_ok();
    ends.recorder.keyframe(header, payload, valid);
    if !valid {
        // Dropped at the boundary, and so handled: a lockstep publisher waits for this count.
        st.stats.keyframes_handled += 1;
        return;
    }
    st.stats.keyframes_accepted += 1;
    let min_features = ends.params.borrow().vio.kidnap_min_feat;
    let usable = st.detector.state() == TrackingState::Tracking
        && header.tracked_features >= min_features
        && st.session == Some(effective_session(header.session_id, st.clock_restarts));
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
    let unpad = |image: &[u8]| unpadded(image, stride, w, h);
    let (left, right) = payload.split_at(stride * h);
    let job = KeyframeJob {
        seq: st.stats.keyframes_accepted,
        t_ns: header.timestamp_ns as i64,
        world,
        vio_session: effective_session(header.session_id, st.clock_restarts),
        world_from_body: pose_from_parts(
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
    if let Some(dropped) = stages.push(StageItem::Keyframe(job)) {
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
    use super::unpadded;

    #[test]
    fn unpadding_keeps_each_row_and_drops_its_padding() {
        // 3 × 2 pixels in rows of 5 bytes; the padding is 0xEE.
        let padded = [1, 2, 3, 0xEE, 0xEE, 4, 5, 6, 0xEE, 0xEE];
        assert_eq!(unpadded(&padded, 5, 3, 2), vec![1, 2, 3, 4, 5, 6]);
        assert_eq!(
            unpadded(&padded[..6], 3, 3, 2),
            vec![1, 2, 3, 0xEE, 0xEE, 4]
        );
    }
}
