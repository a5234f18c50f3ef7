//! The flight-controller link: one tokio task owns the MAVLink connection and sends the
//! corrected pose, heartbeats and events, answers the parameter protocol and TIMESYNC. A link that drops (TCP peer gone, serial device
//! unplugged) is re-opened with back-off while the rest of the daemon keeps running. Every
//! received frame passes the link's policy first: protocol version, signature, then who sent
//! it (`docs/security.md`).
//!
//! | file | part |
//! |---|---|
//! | `mod.rs` | the link task, sender policy, heartbeat health, the overrides writer |
//! | `event_limit.rs` | the per-kind rate limit of `STATUSTEXT` events |
//! | `timesync.rs` | relocd's clock on the link, TIMESYNC answers and the autopilot-offset estimate |
//! | `transport.rs` | the UDP/TCP/serial transports |
//!
//! Framing, signing, the parameter protocol's messages and the NED/FRD frames are in
//! [`relocd_core::fc_protocol`], so that the fuzz targets reach them without the daemon.

pub mod event_limit;
pub mod timesync;
pub mod transport;

use relocd_core::fc_protocol::{frames, params_protocol, signing, wire};

use std::net::IpAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use nalgebra::{UnitQuaternion, Vector3};
use tokio::sync::{mpsc, watch};

use crate::record::{Item, Recorder};
pub use event_limit::EventKind;
use event_limit::EventLimit;
use relocd_core::params::overrides::{self, Overrides};
use relocd_core::params::{Params, PoseMessage};
use signing::Signer;
use timesync::{LinkClock, TimeSync};

/// A corrected pose ready to send, still in the VIO convention (ENU world, FLU body); the link
/// converts it to NED/FRD.
#[derive(Clone, Debug)]
pub struct PoseOut {
    /// When the VIO sample arrived, on this process's monotonic clock: `time_usec` is this
    /// moment on the clock relocd answers TIMESYNC with ([`timesync::LinkClock`]). The VIO's
    /// own clock is not known to be that one (docs/ipc.md), so its capture time cannot be used;
    /// `EKF2_EV_DELAY` / `VISO_DELAY_MS` cover the VIO's latency before this.
    pub received: Instant,
    /// The VIO sample's own time (ns, VIO clock): the rate cap counts in it, so a replay
    /// faster than real time is thinned exactly as the live stream would be.
    pub vio_t_ns: i64,
    /// Number of the VIO sample this came from (counted from 1 by the input stage); the link
    /// stores the newest one it took in [`LinkProgress::taken`].
    pub seq: u64,
    pub position_enu_m: Vector3<f64>,
    pub attitude_enu_flu: UnitQuaternion<f64>,
    pub velocity_enu_mps: Vector3<f64>,
    /// x, y, z (m²), roll, pitch, yaw (rad²) in ENU/FLU; NaN first element: unknown.
    pub covariance_diag: [f32; 6],
    /// Steps exactly when the sent pose jumps for a reason of ours (see `pipeline` docs).
    pub reset_counter: u8,
    /// ODOMETRY quality in percent: 1 worst .. 100 best, 0 unknown, -1 failed.
    pub quality_percent: i8,
}

/// What the heartbeat reports as our system status.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinkState {
    /// Started, no valid VIO input yet.
    Standby,
    /// Sending poses we stand behind.
    Active,
    /// Kidnapped or otherwise unable to stand behind a pose.
    Critical,
}

/// An event for the pilot, sent as `STATUSTEXT` within its kind's rate limit.
#[derive(Clone, Debug)]
pub struct Event {
    pub kind: EventKind,
    pub severity: apm::MavSeverity,
    pub text: String,
}

/// The sending end of the `STATUSTEXT` queue, one clone per stage. Sending never waits (the VIO
/// path must not stall on the link): an event that finds the queue full or closed is dropped,
/// logged and counted in [`LinkStats::events_dropped`].
#[derive(Clone, Debug)]
pub struct EventSender {
    tx: mpsc::Sender<Event>,
    dropped: Arc<AtomicU64>,
    /// Every event is also recorded here, queued for the link or not.
    recorder: Recorder,
}

impl EventSender {
    /// This sender, recording each event it sends into `recorder` too.
    pub fn recording(self, recorder: Recorder) -> EventSender {
        EventSender { recorder, ..self }
    }

    pub fn send(&self, kind: EventKind, severity: apm::MavSeverity, text: String) {
        if self.recorder.is_on() {
            self.recorder.record(Item::Log {
                level: crate::record::log_level(severity as u8),
                text: text.clone(),
            });
        }
        if let Err(e) = self.tx.try_send(Event {
            kind,
            severity,
            text,
        }) {
            let dropped = self.dropped.fetch_add(1, Ordering::Relaxed) + 1;
            let (mpsc::error::TrySendError::Full(event) | mpsc::error::TrySendError::Closed(event)) =
                e;
            tracing::warn!(text = %event.text, dropped, "STATUSTEXT event dropped: the link's queue is full or closed");
        }
    }
}

/// The receiving end of the `STATUSTEXT` queue, with the count of what its senders dropped.
#[derive(Debug)]
pub struct EventQueue {
    rx: mpsc::Receiver<Event>,
    dropped: Arc<AtomicU64>,
}

/// A `STATUSTEXT` queue holding up to `capacity` events.
pub fn event_queue(capacity: usize) -> (EventSender, EventQueue) {
    let (tx, rx) = mpsc::channel(capacity.max(1));
    let dropped = Arc::new(AtomicU64::new(0));
    (
        EventSender {
            tx,
            dropped: dropped.clone(),
            recorder: Recorder::default(),
        },
        EventQueue { rx, dropped },
    )
}

/// Counters of the link, for logs and the shutdown summary.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct LinkStats {
    pub poses_sent: u64,
    pub heartbeats_sent: u64,
    pub statustexts_sent: u64,
    /// Events held back by their kind's rate limit (`fc_link/event_limit.rs`) and never sent
    /// as themselves; the newest of each run went out with the count.
    pub statustexts_held: u64,
    /// Events that found the `STATUSTEXT` queue full or closed ([`EventSender`]).
    pub events_dropped: u64,
    pub send_errors: u64,
    pub connects: u64,
    pub params_set: u64,
    pub params_rejected: u64,
    /// PARAM_SET and TIMESYNC replies ignored because of who sent them or how they were
    /// addressed (a foreign system or component, a broadcast PARAM_SET).
    pub foreign_ignored: u64,
    /// TIMESYNC replies ignored for their content (a clock at or below zero, a jump not yet
    /// confirmed by consistent samples).
    pub timesync_rejected: u64,
    pub timesync_offset_ns: Option<i64>,
    /// Received bytes that began no valid frame (noise, a cut-off frame, a bad CRC).
    pub bytes_skipped: u64,
    /// MAVLink 1 frames dropped (`mavlink.accept_mavlink1: false`, or signing on).
    pub mavlink1_rejected: u64,
    /// With signing on: frames without a signature (beyond what the unsigned policy takes),
    /// with a wrong one, with a replayed timestamp, or opening a stream with an old one.
    pub unsigned_rejected: u64,
    pub bad_signature: u64,
    pub replayed: u64,
    pub old_timestamp: u64,
    /// Signed frames stamped beyond `mavlink.signing_max_ahead_s` ahead of relocd's clock.
    pub future_timestamp: u64,
    /// Ground-station changes written to the overrides file, and failed writes.
    pub overrides_saved: u64,
    pub overrides_save_errors: u64,
    /// Times the heartbeat left ACTIVE because no pose had come from the VIO for
    /// `mavlink.vio_timeout_s`.
    pub vio_stalls: u64,
}

/// What the link has done with the poses, for the daemon's progress service: `seq` of the
/// newest pose it took (sent, or skipped by the rate cap) and how many it sent, each updated
/// after the send.
#[derive(Debug, Default)]
pub struct LinkProgress {
    pub taken: AtomicU64,
    pub sent: AtomicU64,
}

/// MAVLink 2 signing of the link.
#[derive(Clone, Debug)]
pub struct SigningConfig {
    pub key: signing::SecretKey,
    pub link_id: u8,
    pub unsigned: signing::UnsignedPolicy,
    /// `mavlink.signing_max_ahead_s`, in signing ticks.
    pub max_ahead: u64,
}

/// How the link is set up; fixed for the life of the task.
#[derive(Clone, Debug)]
pub struct LinkConfig {
    pub connection: String,
    /// Local address of `udpout`/`udpbcast`; `None`: the interface that reaches the
    /// destination.
    pub bind: Option<IpAddr>,
    pub system_id: u8,
    pub component_id: u8,
    /// The autopilot is (system_id, autopilot_component_id): its TIMESYNC replies are the only
    /// ones used.
    pub autopilot_component_id: u8,
    /// With the autopilot, the only senders whose PARAM_SET is applied.
    pub gcs_system_ids: Vec<u8>,
    pub accept_mavlink1: bool,
    pub signing: Option<SigningConfig>,
    /// Where the daemon keeps its state: the overrides file of ground-station changes and the
    /// signing timestamp. `None` keeps both in memory only.
    pub state_dir: Option<PathBuf>,
    /// Ground-station changes already in force (loaded from the overrides file at start).
    pub overrides: Overrides,
    /// Every frame sent is also recorded here (off unless the daemon records the flight).
    pub recorder: Recorder,
}

#[derive(Debug, thiserror::Error)]
pub enum LinkSetupError {
    #[error("mavlink.gcs_system_ids: {0}")]
    GcsIds(String),
    #[error("mavlink.bind_address: {0:?} is not an IP address")]
    BindAddress(String),
    #[error("mavlink.signing_key_file: {0}")]
    Key(#[from] signing::KeyError),
}

impl LinkConfig {
    /// The link of `p` (the `mavlink` parameters): sender ids and bind address parsed, the
    /// signing key read and checked, so that a bad setting fails start-up with its key named.
    pub fn from_params(
        p: &relocd_core::params::MavlinkParams,
        state_dir: Option<PathBuf>,
        overrides: Overrides,
    ) -> Result<LinkConfig, LinkSetupError> {
        let gcs_system_ids = relocd_core::params::parse_system_ids(&p.gcs_system_ids)
            .map_err(LinkSetupError::GcsIds)?;
        let bind = match p.bind_address.trim() {
            "" => None,
            a => Some(
                a.parse::<IpAddr>()
                    .map_err(|_| LinkSetupError::BindAddress(a.to_string()))?,
            ),
        };
        let signing = match p.signing_key_file.trim() {
            "" => None,
            f => Some(SigningConfig {
                key: signing::SecretKey::load(std::path::Path::new(f))?,
                link_id: p.signing_link_id,
                unsigned: if p.signing_unsigned_heartbeat_radio {
                    signing::UnsignedPolicy::HeartbeatRadio
                } else {
                    signing::UnsignedPolicy::None
                },
                max_ahead: signing::ticks_of_s(p.signing_max_ahead_s),
            }),
        };
        Ok(LinkConfig {
            connection: p.connection.clone(),
            bind,
            system_id: p.system_id,
            component_id: p.component_id,
            autopilot_component_id: p.autopilot_component_id,
            gcs_system_ids,
            accept_mavlink1: p.accept_mavlink1,
            signing,
            state_dir,
            overrides,
            recorder: Recorder::default(),
        })
    }
}

/// The ends the rest of the daemon uses to feed the link.
pub struct LinkInputs {
    pub pose: watch::Receiver<Option<PoseOut>>,
    pub state: watch::Receiver<LinkState>,
    pub events: EventQueue,
    /// How far the link got with the poses.
    pub progress: Arc<LinkProgress>,
    /// Live parameters: the link reads the pose message and rate cap from it and writes
    /// accepted ground-station changes into it.
    pub params: watch::Sender<Params>,
    pub shutdown: watch::Receiver<bool>,
}

/// First and longest wait between attempts to (re-)open the link.
const BACKOFF_MIN: Duration = Duration::from_millis(200);
const BACKOFF_MAX: Duration = Duration::from_secs(5);
const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);
/// How often the link looks for a VIO that stopped (well inside `mavlink.vio_timeout_s`).
const STALL_CHECK_PERIOD: Duration = Duration::from_millis(50);
/// STATUSTEXT carries at most 50 characters per chunk.
const STATUSTEXT_LEN: usize = 50;

/// Checks the form of a connection string (see [`transport::Endpoint::parse`]); whether the peer
/// is there is the link's business at run time.
pub fn check_connection(url: &str) -> Result<(), String> {
    transport::Endpoint::parse(url).map(|_| ())
}

/// Runs the link until shutdown; returns its counters. Ground-station changes still being
/// written when it ends are written before it returns.
pub async fn run(config: LinkConfig, inputs: LinkInputs) -> LinkStats {
    let dropped = inputs.events.dropped.clone();
    let persister = config
        .state_dir
        .as_deref()
        .map(|d| Persister::start(overrides::file_in(d)));
    let (mut stats, signer) = serve(&config, inputs, persister.as_ref()).await;
    if let Some(p) = persister {
        let (saved, errors) = tokio::task::spawn_blocking(move || p.finish())
            .await
            .unwrap_or((0, 1));
        stats.overrides_saved = saved;
        stats.overrides_save_errors = errors;
    }
    if let Some((path, ts)) = signer.and_then(|mut s| s.due_for_persisting(true))
        && let Err(e) = signing::persist(&path, ts)
    {
        tracing::warn!(file = %path.display(), error = %e, "signing timestamp not saved");
    }
    stats.events_dropped = dropped.load(Ordering::Relaxed);
    stats
}

/// Writes the overrides file on a thread of its own, so that a slow disk never holds up the
/// link: each change is queued, and a burst is written once, newest state last. A failed write
/// is counted where the link sees it, so that the ground station is told.
struct Persister {
    tx: Option<std::sync::mpsc::Sender<Overrides>>,
    thread: Option<std::thread::JoinHandle<(u64, u64)>>,
    failures: Arc<AtomicU64>,
    last_error: Arc<std::sync::Mutex<String>>,
}

impl Persister {
    fn start(path: PathBuf) -> Persister {
        let (tx, rx) = std::sync::mpsc::channel::<Overrides>();
        let failures = Arc::new(AtomicU64::new(0));
        let last_error = Arc::new(std::sync::Mutex::new(String::new()));
        let (failed, last) = (failures.clone(), last_error.clone());
        let thread = std::thread::Builder::new()
            .name("param-overrides".to_string())
            .spawn(move || {
                let (mut saved, mut errors) = (0u64, 0u64);
                while let Ok(mut latest) = rx.recv() {
                    while let Ok(newer) = rx.try_recv() {
                        latest = newer;
                    }
                    match latest.save(&path) {
                        Ok(()) => saved += 1,
                        Err(e) => {
                            errors += 1;
                            tracing::error!(error = %e, "ground-station parameter change not saved; it holds until restart");
                            if let Ok(mut l) = last.lock() {
                                *l = e.to_string();
                            }
                            failed.fetch_add(1, Ordering::Release);
                        }
                    }
                }
                (saved, errors)
            });
        match thread {
            Ok(t) => Persister {
                tx: Some(tx),
                thread: Some(t),
                failures,
                last_error,
            },
            Err(e) => {
                tracing::error!(error = %e, "cannot start the overrides writer; ground-station changes hold until restart");
                Persister {
                    tx: None,
                    thread: None,
                    failures,
                    last_error,
                }
            }
        }
    }

    /// Failed writes so far, and the last one's error.
    fn failures(&self) -> (u64, String) {
        let n = self.failures.load(Ordering::Acquire);
        let text = self
            .last_error
            .lock()
            .map(|l| l.clone())
            .unwrap_or_default();
        (n, text)
    }

    fn submit(&self, o: &Overrides) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(o.clone());
        }
    }

    /// Waits for the queued writes; returns (writes, failed writes).
    fn finish(mut self) -> (u64, u64) {
        self.tx = None;
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or((0, 0))
    }
}

async fn serve(
    config: &LinkConfig,
    mut inputs: LinkInputs,
    persister: Option<&Persister>,
) -> (LinkStats, Option<Signer>) {
    let mut stats = LinkStats::default();
    let mut backoff = BACKOFF_MIN;
    let clock = LinkClock::start();
    let mut seq: u8 = 0;
    let mut timesync = TimeSync::default();
    let mut overrides = config.overrides.clone();
    let mut signer = config.signing.clone().map(|s| {
        Signer::new(
            s.key,
            s.link_id,
            s.unsigned,
            s.max_ahead,
            config
                .state_dir
                .as_deref()
                .map(|d| d.join(SIGNING_TIMESTAMP_FILE)),
        )
    });
    let skipped = Arc::new(AtomicU64::new(0));
    let mut health = Health::default();
    let mut limit = EventLimit::new(Instant::now());
    let mut save_failures_told = 0u64;
    let endpoint = match transport::Endpoint::parse(&config.connection) {
        Ok(e) => e,
        Err(e) => {
            // Start-up checks the string first; reaching this is a caller that did not.
            tracing::error!(error = %e, "mavlink.connection unusable; the link does not start");
            return (stats, signer);
        }
    };
    loop {
        if *inputs.shutdown.borrow() {
            break;
        }
        let opened = transport::open(&endpoint, config.bind, skipped.clone()).await;
        let (writer, mut in_rx, recv_task) = match opened {
            Ok(o) => o,
            Err(e) => {
                tracing::warn!(connection = %config.connection, error = %e, retry_in_ms = backoff.as_millis() as u64, "MAVLink link not available");
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => {}
                    _ = inputs.shutdown.changed() => {}
                }
                backoff = (backoff * 2).min(BACKOFF_MAX);
                continue;
            }
        };
        stats.connects += 1;
        backoff = BACKOFF_MIN;
        tracing::info!(connection = %config.connection, signing = signer.is_some(), "MAVLink link open");

        let mut link = Link {
            writer,
            config,
            seq: &mut seq,
            stats: &mut stats,
            signer: signer.as_mut(),
            limit: &mut limit,
        };
        let mut heartbeat = tokio::time::interval(HEARTBEAT_PERIOD);
        let mut stall_check = tokio::time::interval(STALL_CHECK_PERIOD);
        let mut timesync_tick = tokio::time::interval(TimeSync::TICK);
        let mut last_pose_sent_ns: Option<i64> = None;
        let reason = loop {
            tokio::select! {
                _ = heartbeat.tick() => {
                    let state = health.reported(*inputs.state.borrow());
                    link.send_heartbeat(state).await;
                    if let Some((n, error)) = persister.map(Persister::failures)
                        && n > save_failures_told
                    {
                        save_failures_told = n;
                        link.send_event(Event {
                            kind: EventKind::Params,
                            severity: apm::MavSeverity::MAV_SEVERITY_ERROR,
                            text: format!("relocd: parameter change not saved, holds until restart: {error}"),
                        }).await;
                    }
                    link.release_held_events().await;
                    if let Some((path, ts)) = link.signer.as_mut().and_then(|s| s.due_for_persisting(false)) {
                        tokio::task::spawn_blocking(move || {
                            if let Err(e) = signing::persist(&path, ts) {
                                tracing::warn!(file = %path.display(), error = %e, "signing timestamp not saved");
                            }
                        });
                    }
                }
                _ = stall_check.tick() => {
                    let timeout = Duration::from_secs_f64(inputs.params.borrow().mavlink.vio_timeout_s);
                    let state = *inputs.state.borrow();
                    if let Some(stalled) = health.check(state, timeout) {
                        link.send_heartbeat(health.reported(state)).await;
                        let text = if stalled {
                            link.stats.vio_stalls += 1;
                            format!("relocd: VIO stopped: no pose for {:.1} s", timeout.as_secs_f64())
                        } else {
                            "relocd: VIO poses again".to_string()
                        };
                        let severity = if stalled { apm::MavSeverity::MAV_SEVERITY_CRITICAL } else { apm::MavSeverity::MAV_SEVERITY_NOTICE };
                        link.send_event(Event { kind: EventKind::VioStall, severity, text }).await;
                    }
                }
                _ = timesync_tick.tick() => {
                    if let Some(request) = timesync.request_due(&clock) {
                        link.send(&MavMessage::TIMESYNC(request)).await;
                    }
                }
                changed = inputs.pose.changed() => {
                    if changed.is_err() { break "pose source closed"; }
                    let Some(pose) = inputs.pose.borrow_and_update().clone() else { continue };
                    health.pose_arrived();
                    let (message, rate_hz) = {
                        let p = inputs.params.borrow();
                        (p.mavlink.pose_message, p.mavlink.pose_rate_hz)
                    };
                    let min_gap_ns = (1e9 / rate_hz) as i64;
                    // A VIO clock that restarts (new session) sends at once.
                    if last_pose_sent_ns.is_some_and(|t| (0..min_gap_ns).contains(&(pose.vio_t_ns - t))) {
                        inputs.progress.taken.store(pose.seq, Ordering::Release);
                        continue;
                    }
                    last_pose_sent_ns = Some(pose.vio_t_ns);
                    link.send_pose(&pose, message, clock.usec_at(pose.received)).await;
                    inputs.progress.sent.fetch_add(1, Ordering::AcqRel);
                    inputs.progress.taken.store(pose.seq, Ordering::Release);
                }
                ev = inputs.events.rx.recv() => {
                    match ev {
                        Some(ev) => link.send_event(ev).await,
                        None => break "event source closed",
                    }
                }
                frame = in_rx.recv() => {
                    let Some(frame) = frame else { break "link dropped" };
                    link.handle(frame, &inputs.params, &mut timesync, &clock, &mut overrides, persister).await;
                }
                _ = inputs.shutdown.changed() => break "shutdown",
            }
        };
        recv_task.abort();
        stats.statustexts_held = limit.held_back;
        stats.timesync_offset_ns = timesync.offset_ns();
        stats.bytes_skipped = skipped.load(Ordering::Relaxed);
        if reason == "shutdown" || reason.ends_with("closed") {
            break;
        }
        tracing::warn!(reason, "MAVLink link lost; re-opening");
        tokio::time::sleep(backoff).await;
    }
    (stats, signer)
}

/// File in the state folder holding the last signing timestamp.
pub const SIGNING_TIMESTAMP_FILE: &str = "signing_timestamp";

/// Whether poses are still coming: the heartbeat may say ACTIVE only while they do.
#[derive(Default)]
struct Health {
    last_pose: Option<Instant>,
    stalled: bool,
    state: Option<LinkState>,
}

impl Health {
    fn pose_arrived(&mut self) {
        self.last_pose = Some(Instant::now());
    }

    /// `Some(true)` when the VIO just stopped, `Some(false)` when it just came back.
    fn check(&mut self, state: LinkState, timeout: Duration) -> Option<bool> {
        if self.state.replace(state) != Some(state) && state == LinkState::Active {
            // Poses held back while kidnapped resume with this state: count from now.
            self.last_pose = self.last_pose.map(|_| Instant::now());
        }
        let stalled =
            state == LinkState::Active && self.last_pose.is_some_and(|t| t.elapsed() > timeout);
        if stalled == self.stalled {
            return None;
        }
        self.stalled = stalled;
        Some(stalled)
    }

    fn reported(&self, state: LinkState) -> LinkState {
        if self.stalled && state == LinkState::Active {
            LinkState::Critical
        } else {
            state
        }
    }
}

struct Link<'a> {
    writer: transport::Writer,
    config: &'a LinkConfig,
    seq: &'a mut u8,
    stats: &'a mut LinkStats,
    signer: Option<&'a mut Signer>,
    limit: &'a mut EventLimit,
}

impl Link<'_> {
    async fn send(&mut self, msg: &MavMessage) {
        let signed = self.signer.is_some();
        let mut frame = wire::encode_v2(
            self.config.system_id,
            self.config.component_id,
            *self.seq,
            msg,
            signed,
        );
        if let Some(s) = self.signer.as_mut() {
            s.sign(&mut frame);
        }
        *self.seq = self.seq.wrapping_add(1);
        if self.config.recorder.is_on() {
            self.config.recorder.record(Item::Mavlink(frame.clone()));
        }
        if let Err(e) = self.writer.send(&frame).await {
            self.stats.send_errors += 1;
            // Log the first and then every 100th failure: a dead UDP peer must not flood logs.
            if self.stats.send_errors % 100 == 1 {
                tracing::warn!(error = %e, failures = self.stats.send_errors, "MAVLink send failed");
            }
        }
    }

    async fn send_heartbeat(&mut self, state: LinkState) {
        let system_status = match state {
            LinkState::Standby => apm::MavState::MAV_STATE_STANDBY,
            LinkState::Active => apm::MavState::MAV_STATE_ACTIVE,
            LinkState::Critical => apm::MavState::MAV_STATE_CRITICAL,
        };
        self.send(&MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: apm::MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: apm::MavModeFlag::empty(),
            system_status,
            mavlink_version: 3,
        }))
        .await;
        self.stats.heartbeats_sent += 1;
    }

    /// Sends an event now, or holds it back when its kind is over the rate limit.
    async fn send_event(&mut self, ev: Event) {
        if let Some(ev) = self.limit.admit(ev, Instant::now()) {
            self.send_statustext(&ev).await;
        }
    }

    /// Sends the newest held-back event of each kind that has room again.
    async fn release_held_events(&mut self) {
        for ev in self.limit.release(Instant::now()) {
            self.send_statustext(&ev).await;
        }
    }

    async fn send_statustext(&mut self, ev: &Event) {
        // Long texts go out in 50-character chunks sharing one id (MAVLink 2 STATUSTEXT).
        let bytes = ev.text.as_bytes();
        let id = (self.stats.statustexts_sent % u64::from(u16::MAX)) as u16 + 1;
        for (chunk_seq, chunk) in bytes.chunks(STATUSTEXT_LEN).enumerate() {
            let mut text = [0u8; STATUSTEXT_LEN];
            text[..chunk.len()].copy_from_slice(chunk);
            self.send(&MavMessage::STATUSTEXT(apm::STATUSTEXT_DATA {
                severity: ev.severity,
                text: text.into(),
                id: if bytes.len() > STATUSTEXT_LEN { id } else { 0 },
                chunk_seq: chunk_seq as u8,
            }))
            .await;
        }
        self.stats.statustexts_sent += 1;
    }

    async fn send_pose(&mut self, pose: &PoseOut, message: PoseMessage, usec: u64) {
        let p = frames::vector_ned_from_enu(&pose.position_enu_m);
        let q = frames::attitude_ned_frd_from_enu_flu(&pose.attitude_enu_flu);
        let cov = frames::mavlink_covariance(&frames::covariance_diag_ned_from_enu(
            &pose.covariance_diag,
        ));
        let msg = match message {
            PoseMessage::VisionPositionEstimate => {
                let (roll, pitch, yaw) = q.euler_angles();
                MavMessage::VISION_POSITION_ESTIMATE(apm::VISION_POSITION_ESTIMATE_DATA {
                    usec,
                    x: p.x as f32,
                    y: p.y as f32,
                    z: p.z as f32,
                    roll: roll as f32,
                    pitch: pitch as f32,
                    yaw: yaw as f32,
                    covariance: cov,
                    reset_counter: pose.reset_counter,
                })
            }
            PoseMessage::Odometry => {
                // ODOMETRY's velocity is in the child frame (body FRD).
                let v_ned = frames::vector_ned_from_enu(&pose.velocity_enu_mps);
                let v_frd = q.inverse_transform_vector(&v_ned);
                let c = q.coords; // nalgebra stores x, y, z, w
                MavMessage::ODOMETRY(apm::ODOMETRY_DATA {
                    time_usec: usec,
                    x: p.x as f32,
                    y: p.y as f32,
                    z: p.z as f32,
                    q: [c.w as f32, c.x as f32, c.y as f32, c.z as f32],
                    vx: v_frd.x as f32,
                    vy: v_frd.y as f32,
                    vz: v_frd.z as f32,
                    rollspeed: f32::NAN,
                    pitchspeed: f32::NAN,
                    yawspeed: f32::NAN,
                    pose_covariance: cov,
                    velocity_covariance: frames::mavlink_covariance(&[f32::NAN; 6]),
                    // LOCAL_FRD: a local frame with z down whose heading is the VIO's, not north.
                    // PX4 takes it as NED does (`handle_message_odometry`, pose frame FRD; EKF2
                    // aligns to it by the vision yaw), and ArduPilot takes nothing else
                    // (`GCS_MAVLINK::handle_odometry`).
                    frame_id: apm::MavFrame::MAV_FRAME_LOCAL_FRD,
                    child_frame_id: apm::MavFrame::MAV_FRAME_BODY_FRD,
                    reset_counter: pose.reset_counter,
                    estimator_type: apm::MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO,
                    quality: pose.quality_percent,
                })
            }
        };
        self.send(&msg).await;
        self.stats.poses_sent += 1;
    }

    fn is_autopilot(&self, system: u8, component: u8) -> bool {
        system == self.config.system_id && component == self.config.autopilot_component_id
    }

    fn may_set_params(&self, system: u8, component: u8) -> bool {
        self.is_autopilot(system, component) || self.config.gcs_system_ids.contains(&system)
    }

    fn addressed_to_us(&self, target_system: u8, target_component: u8) -> bool {
        (target_system == 0 || target_system == self.config.system_id)
            && (target_component == 0 || target_component == self.config.component_id)
    }

    /// The link's policy on a received frame: its protocol version, then its signature.
    fn admit(&mut self, frame: &wire::RawFrame) -> bool {
        if frame.version() == mavlink::MavlinkVersion::V1
            && (!self.config.accept_mavlink1 || self.signer.is_some())
        {
            // MAVLink 1 cannot be signed; with signing on it is refused like any unsigned
            // frame, except that the unsigned policy is not applied to it.
            self.stats.mavlink1_rejected += 1;
            return false;
        }
        let Some(signer) = self.signer.as_mut() else {
            return true;
        };
        match signer.verify(frame) {
            Ok(()) => true,
            Err(r) => {
                let count = match r {
                    signing::Refusal::Unsigned => &mut self.stats.unsigned_rejected,
                    signing::Refusal::BadSignature => &mut self.stats.bad_signature,
                    signing::Refusal::Replayed => &mut self.stats.replayed,
                    signing::Refusal::Old => &mut self.stats.old_timestamp,
                    signing::Refusal::Future => &mut self.stats.future_timestamp,
                };
                *count += 1;
                if *count == 1 || *count % 100 == 0 {
                    tracing::warn!(refusal = ?r, system = frame.system_id(), component = frame.component_id(), count = *count, "MAVLink frame refused by signing");
                }
                false
            }
        }
    }

    async fn handle(
        &mut self,
        frame: wire::RawFrame,
        params: &watch::Sender<Params>,
        timesync: &mut TimeSync,
        clock: &LinkClock,
        overrides: &mut Overrides,
        persister: Option<&Persister>,
    ) {
        if !self.admit(&frame) {
            return;
        }
        let (system, component) = (frame.system_id(), frame.component_id());
        if let Some(from) = frame.from
            && self.writer.learns_reply_address()
            && self.may_set_params(system, component)
        {
            // `udpin`: replies go to whoever the autopilot or a ground station last spoke
            // from, never to an arbitrary sender.
            self.writer.set_reply_address(from);
        }
        let msg = match frame.decode() {
            wire::Decoded::Message(m) => *m,
            wire::Decoded::ParamSetOfUnknownType {
                target_system,
                target_component,
                param_id,
                param_type,
            } => {
                if self.may_set_params(system, component)
                    && target_system == self.config.system_id
                    && target_component == self.config.component_id
                {
                    self.reject(
                        &param_id,
                        &format!("{param_id}: param_type {param_type} is no MAV_PARAM_TYPE"),
                    )
                    .await;
                    self.send_current_value(&param_id, params).await;
                } else {
                    self.stats.foreign_ignored += 1;
                }
                return;
            }
            wire::Decoded::Undecodable => return,
        };
        match msg {
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                // A request from the peer: answer with our clock.
                self.send(&MavMessage::TIMESYNC(clock.answer(&t, system, component)))
                    .await;
            }
            MavMessage::TIMESYNC(_) if !self.is_autopilot(system, component) => {
                self.stats.foreign_ignored += 1;
            }
            MavMessage::TIMESYNC(t) => {
                let used = timesync.observe(t.ts1, t.tc1, clock.now_ns());
                self.stats.timesync_rejected += u64::from(!used);
            }
            MavMessage::PARAM_REQUEST_LIST(r)
                if self.addressed_to_us(r.target_system, r.target_component) =>
            {
                let snapshot = params.borrow().clone();
                let mut i = 0;
                while let Some(v) = params_protocol::param_value(&snapshot, i) {
                    self.send(&MavMessage::PARAM_VALUE(v)).await;
                    i += 1;
                }
            }
            MavMessage::PARAM_REQUEST_READ(r)
                if self.addressed_to_us(r.target_system, r.target_component) =>
            {
                let index = if r.param_index >= 0 {
                    Some(r.param_index as usize)
                } else {
                    params_protocol::index_of(&params_protocol::id_text(&r.param_id))
                };
                let snapshot = params.borrow().clone();
                if let Some(v) = index.and_then(|i| params_protocol::param_value(&snapshot, i)) {
                    self.send(&MavMessage::PARAM_VALUE(v)).await;
                }
            }
            MavMessage::PARAM_SET(s)
                if !self.may_set_params(system, component)
                    || s.target_system != self.config.system_id
                    || s.target_component != self.config.component_id =>
            {
                // Only the autopilot and the ground stations steer, and only by name.
                self.stats.foreign_ignored += 1;
                tracing::warn!(
                    system,
                    component,
                    target_system = s.target_system,
                    target_component = s.target_component,
                    "PARAM_SET ignored: not from the autopilot or a ground station, or not addressed to relocd"
                );
            }
            MavMessage::PARAM_SET(s) => {
                self.handle_param_set(
                    &params_protocol::id_text(&s.param_id),
                    s.param_value,
                    s.param_type,
                    params,
                    overrides,
                    persister,
                )
                .await;
            }
            _ => {}
        }
    }

    async fn handle_param_set(
        &mut self,
        id: &str,
        value: f32,
        ty: apm::MavParamType,
        params: &watch::Sender<Params>,
        overrides: &mut Overrides,
        persister: Option<&Persister>,
    ) {
        let mut candidate = params.borrow().clone();
        match params_protocol::apply_set(&mut candidate, id, value, ty) {
            Ok(info) => {
                if let Some(v) = candidate.get(info.path) {
                    overrides.record(info, v.clone());
                    if let Some(p) = persister {
                        p.submit(overrides);
                    }
                    tracing::info!(param = id, value = %v, "parameter set by ground station");
                }
                params.send_replace(candidate);
                self.stats.params_set += 1;
                if !info.live {
                    self.send_event(Event {
                        kind: EventKind::Params,
                        severity: apm::MavSeverity::MAV_SEVERITY_NOTICE,
                        text: format!("relocd: {id} stored; takes effect at restart"),
                    })
                    .await;
                }
            }
            Err(reason) => self.reject(id, &reason).await,
        }
        // Always answer with the value now in force (unchanged after a rejection).
        self.send_current_value(id, params).await;
    }

    async fn send_current_value(&mut self, id: &str, params: &watch::Sender<Params>) {
        let snapshot = params.borrow().clone();
        if let Some(v) =
            params_protocol::index_of(id).and_then(|i| params_protocol::param_value(&snapshot, i))
        {
            self.send(&MavMessage::PARAM_VALUE(v)).await;
        }
    }

    async fn reject(&mut self, id: &str, reason: &str) {
        self.stats.params_rejected += 1;
        tracing::warn!(param = id, reason, "parameter set rejected");
        self.send_event(Event {
            kind: EventKind::Params,
            severity: apm::MavSeverity::MAV_SEVERITY_WARNING,
            text: format!("relocd: {reason}"),
        })
        .await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_that_find_the_queue_full_are_dropped_and_counted() {
        let (tx, mut queue) = event_queue(2);
        for i in 0..5 {
            tx.send(
                EventKind::Merge,
                apm::MavSeverity::MAV_SEVERITY_INFO,
                format!("event {i}"),
            );
        }
        assert_eq!(queue.dropped.load(Ordering::Relaxed), 3);
        // The first two were kept, in order.
        let kept: Vec<String> = std::iter::from_fn(|| queue.rx.try_recv().ok())
            .map(|e| e.text)
            .collect();
        assert_eq!(kept, ["event 0", "event 1"]);
        drop(queue);
        tx.send(
            EventKind::Merge,
            apm::MavSeverity::MAV_SEVERITY_INFO,
            "after close".to_string(),
        );
        assert_eq!(
            tx.dropped.load(Ordering::Relaxed),
            4,
            "a closed queue drops too"
        );
    }
}
