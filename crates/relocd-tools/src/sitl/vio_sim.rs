//! The VIO the replay publishes: one pose per camera frame, from ground truth with a seeded
//! drift model (or from a recorded estimate), losing track during the mission's kidnaps and
//! re-initialising after each in a new world frame with a new session id, as a real VIO does.
//!
//! Frames: ground truth and recorded VIO are poses of the IMU body (EuRoC's convention); the
//! published pose is the vehicle's FLU body ([`super::flight::flu_from_imu`]), as relocd expects.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::flight::flu_from_imu;
use relocd_core::mission::{Kidnap, VioSpec};
use relocd_core::trajectory::StampedPose;
use relocd_core::util::rng::SimRng;

/// One simulated VIO output at a camera frame.
#[derive(Clone, Debug, PartialEq)]
pub struct VioPose {
    pub t_ns: i64,
    /// Counts from 1; a new value after each kidnap.
    pub session: u32,
    pub tracked_features: u32,
    /// FLU body in the session's VIO world frame.
    pub world_from_body: Isometry3<f64>,
    pub velocity_world_mps: Vector3<f64>,
    /// Inside a kidnap window: images blanked, no features.
    pub kidnapped: bool,
}

/// Turns a drift rate in %-of-distance into the per-session drift direction's magnitude.
const PERCENT: f64 = 0.01;
/// How fast the direction of the position drift wanders: per metre, in units of the drift.
const DRIFT_DIRECTION_WALK_PER_M: f64 = 0.3;

/// Where the VIO poses come from.
pub enum VioSource<'a> {
    /// Simulate from ground truth (IMU body in the room) at each camera time.
    Simulated { truth: &'a [StampedPose] },
    /// A recorded estimate (IMU body in the VIO's frame), already at the camera times.
    Recorded { estimate: &'a [StampedPose] },
}

fn in_kidnap(kidnaps: &[Kidnap], t_s: f64) -> Option<usize> {
    kidnaps
        .iter()
        .position(|k| t_s >= k.start_s && t_s < k.end_s)
}

/// A fresh VIO frame: uniform yaw, origin offset within `max_offset_m` horizontally.
fn random_frame(rng: &mut SimRng, max_offset_m: f64) -> Isometry3<f64> {
    let yaw = rng.uniform() * std::f64::consts::TAU;
    let mut offset = || (2.0 * rng.uniform() - 1.0) * max_offset_m;
    Isometry3::from_parts(
        Translation3::new(offset(), offset(), 0.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
    )
}

/// The VIO's output at every frame time of `source`. `t0_ns` is the mission's time zero
/// (kidnap windows count from it).
pub fn simulate(
    source: VioSource<'_>,
    spec: &VioSpec,
    kidnaps: &[Kidnap],
    t0_ns: i64,
) -> Vec<VioPose> {
    let mut rng = SimRng::new(spec.seed ^ 0x5649_4f5f_5349_4d00);
    let imu_from_flu = flu_from_imu().inverse();
    let poses = match source {
        VioSource::Simulated { truth } | VioSource::Recorded { estimate: truth } => truth,
    };
    let simulate_drift = matches!(source, VioSource::Simulated { .. });
    let mut out: Vec<VioPose> = Vec::with_capacity(poses.len());
    let mut session = 1u32;
    // The first session starts in the frame the mission gives (the room's by default), as a
    // VIO initialised at take-off would; re-initialisations start somewhere else.
    let f = &spec.first_frame;
    let room_from_first = Isometry3::from_parts(
        Translation3::from(Vector3::from(f.origin_m)),
        UnitQuaternion::from_euler_angles(0.0, 0.0, f.yaw_deg.to_radians()),
    );
    let mut vio_from_room = room_from_first.inverse();
    let mut drift_direction = Vector3::zeros();
    let mut yaw_rate_rad_per_m = 0.0;
    let new_session_drift = |rng: &mut SimRng, dir: &mut Vector3<f64>, yaw: &mut f64| {
        *dir = Vector3::new(rng.normal(), rng.normal(), 0.3 * rng.normal()).normalize();
        *yaw = rng.normal() * spec.yaw_drift_deg_per_m.to_radians();
    };
    new_session_drift(&mut rng, &mut drift_direction, &mut yaw_rate_rad_per_m);
    let mut was_kidnapped = false;
    // The previous frame's true body pose in the room (none at a session start).
    let mut previous: Option<Isometry3<f64>> = None;
    for p in poses {
        let t_s = (p.t_ns - t0_ns) as f64 * 1e-9;
        let kidnapped = in_kidnap(kidnaps, t_s).is_some();
        if was_kidnapped && !kidnapped {
            session += 1;
            vio_from_room = random_frame(&mut rng, spec.reinit_offset_m);
            new_session_drift(&mut rng, &mut drift_direction, &mut yaw_rate_rad_per_m);
            previous = None;
        }
        was_kidnapped = kidnapped;
        let body = p.world_from_body * imu_from_flu;
        if simulate_drift && let Some(last_room) = &previous {
            // The drift grows with the distance travelled: a small translation along a slowly
            // wandering direction, and a yaw turn about the vehicle's current position (so the
            // pose stays continuous and only the path ahead bends).
            let step_m = (body.translation.vector - last_room.translation.vector).norm();
            let walk = Vector3::new(rng.normal(), rng.normal(), 0.3 * rng.normal());
            drift_direction =
                (drift_direction + walk * DRIFT_DIRECTION_WALK_PER_M * step_m.sqrt()).normalize();
            let shift = drift_direction * spec.drift_pct * PERCENT * step_m;
            let yaw = yaw_rate_rad_per_m * step_m;
            let here = body.translation.vector;
            let turn = Translation3::from(here)
                * UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)
                * Translation3::from(-here);
            vio_from_room = vio_from_room * Translation3::from(shift) * turn;
        }
        let world_from_body = vio_from_room * body;
        let velocity_world_mps = match out.last() {
            Some(prev) if prev.session == session && p.t_ns > prev.t_ns => {
                (world_from_body.translation.vector - prev.world_from_body.translation.vector)
                    / ((p.t_ns - prev.t_ns) as f64 * 1e-9)
            }
            _ => Vector3::zeros(),
        };
        previous = Some(body);
        out.push(VioPose {
            t_ns: p.t_ns,
            session,
            tracked_features: if kidnapped { 0 } else { spec.tracked_features },
            world_from_body,
            velocity_world_mps,
            kidnapped,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight_line(n: usize, step_m: f64) -> Vec<StampedPose> {
        (0..n)
            .map(|i| StampedPose {
                t_ns: i as i64 * 50_000_000,
                world_from_body: Isometry3::translation(i as f64 * step_m, 0.0, 1.0)
                    * flu_from_imu(),
            })
            .collect()
    }

    #[test]
    fn drift_is_about_the_requested_share_of_the_distance() {
        let truth = straight_line(2001, 0.05);
        let spec = VioSpec {
            yaw_drift_deg_per_m: 0.0,
            ..VioSpec::default()
        };
        let vio = simulate(VioSource::Simulated { truth: &truth }, &spec, &[], 0);
        let end = vio
            .last()
            .expect("poses")
            .world_from_body
            .translation
            .vector;
        let err = (end - Vector3::new(100.0, 0.0, 1.0)).norm();
        // 1 % of 100 m along a wandering direction: below 1 m, and not nothing.
        assert!(err > 0.2 && err <= 1.0 + 1e-9, "{err} m after 100 m");
        assert!(
            vio.iter()
                .all(|v| v.session == 1 && v.tracked_features == 150)
        );
    }

    #[test]
    fn kidnaps_blank_the_features_and_restart_in_a_new_frame() {
        let truth = straight_line(200, 0.02);
        let kidnaps = [Kidnap {
            start_s: 4.0,
            end_s: 5.0,
            restart: false,
            compact_map: false,
        }];
        let spec = VioSpec::default();
        let vio = simulate(VioSource::Simulated { truth: &truth }, &spec, &kidnaps, 0);
        let at = |t_s: f64| &vio[(t_s * 20.0).round() as usize];
        assert_eq!(at(3.9).session, 1);
        assert!(at(4.5).kidnapped && at(4.5).tracked_features == 0);
        assert_eq!(at(5.0).session, 2);
        assert_eq!(at(5.0).tracked_features, 150);
        // The new session's frame differs from the room's by a random yaw and offset.
        let jump = (at(5.0).world_from_body.translation.vector
            - at(4.95).world_from_body.translation.vector)
            .norm();
        assert!(
            jump > 0.1,
            "re-initialised frame moved the pose by {jump} m"
        );
        assert_eq!(at(5.0).velocity_world_mps, Vector3::zeros());
        // Deterministic for a seed.
        let again = simulate(VioSource::Simulated { truth: &truth }, &spec, &kidnaps, 0);
        assert_eq!(vio, again);
    }
}
