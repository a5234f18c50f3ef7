//! The SITL's PX4 autopilot: a MAVLink peer that does with relocd's stream what PX4 does
//! (its TIMESYNC requests and filter, `sync_stamp`, the pose messages' decoding into EKF2's
//! external-vision samples), and PX4's own EKF2 (crate `ekf2`, PX4's source) run on those
//! samples and an IMU synthesised from the mission's truth.
//!
//! The link runs live, in real time, beside the replay (`Px4Peer`); the EKF runs when the
//! flight is over, on every sample at the moment it arrived (`ekf::run`), so its result is
//! what the live EKF would have computed, and the replay spends no CPU on it while flying.
//!
//! | file | part |
//! |---|---|
//! | `mod.rs` | the live peer: HEARTBEAT, TIMESYNC both ways, the `.tlog`, the samples as they arrived |
//! | `px4_timesync.rs` | PX4's `Timesync` filter and `sync_stamp` |
//! | `px4_receiver.rs` | PX4's receiver and `UpdateExtVisionSample`: MAVLink pose to EKF2 sample |
//! | `imu.rs` | the IMU from the truth |
//! | `ekf.rs` | EKF2 over the flight |
//! | `evaluate.rs` | the figures the report takes from it |
//! | `ardupilot.rs` | what ArduPilot's MAVLink side would do with the same stream (read, not run) |

pub mod ardupilot;
pub mod ekf;
pub mod evaluate;
pub mod imu;
pub mod px4_receiver;
pub mod px4_timesync;

use std::collections::BTreeMap;
use std::io::Write;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ekf2::types::ExtVisionSample;
use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{MAVLinkMessageRaw, MavHeader, Message};

use super::error::{SitlError, io};
use px4_receiver::{EvNoise, NotForEkf};
use px4_timesync::Px4Timesync;

/// The autopilot has been up this long when the replay starts (µs): its clock and relocd's
/// differ by about this much, as a companion's and an autopilot's do that boot at different
/// times.
pub const UPTIME_AT_START_US: i64 = 1_000_000_000;

/// The autopilot's boot clock (µs), CLOCK_MONOTONIC underneath.
#[derive(Clone, Copy, Debug)]
pub struct AutopilotClock {
    t0: Instant,
}

impl AutopilotClock {
    /// The clock at `at` (µs since the autopilot's boot).
    pub fn us_at(&self, at: Instant) -> i64 {
        let d = if at >= self.t0 {
            at.duration_since(self.t0).as_micros() as i64
        } else {
            -(self.t0.duration_since(at).as_micros() as i64)
        };
        UPTIME_AT_START_US + d
    }

    pub fn now_us(&self) -> i64 {
        self.us_at(Instant::now())
    }
}

/// A pose message that reached EKF2's input, as it arrived.
#[derive(Clone, Copy, Debug)]
pub struct EvArrival {
    /// Arrival on the autopilot's clock (µs).
    pub arrival_us: i64,
    /// The `time_usec` relocd sent.
    pub sent_usec: u64,
    /// Whether PX4's timesync had converged (so `sample.time_us` is `sent_usec` mapped).
    pub converged: bool,
    pub sample: ExtVisionSample,
}

/// What the peer saw of the link.
#[derive(Clone, Debug, Default)]
pub struct Px4Link {
    pub ev: Vec<EvArrival>,
    /// Pose messages that did not reach EKF2, by reason.
    pub not_for_ekf: BTreeMap<String, u64>,
    /// When PX4's timesync converged (autopilot clock, µs), and its offset then (µs, PX4 −
    /// relocd).
    pub converged_at_us: Option<i64>,
    pub offset_us: i64,
    pub timesync_resets: u32,
    pub frames: u64,
}

/// The live peer, listening on `udpin:127.0.0.1:PORT` as the stand-in does.
pub struct Px4Peer {
    clock: AutopilotClock,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<Px4Link, SitlError>>>,
}

/// HEARTBEAT period (PX4 sends 1 Hz on every link).
const HEARTBEAT_US: i64 = 1_000_000;
/// The autopilot's ids: system 1, component 1 (MAV_COMP_ID_AUTOPILOT1).
const SYSTEM_ID: u8 = 1;
const COMPONENT_ID: u8 = 1;

impl Px4Peer {
    /// Binds `127.0.0.1:port` and starts the peer; every frame received goes into `tlog`.
    pub fn start(port: u16, tlog: &Path, noise: EvNoise) -> Result<Px4Peer, SitlError> {
        let socket = UdpSocket::bind(("127.0.0.1", port)).map_err(io(
            "binding the autopilot model's port on",
            Path::new("127.0.0.1"),
        ))?;
        socket
            .set_read_timeout(Some(Duration::from_millis(2)))
            .map_err(io(
                "configuring the autopilot model's socket",
                Path::new("127.0.0.1"),
            ))?;
        let file = std::fs::File::create(tlog).map_err(io("creating", tlog))?;
        let clock = AutopilotClock { t0: Instant::now() };
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let tlog = tlog.to_path_buf();
        let thread = std::thread::Builder::new()
            .name("px4-model".into())
            .spawn(move || serve(socket, file, tlog, clock, noise, &flag))
            .map_err(io(
                "starting the autopilot model's thread",
                Path::new("px4-model"),
            ))?;
        Ok(Px4Peer {
            clock,
            stop,
            thread: Some(thread),
        })
    }

    pub fn clock(&self) -> AutopilotClock {
        self.clock
    }

    /// Stops the peer and returns what it saw.
    pub fn finish(mut self) -> Result<Px4Link, SitlError> {
        self.stop.store(true, Ordering::Release);
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            _ => Err(SitlError::Setup(
                "the autopilot model's thread failed".to_string(),
            )),
        }
    }
}

impl Drop for Px4Peer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
    }
}

fn unix_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

struct Sender {
    socket: UdpSocket,
    seq: u8,
}

impl Sender {
    fn send(&mut self, to: SocketAddr, msg: &MavMessage) {
        let mut buf = Vec::with_capacity(64);
        let header = MavHeader {
            system_id: u32::from(SYSTEM_ID),
            component_id: COMPONENT_ID,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        if mavlink::write_v2_msg(&mut buf, header, msg).is_ok() {
            // A lost datagram is what a radio link does too; the peer goes on.
            let _ = self.socket.send_to(&buf, to);
        }
    }
}

fn raw_bytes(raw: &MAVLinkMessageRaw) -> (&[u8], mavlink::MavlinkVersion) {
    match raw {
        MAVLinkMessageRaw::V1(m) => (m.raw_bytes(), mavlink::MavlinkVersion::V1),
        MAVLinkMessageRaw::V2(m) => (m.raw_bytes(), mavlink::MavlinkVersion::V2),
    }
}

fn serve(
    socket: UdpSocket,
    mut tlog: std::fs::File,
    tlog_path: PathBuf,
    clock: AutopilotClock,
    noise: EvNoise,
    stop: &AtomicBool,
) -> Result<Px4Link, SitlError> {
    let reply = socket
        .try_clone()
        .map_err(io("cloning the socket of", &tlog_path))?;
    let mut tx = Sender {
        socket: reply,
        seq: 0,
    };
    let mut link = Px4Link::default();
    let mut timesync = Px4Timesync::default();
    let mut peer: Option<SocketAddr> = None;
    let (mut next_request, mut next_heartbeat) = (0i64, 0i64);
    let mut buf = vec![0u8; 65_536];
    while !stop.load(Ordering::Acquire) {
        let now = clock.now_us();
        if let Some(to) = peer {
            // `MavlinkStream::update`: on time, or at once and from now when far behind.
            if now >= next_request {
                tx.send(
                    to,
                    &MavMessage::TIMESYNC(apm::TIMESYNC_DATA {
                        tc1: 0,
                        ts1: now * 1000,
                        target_system: 0,
                        target_component: 0,
                    }),
                );
                let period = px4_timesync::REQUEST_PERIOD_US as i64;
                next_request = if now - next_request < period / 2 {
                    next_request + period
                } else {
                    now + period
                };
            }
            if now >= next_heartbeat {
                tx.send(
                    to,
                    &MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
                        custom_mode: 0,
                        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
                        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_PX4,
                        base_mode: apm::MavModeFlag::empty(),
                        system_status: apm::MavState::MAV_STATE_ACTIVE,
                        mavlink_version: 3,
                    }),
                );
                next_heartbeat = now + HEARTBEAT_US;
            }
        }
        let (n, from) = match socket.recv_from(&mut buf) {
            Ok(r) => r,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) =>
            {
                continue;
            }
            Err(e) => {
                return Err(io("receiving on the autopilot model's socket", &tlog_path)(
                    e,
                ));
            }
        };
        let now_us = clock.now_us();
        let wall_us = unix_us();
        peer = Some(from);
        let mut reader = mavlink::MavlinkReader::new(&buf[..n]);
        while let Ok(raw) = reader.read_any_raw_message::<MavMessage>() {
            let (bytes, version) = raw_bytes(&raw);
            tlog.write_all(&wall_us.to_be_bytes())
                .and_then(|()| tlog.write_all(bytes))
                .map_err(io("writing", &tlog_path))?;
            link.frames += 1;
            let Ok(msg) = MavMessage::parse(version, raw.message_id(), raw.payload()) else {
                continue;
            };
            match &msg {
                MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                    // `MavlinkTimesync::handle_message`: a request, answered with our clock.
                    tx.send(
                        from,
                        &MavMessage::TIMESYNC(apm::TIMESYNC_DATA {
                            tc1: now_us * 1000,
                            ts1: t.ts1,
                            target_system: raw.system_id() as u8,
                            target_component: raw.component_id(),
                        }),
                    );
                }
                MavMessage::TIMESYNC(t) => {
                    let was = timesync.converged();
                    timesync.update(now_us, t.tc1, t.ts1);
                    if !was && timesync.converged() {
                        link.converged_at_us = Some(now_us);
                    }
                }
                _ => {
                    let stamp = |usec: u64| timesync.sync_stamp(usec, now_us);
                    match px4_receiver::receive(&msg, stamp, &noise) {
                        Some(Ok(sample)) => link.ev.push(EvArrival {
                            arrival_us: now_us,
                            sent_usec: match &msg {
                                MavMessage::VISION_POSITION_ESTIMATE(m) => m.usec,
                                MavMessage::ODOMETRY(m) => m.time_usec,
                                _ => 0,
                            },
                            converged: timesync.converged(),
                            sample,
                        }),
                        Some(Err(why)) => {
                            let key = match why {
                                NotForEkf::Mocap => "mocap_topic",
                                NotForEkf::UnsupportedEstimator => "unsupported_estimator",
                                NotForEkf::NothingValid => "nothing_valid",
                            };
                            *link.not_for_ekf.entry(key.to_string()).or_default() += 1;
                        }
                        None => {}
                    }
                }
            }
        }
        tlog.flush().map_err(io("writing", &tlog_path))?;
    }
    link.offset_us = timesync.offset_us();
    link.timesync_resets = timesync.resets;
    Ok(link)
}
