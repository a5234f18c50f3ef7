//! The output side of the VIO path: what to send while the VIO is lost, the newest pose-graph
//! correction applied to each VIO sample, and when `reset_counter` steps.
//!
//! `reset_counter` steps exactly when the pose we send jumps for a reason of ours: a VIO
//! re-initialisation (new session id, hence a new world frame), a change of the frame the pose
//! is expressed in (a world joined an older one), or a correction change above
//! `pose_graph.reset_jump_m` / `_deg`. Several reasons on one sample make one step.

use std::path::PathBuf;
use std::time::Instant;

use nalgebra::{Isometry3, Vector3};

use crate::daemon::kidnap::TrackingState;
use crate::fc_link::PoseOut;
use crate::pose_graph::worlds::WorldId;
use crate::pose_graph::{Corrections, WorldCorrection};
use relocd_core::ipc::VioSample;
use relocd_core::params::{KidnapOutput, PoseGraphParams};
use relocd_core::util::pose::pose_from_parts;

/// Tracks what makes `reset_counter` step.
#[derive(Default)]
pub(super) struct ResetTracker {
    session: Option<u64>,
    pub(super) counter: u8,
    pub(super) steps_vio: u64,
    pub(super) steps_correction: u64,
    /// Where the counter is kept for the next daemon (`reset_counter` in the state folder).
    file: Option<PathBuf>,
}

impl ResetTracker {
    /// A tracker that continues the counter of the daemon that ran before (kept in `file`),
    /// one step on: the autopilot cannot know whether a new process sends in the old frame.
    pub(super) fn continued(file: PathBuf) -> Self {
        let before = match std::fs::read_to_string(&file) {
            Ok(t) => {
                let c = t.trim().parse::<u8>().ok();
                if c.is_none() {
                    tracing::warn!(file = %file.display(), "reset_counter file does not hold a number 0..255; starting at 0");
                }
                c
            }
            Err(_) => None,
        };
        let mut t = ResetTracker {
            counter: before.map_or(0, |c| c.wrapping_add(1)),
            file: Some(file),
            ..ResetTracker::default()
        };
        t.save();
        t
    }

    /// Writes the counter for the next daemon (replaced whole: a torn write is never read).
    fn save(&mut self) {
        let Some(file) = &self.file else { return };
        let tmp = file.with_extension("tmp");
        let r = std::fs::write(&tmp, format!("{}\n", self.counter))
            .and_then(|()| std::fs::rename(&tmp, file));
        if let Err(e) = r {
            tracing::warn!(file = %file.display(), error = %e, "reset_counter not saved; the next daemon may repeat it");
            self.file = None;
        }
    }

    /// The counter for a sent sample of `session` whose correction did (`jump`) or did not
    /// make the pose jump.
    pub(super) fn update(&mut self, session: u64, jump: bool) -> u8 {
        let new_session = self.session.is_some_and(|s| s != session);
        self.session = Some(session);
        if new_session {
            self.steps_vio += 1;
        } else if jump {
            self.steps_correction += 1;
        }
        if new_session || jump {
            self.counter = self.counter.wrapping_add(1);
            self.save();
        }
        self.counter
    }
}

/// Builds the pose to send from a validated VIO sample, `T_ref←world` of its world and the
/// counter.
pub fn corrected_pose(
    s: &VioSample,
    ref_from_world: &Isometry3<f64>,
    received: Instant,
    reset_counter: u8,
) -> PoseOut {
    let t_ref_body = ref_from_world * world_from_body(s);
    let v = Vector3::from(s.velocity_world_mps);
    PoseOut {
        received,
        vio_t_ns: s.timestamp_ns as i64,
        seq: 0,
        position_enu_m: t_ref_body.translation.vector,
        attitude_enu_flu: t_ref_body.rotation,
        velocity_enu_mps: ref_from_world.rotation * v,
        covariance_diag: s.pose_covariance_diag,
        reset_counter,
        quality_percent: 100,
    }
}

/// `T_world←body` of a VIO sample.
pub(super) fn world_from_body(s: &VioSample) -> Isometry3<f64> {
    pose_from_parts(s.position_world_m, s.orientation_world_body_xyzw)
}

/// A VIO pose mapped into its set's reference frame.
#[derive(Clone, Debug, PartialEq)]
pub struct CorrectedPose {
    pub reference: WorldId,
    /// `T_ref←body = T_ref←world · T_world←body`.
    pub ref_from_body: Isometry3<f64>,
    /// The output frame changed (another world or reference) or the correction moved the pose
    /// by more than `pose_graph.reset_jump_m` / `reset_jump_deg`: the MAVLink stage steps
    /// `reset_counter`.
    pub reset: bool,
}

/// What the output stage does with a corrected pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputDecision {
    Send,
    /// Send with the worst quality (`ODOMETRY.quality` 0 / large covariance) and let the
    /// autopilot weigh it down.
    SendDegraded,
    Withhold,
}

/// The kidnap policy (`mavlink.kidnap_output`) while the VIO has lost track. A world that is
/// not merged yet is still sent: the VIO re-initialised into it, the MAVLink stage stepped
/// `reset_counter` for it, and both autopilots re-anchor their vision fusion on that step.
/// While the features are collapsed, `stop` sends nothing: both EKFs then time the vision
/// source out, and without another position source PX4 (EKF2) and ArduPilot (EKF3) lose their
/// position estimate and run their failsafe (ArduPilot's `FS_EKF_ACTION`, PX4's position-loss
/// failsafe), the safe outcome for a vehicle that does not know where it is; `dead_reckon`
/// keeps sending the VIO's pose, degraded, for setups that would rather drift than fail safe.
pub fn output_decision(state: TrackingState, policy: KidnapOutput) -> OutputDecision {
    match (state, policy) {
        (TrackingState::Tracking, _) => OutputDecision::Send,
        (TrackingState::Kidnapped, KidnapOutput::Stop) => OutputDecision::Withhold,
        (TrackingState::Kidnapped, KidnapOutput::DeadReckon) => OutputDecision::SendDegraded,
    }
}

/// Applies the newest correction to VIO samples and tells the output stage when it jumped.
#[derive(Clone, Debug)]
pub struct PoseCorrector {
    reset_jump_m: f64,
    reset_jump_deg: f64,
    last: Option<(WorldId, WorldId, Isometry3<f64>)>,
}

impl PoseCorrector {
    pub fn new(params: &PoseGraphParams) -> Self {
        Self {
            reset_jump_m: params.reset_jump_m,
            reset_jump_deg: params.reset_jump_deg,
            last: None,
        }
    }

    /// Corrects a VIO sample of `world`. A world the corrections do not cover yet (created
    /// after the last update) is not tied to any other: it is its own reference, uncorrected,
    /// exactly what the solver publishes for it later, so its arrival there is no jump.
    pub fn correct(
        &mut self,
        corrections: &Corrections,
        world: WorldId,
        world_from_body: &Isometry3<f64>,
    ) -> CorrectedPose {
        let own = WorldCorrection {
            world,
            reference: world,
            ref_from_world: Isometry3::identity(),
        };
        let c = corrections.get(world).unwrap_or(&own);
        let ref_from_body = c.ref_from_world * world_from_body;
        let reset = match &self.last {
            None => false,
            Some((w, r, _)) if *w != world || *r != c.reference => true,
            Some((_, _, old)) => {
                let before = old * world_from_body;
                let moved_m = (ref_from_body.translation.vector - before.translation.vector).norm();
                let turned_deg = ref_from_body
                    .rotation
                    .angle_to(&before.rotation)
                    .to_degrees();
                moved_m > self.reset_jump_m || turned_deg > self.reset_jump_deg
            }
        };
        self.last = Some((world, c.reference, c.ref_from_world));
        CorrectedPose {
            reference: c.reference,
            ref_from_body,
            reset,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reset_counter_continues_one_step_on_from_the_daemon_before() {
        let dir = tempfile::tempdir().expect("tmp");
        let file = dir.path().join("reset_counter");
        let mut first = ResetTracker::continued(file.clone());
        assert_eq!(first.update(1, false), 0, "no daemon ran before");
        assert_eq!(first.update(2, false), 1);
        assert_eq!(first.update(2, true), 2);
        // A restarted daemon (even one killed without a word) starts one step on, so the
        // autopilot resets its vision source whatever frame the new process sends in.
        let mut second = ResetTracker::continued(file.clone());
        assert_eq!(second.update(2, false), 3);
        std::fs::write(&file, "255\n").expect("write");
        assert_eq!(
            ResetTracker::continued(file.clone()).update(1, false),
            0,
            "wraps"
        );
        std::fs::write(&file, "garbage").expect("write");
        assert_eq!(ResetTracker::continued(file).update(1, false), 0);
    }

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
