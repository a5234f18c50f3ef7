//! The flight-controller link: one tokio task owns the MAVLink connection and sends the
//! corrected pose, heartbeats and events, answers the parameter protocol and keeps a TIMESYNC
//! estimate of the autopilot's clock. A link that drops (TCP peer gone, serial device
//! unplugged) is re-opened with back-off while the rest of the daemon keeps running.

pub mod frames;
pub mod params_protocol;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{AsyncMavConnection, MavHeader};
use nalgebra::{UnitQuaternion, Vector3};
use tokio::sync::{mpsc, watch};

use crate::params::{Params, PoseMessage};

/// A corrected pose ready to send, still in the VIO convention (ENU world, FLU body); the link
/// converts it to NED/FRD.
#[derive(Clone, Debug)]
pub struct PoseOut {
    /// When the VIO sample arrived, on this process's monotonic clock; `time_usec` is derived
    /// from it (mapped to the autopilot's clock once TIMESYNC converged).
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

/// An event for the pilot, sent as `STATUSTEXT`.
#[derive(Clone, Debug)]
pub struct Event {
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
}

impl EventSender {
    pub fn send(&self, severity: apm::MavSeverity, text: String) {
        if let Err(e) = self.tx.try_send(Event { severity, text }) {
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
}

/// What the link has done with the poses, for the daemon's progress service: `seq` of the
/// newest pose it took (sent, or skipped by the rate cap) and how many it sent, each updated
/// after the send.
#[derive(Debug, Default)]
pub struct LinkProgress {
    pub taken: AtomicU64,
    pub sent: AtomicU64,
}

/// How the link is set up; fixed for the life of the task.
#[derive(Clone, Debug)]
pub struct LinkConfig {
    pub connection: String,
    pub system_id: u8,
    pub component_id: u8,
    /// The autopilot is (system_id, autopilot_component_id): its TIMESYNC replies are the only
    /// ones used.
    pub autopilot_component_id: u8,
    /// With the autopilot, the only sender whose PARAM_SET is applied.
    pub gcs_system_id: u8,
    /// Where accepted ground-station changes are persisted (atomically); `None` keeps them in
    /// memory only.
    pub params_file: Option<PathBuf>,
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
/// TIMESYNC request period until the autopilot's clock is known (then HEARTBEAT_PERIOD).
const TIMESYNC_UNSYNCED_PERIOD: Duration = Duration::from_millis(200);
/// STATUSTEXT carries at most 50 characters per chunk.
const STATUSTEXT_LEN: usize = 50;

type Conn = Arc<mavlink::AsyncConnection<MavMessage>>;

fn now_mono_ns(t0: Instant) -> i64 {
    t0.elapsed().as_nanos() as i64
}

/// Checks the form of a connection string (`udpout:HOST:PORT`, `udpin:`, `udpbcast:`,
/// `tcpout:`, `tcpin:`, `serial:DEVICE:BAUD`) so that a typo fails at start-up instead of
/// being retried for ever; whether the peer is there is the link's business at run time.
pub fn check_connection(url: &str) -> Result<(), String> {
    let expected = "expected udpout:HOST:PORT, udpin:HOST:PORT, udpbcast:HOST:PORT, tcpout:HOST:PORT, tcpin:HOST:PORT or serial:DEVICE:BAUD";
    let Some((scheme, rest)) = url.split_once(':') else {
        return Err(format!("{url:?}: no scheme; {expected}"));
    };
    let Some((left, number)) = rest.rsplit_once(':') else {
        return Err(format!("{url:?}: missing ':PORT' or ':BAUD'; {expected}"));
    };
    let number_ok = match scheme {
        "udpout" | "udpin" | "udpbcast" | "tcpout" | "tcpin" => number.parse::<u16>().is_ok(),
        "serial" => number.parse::<u32>().is_ok_and(|b| b > 0),
        _ => return Err(format!("{url:?}: unknown scheme {scheme:?}; {expected}")),
    };
    if left.is_empty() || !number_ok {
        return Err(format!("{url:?}: bad host/device or port/baud; {expected}"));
    }
    Ok(())
}

/// Runs the link until shutdown; returns its counters.
pub async fn run(config: LinkConfig, inputs: LinkInputs) -> LinkStats {
    let dropped = inputs.events.dropped.clone();
    let mut stats = serve(config, inputs).await;
    stats.events_dropped = dropped.load(Ordering::Relaxed);
    stats
}

async fn serve(config: LinkConfig, mut inputs: LinkInputs) -> LinkStats {
    let mut stats = LinkStats::default();
    let mut backoff = BACKOFF_MIN;
    let t0 = Instant::now();
    let mut seq: u8 = 0;
    let mut timesync = TimeSync::default();
    loop {
        if *inputs.shutdown.borrow() {
            return stats;
        }
        let conn: Conn = match mavlink::connect_async::<MavMessage>(&config.connection).await {
            Ok(mut c) => {
                c.set_allow_recv_any_version(true);
                Arc::new(c)
            }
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
        tracing::info!(connection = %config.connection, "MAVLink link open");

        // Received messages come through a channel from their own task: `recv` is not
        // cancel-safe, so it must not sit in the select below. The task ends when the link drops.
        let (in_tx, mut in_rx) = mpsc::channel::<(MavHeader, MavMessage)>(64);
        let reader = conn.clone();
        let recv_task = tokio::spawn(async move {
            loop {
                match reader.recv().await {
                    Ok(m) => {
                        if in_tx.send(m).await.is_err() {
                            return;
                        }
                    }
                    Err(mavlink::error::MessageReadError::Io(e))
                        if e.kind() != std::io::ErrorKind::InvalidData =>
                    {
                        tracing::warn!(error = %e, "MAVLink link dropped");
                        return;
                    }
                    // A corrupt frame (bad CRC, unknown id) is skipped; the link stays up.
                    Err(e) => tracing::debug!(error = %e, "MAVLink frame skipped"),
                }
            }
        });

        let mut link = Link {
            conn,
            config: &config,
            seq: &mut seq,
            stats: &mut stats,
        };
        let mut heartbeat = tokio::time::interval(HEARTBEAT_PERIOD);
        let mut timesync_tick = tokio::time::interval(TIMESYNC_UNSYNCED_PERIOD);
        let mut last_timesync: Option<Instant> = None;
        let mut last_pose_sent_ns: Option<i64> = None;
        let reason = loop {
            tokio::select! {
                _ = heartbeat.tick() => {
                    let state = *inputs.state.borrow();
                    link.send_heartbeat(state).await;
                }
                _ = timesync_tick.tick() => {
                    // Fast until the first round trip is accepted, then at the heartbeat rate.
                    let due = timesync.offset_ns.is_none()
                        || last_timesync.is_none_or(|t: Instant| t.elapsed() >= HEARTBEAT_PERIOD);
                    if due {
                        last_timesync = Some(Instant::now());
                        link.send(&MavMessage::TIMESYNC(apm::TIMESYNC_DATA {
                            tc1: 0, ts1: now_mono_ns(t0), target_system: 0, target_component: 0,
                        })).await;
                    }
                }
                changed = inputs.pose.changed() => {
                    if changed.is_err() { break "pose source closed"; }
                    let Some(pose) = inputs.pose.borrow_and_update().clone() else { continue };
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
                    let usec = timesync.autopilot_usec(pose.received, t0);
                    link.send_pose(&pose, message, usec).await;
                    inputs.progress.sent.fetch_add(1, Ordering::AcqRel);
                    inputs.progress.taken.store(pose.seq, Ordering::Release);
                }
                ev = inputs.events.rx.recv() => {
                    match ev {
                        Some(ev) => link.send_statustext(&ev).await,
                        None => break "event source closed",
                    }
                }
                msg = in_rx.recv() => {
                    let Some((header, msg)) = msg else { break "link dropped" };
                    link.handle(header, msg, &inputs.params, &mut timesync, t0).await;
                }
                _ = inputs.shutdown.changed() => break "shutdown",
            }
        };
        recv_task.abort();
        stats.timesync_offset_ns = timesync.offset_ns;
        if reason == "shutdown" || reason.ends_with("closed") {
            return stats;
        }
        tracing::warn!(reason, "MAVLink link lost; re-opening");
        tokio::time::sleep(backoff).await;
    }
}

/// The autopilot-clock estimate from TIMESYNC round trips (MAVLink timesync protocol).
#[derive(Default)]
struct TimeSync {
    /// autopilot_ns − local_ns, filtered.
    offset_ns: Option<i64>,
    /// A jump away from `offset_ns` and how many consistent samples have confirmed it.
    jump: Option<(i64, u32)>,
}

impl TimeSync {
    /// Round trips slower than this are ignored: their midpoint is too uncertain.
    const MAX_RTT_NS: i64 = 50_000_000;
    /// Samples this close to the estimate refine it; farther ones are a jump.
    const JUMP_NS: i64 = 100_000_000;
    /// Consistent samples needed before a jump (an autopilot reboot) is adopted, so that one
    /// stray or forged reply cannot move every pose's time.
    const JUMP_CONFIRMATIONS: u32 = 3;

    /// Takes a reply to our request `sent_local_ns`; false when it was not used.
    fn observe(&mut self, sent_local_ns: i64, autopilot_ns: i64, now_local_ns: i64) -> bool {
        let rtt = now_local_ns - sent_local_ns;
        if !(0..=Self::MAX_RTT_NS).contains(&rtt) || autopilot_ns <= 0 {
            return false;
        }
        let sample = autopilot_ns - (sent_local_ns + now_local_ns) / 2;
        match self.offset_ns {
            None => self.offset_ns = Some(sample),
            Some(old) if (sample - old).abs() < Self::JUMP_NS => {
                self.offset_ns = Some(old + (sample - old) / 8);
                self.jump = None;
            }
            Some(_) => {
                let seen = match self.jump {
                    Some((j, n)) if (sample - j).abs() < Self::JUMP_NS => n + 1,
                    _ => 1,
                };
                if seen >= Self::JUMP_CONFIRMATIONS {
                    self.offset_ns = Some(sample);
                    self.jump = None;
                    return true;
                }
                self.jump = Some((sample, seen));
                return false;
            }
        }
        true
    }

    /// `time_usec` for a moment: the autopilot's clock once synced, else the local one.
    fn autopilot_usec(&self, at: Instant, t0: Instant) -> u64 {
        let local_ns = at.saturating_duration_since(t0).as_nanos() as i64;
        let ns = local_ns + self.offset_ns.unwrap_or(0);
        (ns.max(0) / 1000) as u64
    }
}

struct Link<'a> {
    conn: Conn,
    config: &'a LinkConfig,
    seq: &'a mut u8,
    stats: &'a mut LinkStats,
}

impl Link<'_> {
    async fn send(&mut self, msg: &MavMessage) {
        let header = MavHeader {
            system_id: u32::from(self.config.system_id),
            component_id: self.config.component_id,
            sequence: *self.seq,
        };
        *self.seq = self.seq.wrapping_add(1);
        if let Err(e) = self.conn.send(&header, msg).await {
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
        let p = frames::enu_to_ned(&pose.position_enu_m);
        let q = frames::attitude_enu_flu_to_ned_frd(&pose.attitude_enu_flu);
        let cov =
            frames::mavlink_covariance(&frames::covariance_diag_enu_to_ned(&pose.covariance_diag));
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
                let v_ned = frames::enu_to_ned(&pose.velocity_enu_mps);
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
                    frame_id: apm::MavFrame::MAV_FRAME_LOCAL_NED,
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

    fn is_autopilot(&self, header: &MavHeader) -> bool {
        header.system_id == u32::from(self.config.system_id)
            && header.component_id == self.config.autopilot_component_id
    }

    fn may_set_params(&self, header: &MavHeader) -> bool {
        self.is_autopilot(header) || header.system_id == u32::from(self.config.gcs_system_id)
    }

    fn addressed_to_us(&self, target_system: u8, target_component: u8) -> bool {
        (target_system == 0 || target_system == self.config.system_id)
            && (target_component == 0 || target_component == self.config.component_id)
    }

    async fn handle(
        &mut self,
        header: MavHeader,
        msg: MavMessage,
        params: &watch::Sender<Params>,
        timesync: &mut TimeSync,
        t0: Instant,
    ) {
        match msg {
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                // A request from the peer: answer with our clock.
                self.send(&MavMessage::TIMESYNC(apm::TIMESYNC_DATA {
                    tc1: now_mono_ns(t0),
                    ts1: t.ts1,
                    target_system: u8::try_from(header.system_id).unwrap_or(0),
                    target_component: header.component_id,
                }))
                .await;
            }
            MavMessage::TIMESYNC(_) if !self.is_autopilot(&header) => {
                self.stats.foreign_ignored += 1;
            }
            MavMessage::TIMESYNC(t) => {
                let used = timesync.observe(t.ts1, t.tc1, now_mono_ns(t0));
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
                if !self.may_set_params(&header)
                    || s.target_system != self.config.system_id
                    || s.target_component != self.config.component_id =>
            {
                // Only the autopilot and the ground station steer, and only by name.
                self.stats.foreign_ignored += 1;
                tracing::warn!(
                    system = header.system_id,
                    component = header.component_id,
                    target_system = s.target_system,
                    target_component = s.target_component,
                    "PARAM_SET ignored: not from the autopilot or ground station, or not addressed to relocd"
                );
            }
            MavMessage::PARAM_SET(s) => {
                self.handle_param_set(
                    &params_protocol::id_text(&s.param_id),
                    s.param_value,
                    s.param_type,
                    params,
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
    ) {
        let mut candidate = params.borrow().clone();
        let outcome = params_protocol::apply_set(&mut candidate, id, value, ty);
        let index = match outcome {
            Ok(index) => {
                // Persist before taking effect: what the ground station sees acknowledged
                // survives a restart.
                let persisted = match &self.config.params_file {
                    Some(path) => candidate.save_atomic(path).map_err(|e| e.to_string()),
                    None => Ok(()),
                };
                match persisted {
                    Ok(()) => {
                        params.send_replace(candidate);
                        self.stats.params_set += 1;
                        tracing::info!(param = id, value, "parameter set by ground station");
                        Some(index)
                    }
                    Err(e) => {
                        self.reject(id, &format!("{id} not saved: {e}")).await;
                        params_protocol::index_of(id)
                    }
                }
            }
            Err(reason) => {
                self.reject(id, &reason).await;
                params_protocol::index_of(id)
            }
        };
        // Always answer with the value now in force (unchanged after a rejection).
        let snapshot = params.borrow().clone();
        if let Some(v) = index.and_then(|i| params_protocol::param_value(&snapshot, i)) {
            self.send(&MavMessage::PARAM_VALUE(v)).await;
        }
    }

    async fn reject(&mut self, id: &str, reason: &str) {
        self.stats.params_rejected += 1;
        tracing::warn!(param = id, reason, "parameter set rejected");
        self.send_statustext(&Event {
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
    fn one_forged_timesync_reply_cannot_move_the_clock_but_a_real_reboot_does() {
        let mut ts = TimeSync::default();
        // Replies 1 ms after each request, autopilot clock 5 s ahead.
        let reply = |ts: &mut TimeSync, t: i64, offset: i64| {
            ts.observe(t, t + 500_000 + offset, t + 1_000_000)
        };
        assert!(reply(&mut ts, 1_000_000_000, 5_000_000_000));
        assert_eq!(ts.offset_ns, Some(5_000_000_000));
        // A forged clock (tc1 = 1e18 ns), a negative one, and a reply to no recent request.
        assert!(!reply(&mut ts, 2_000_000_000, 1_000_000_000_000_000_000));
        assert!(!ts.observe(3_000_000_000, -5, 3_001_000_000));
        assert!(!ts.observe(1_000_000_000, 9_000_000_000, 4_000_000_000));
        assert_eq!(ts.offset_ns, Some(5_000_000_000));
        // An autopilot reboot: its clock restarts, and three consistent replies confirm it.
        let after = -3_000_000_000;
        assert!(!reply(&mut ts, 5_000_000_000, after));
        assert!(!reply(&mut ts, 6_000_000_000, after));
        assert_eq!(ts.offset_ns, Some(5_000_000_000));
        assert!(reply(&mut ts, 7_000_000_000, after));
        assert_eq!(ts.offset_ns, Some(after));
    }

    #[test]
    fn events_that_find_the_queue_full_are_dropped_and_counted() {
        let (tx, mut queue) = event_queue(2);
        for i in 0..5 {
            tx.send(apm::MavSeverity::MAV_SEVERITY_INFO, format!("event {i}"));
        }
        assert_eq!(queue.dropped.load(Ordering::Relaxed), 3);
        // The first two were kept, in order.
        let kept: Vec<String> = std::iter::from_fn(|| queue.rx.try_recv().ok())
            .map(|e| e.text)
            .collect();
        assert_eq!(kept, ["event 0", "event 1"]);
        drop(queue);
        tx.send(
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
