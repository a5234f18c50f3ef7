//! The daemon, wired in one place: iceoryx2 input → validation → correction of the VIO pose →
//! the flight-controller link. The VIO→MAVLink path runs on its own thread and never waits on
//! image work.
//!
//! `reset_counter` steps exactly when the pose we send jumps for a reason of ours: a VIO
//! re-initialisation (new session id, hence a new world frame) or a new correction epoch (world
//! merged, or a correction change above `pose_graph.reset_jump_m` / `_deg`, decided by the
//! stage that publishes corrections).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavSeverity;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use tokio::sync::{mpsc, watch};

use crate::fc_link::{self, Event, LinkConfig, LinkInputs, LinkState, LinkStats, PoseOut};
use crate::ipc::{self, IpcError, Validator, VioSample};
use crate::params::Params;
use crate::pose_graph::{OutputDecision, output_decision};
use crate::worlds::{KidnapDetector, KidnapSignal, NewWorldCause, TrackingState};

/// The correction applied to the VIO pose of the current world: `T_ref←world`, and an epoch
/// that the publisher increments whenever applying the new correction makes the sent pose jump.
#[derive(Clone, Debug, PartialEq)]
pub struct Correction {
    pub t_ref_world: Isometry3<f64>,
    pub epoch: u32,
}

impl Default for Correction {
    fn default() -> Self {
        Correction {
            t_ref_world: Isometry3::identity(),
            epoch: 0,
        }
    }
}

/// Counters of the VIO path, printed in the shutdown summary.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct InputStats {
    pub vio_received: u64,
    pub vio_accepted: u64,
    pub keyframes_received: u64,
    pub keyframes_accepted: u64,
    pub dropped: std::collections::BTreeMap<&'static str, u64>,
    pub vio_sessions: u64,
    pub reset_counter: u8,
    pub kidnaps: u64,
    /// Samples not sent because the VIO had lost track (`mavlink.kidnap_output: stop`).
    pub poses_withheld: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("cannot start the VIO input thread: {0}")]
    Thread(std::io::Error),
}

/// Tracks what makes `reset_counter` step.
#[derive(Default)]
struct ResetTracker {
    session: Option<u32>,
    epoch: u32,
    counter: u8,
    sessions: u64,
}

impl ResetTracker {
    fn update(&mut self, session: u32, epoch: u32) -> u8 {
        if self.session.is_some_and(|s| s != session) {
            self.counter = self.counter.wrapping_add(1);
        }
        if self.session != Some(session) {
            self.sessions += 1;
        }
        if epoch != self.epoch {
            self.counter = self.counter.wrapping_add(1);
            self.epoch = epoch;
        }
        self.session = Some(session);
        self.counter
    }
}

/// Builds the pose to send from a validated VIO sample and the current correction.
pub fn corrected_pose(
    s: &VioSample,
    correction: &Correction,
    received: Instant,
    reset_counter: u8,
) -> PoseOut {
    let q = s.orientation_world_body_xyzw;
    let attitude = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
    let p = s.position_world_m;
    let t_world_body = Isometry3::from_parts(Translation3::new(p[0], p[1], p[2]), attitude);
    let t_ref_body = correction.t_ref_world * t_world_body;
    let v = Vector3::from(s.velocity_world_mps);
    PoseOut {
        received,
        position_enu_m: t_ref_body.translation.vector,
        attitude_enu_flu: t_ref_body.rotation,
        velocity_enu_mps: correction.t_ref_world.rotation * v,
        covariance_diag: s.pose_covariance_diag,
        reset_counter,
        quality_percent: 100,
    }
}

/// How long the input thread sleeps when no message is waiting. Bounded latency (well under the
/// 2 ms goal) at a few percent of a core.
const IDLE_POLL: Duration = Duration::from_micros(200);

/// How often the input thread removes the resources of dead iceoryx2 nodes.
const DEAD_NODE_CLEANUP: Duration = Duration::from_secs(2);

/// Everything the daemon needs to start.
pub struct DaemonConfig {
    pub params: Params,
    pub params_file: Option<PathBuf>,
}

/// Summary of a daemon run, printed on shutdown.
#[derive(Debug, serde::Serialize)]
pub struct RunSummary {
    pub input: InputStats,
    pub link: LinkStats,
}

/// Runs the daemon until `shutdown` becomes true.
pub async fn run_daemon(
    config: DaemonConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<RunSummary, PipelineError> {
    let params = config.params;
    let (params_tx, params_rx) = watch::channel(params.clone());
    let (pose_tx, pose_rx) = watch::channel::<Option<PoseOut>>(None);
    let (state_tx, state_rx) = watch::channel(LinkState::Standby);
    let (event_tx, event_rx) = mpsc::channel::<Event>(64);
    // The pose-graph stage will publish its corrections here once the image stages feed it
    // loops (end-to-end issue); until then every world keeps the identity correction.
    let (_correction_tx, correction_rx) = watch::channel(Correction::default());
    let link_shutdown = shutdown.clone();

    // The input thread must have its services before we report started.
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let input = {
        let stop = stop.clone();
        let params_rx = params_rx.clone();
        std::thread::Builder::new()
            .name("vio-input".to_string())
            .spawn(move || {
                input_thread(
                    params_rx,
                    correction_rx,
                    pose_tx,
                    state_tx,
                    event_tx,
                    stop,
                    ready_tx,
                )
            })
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
    let input_stats = tokio::task::spawn_blocking(move || input.join())
        .await
        .ok()
        .and_then(Result::ok)
        .unwrap_or_else(|| {
            tracing::error!("VIO input thread failed; its counters are lost");
            InputStats::default()
        });
    Ok(RunSummary {
        input: input_stats,
        link: link_stats,
    })
}

fn input_thread(
    params: watch::Receiver<Params>,
    corrections: watch::Receiver<Correction>,
    pose_tx: watch::Sender<Option<PoseOut>>,
    state_tx: watch::Sender<LinkState>,
    event_tx: mpsc::Sender<Event>,
    stop: Arc<AtomicBool>,
    ready: std::sync::mpsc::Sender<Result<(), IpcError>>,
) -> InputStats {
    let (vio_name, kf_name) = {
        let p = params.borrow();
        (p.ipc.vio_service.clone(), p.ipc.keyframe_service.clone())
    };
    let opened = (|| {
        let node = ipc::node()?;
        let vio = ipc::vio_service(&node, &vio_name)?;
        let kf = ipc::keyframe_service(&node, &kf_name)?;
        let vio_sub = vio
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::Port {
                what: "subscriber creation",
                service: vio_name.clone(),
                message: format!("{e:?}"),
            })?;
        let kf_sub = kf
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::Port {
                what: "subscriber creation",
                service: kf_name.clone(),
                message: format!("{e:?}"),
            })?;
        Ok((node, vio_sub, kf_sub))
    })();
    let (node, vio_sub, kf_sub) = match opened {
        Ok(x) => {
            let _ = ready.send(Ok(()));
            x
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return InputStats::default();
        }
    };

    let mut stats = InputStats::default();
    let mut validator = Validator::default();
    let mut resets = ResetTracker::default();
    let mut detector = KidnapDetector::new(&params.borrow().vio);
    let mut last_cleanup = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        if last_cleanup.elapsed() >= DEAD_NODE_CLEANUP {
            // A publisher that crashed leaves its port behind; removing it lets its restarted
            // self (or a C++ publisher that does no cleanup of its own) connect again.
            last_cleanup = Instant::now();
            let report = node.try_cleanup_dead_nodes();
            if report.cleanups > 0 {
                tracing::info!(
                    cleaned = report.cleanups,
                    "iceoryx2: removed dead publisher nodes"
                );
            }
        }
        let mut idle = true;
        loop {
            let sample = match vio_sub.receive() {
                Ok(Some(s)) => *s.payload(),
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "VIO receive failed");
                    break;
                }
            };
            idle = false;
            let received = Instant::now();
            stats.vio_received += 1;
            let max_speed = params.borrow().vio.max_speed_mps;
            let Ok(sample) = validator.vio(&sample, max_speed) else {
                continue;
            };
            stats.vio_accepted += 1;
            let signal = detector.update(
                sample.timestamp_ns as i64,
                u64::from(sample.session_id),
                sample.tracked_features,
            );
            match signal {
                Ok(Some(KidnapSignal::NewWorld { cause, .. })) => {
                    let (severity, text) = match cause {
                        NewWorldCause::FeatureCollapse {
                            features,
                            below_for_s,
                        } => {
                            stats.kidnaps += 1;
                            (
                                MavSeverity::MAV_SEVERITY_CRITICAL,
                                format!(
                                    "relocd: kidnap detected ({features} features for {below_for_s:.1} s)"
                                ),
                            )
                        }
                        NewWorldCause::SessionChange { to, .. } => (
                            MavSeverity::MAV_SEVERITY_WARNING,
                            format!("relocd: VIO re-initialised (session {to}), new world"),
                        ),
                        NewWorldCause::Start => (
                            MavSeverity::MAV_SEVERITY_INFO,
                            "relocd: first world".to_string(),
                        ),
                    };
                    tracing::warn!(%text, "world change");
                    let _ = event_tx.try_send(Event { severity, text });
                }
                Ok(Some(KidnapSignal::Recovered { .. })) => {
                    let _ = event_tx.try_send(Event {
                        severity: MavSeverity::MAV_SEVERITY_NOTICE,
                        text: "relocd: VIO tracking again".to_string(),
                    });
                }
                Ok(None) => {}
                // The validator already dropped samples that go back in time.
                Err(e) => tracing::debug!(error = %e, "kidnap detector"),
            }
            let correction = corrections.borrow().clone();
            let counter = resets.update(sample.session_id, correction.epoch);
            let tracking = detector.state();
            let policy = params.borrow().mavlink.kidnap_output;
            let link_state = match tracking {
                TrackingState::Tracking => LinkState::Active,
                TrackingState::Kidnapped => LinkState::Critical,
            };
            state_tx.send_if_modified(|s| {
                let changed = *s != link_state;
                *s = link_state;
                changed
            });
            let mut pose = corrected_pose(&sample, &correction, received, counter);
            match output_decision(tracking, policy) {
                OutputDecision::Send => {}
                OutputDecision::SendDegraded => pose.quality_percent = 1,
                OutputDecision::Withhold => {
                    stats.poses_withheld += 1;
                    continue;
                }
            }
            pose_tx.send_replace(Some(pose));
        }
        loop {
            match kf_sub.receive() {
                Ok(Some(kf)) => {
                    idle = false;
                    stats.keyframes_received += 1;
                    if validator
                        .keyframe(kf.user_header(), kf.payload().len())
                        .is_ok()
                    {
                        stats.keyframes_accepted += 1;
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "keyframe receive failed");
                    break;
                }
            }
        }
        if idle {
            std::thread::sleep(IDLE_POLL);
        }
    }
    stats.dropped = validator.dropped.clone();
    stats.vio_sessions = resets.sessions;
    stats.reset_counter = resets.counter;
    stats
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reset_counter_steps_on_session_change_and_epoch_only() {
        let mut r = ResetTracker::default();
        assert_eq!(r.update(1, 0), 0);
        assert_eq!(r.update(1, 0), 0);
        assert_eq!(r.update(2, 0), 1, "VIO re-initialised");
        assert_eq!(r.update(2, 0), 1);
        assert_eq!(r.update(2, 1), 2, "correction jump");
        assert_eq!(r.update(2, 1), 2);
        assert_eq!(r.sessions, 2);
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
        let c = Correction {
            t_ref_world: Isometry3::new(
                Vector3::new(0.0, 0.0, 2.0),
                Vector3::z() * std::f64::consts::FRAC_PI_2,
            ),
            epoch: 0,
        };
        let p = corrected_pose(&s, &c, Instant::now(), 0);
        assert!((p.position_enu_m - Vector3::new(0.0, 1.0, 2.0)).norm() < 1e-12);
        assert!((p.velocity_enu_mps - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
    }
}
