//! What PX4 makes of relocd's pose messages before EKF2 sees them, in two steps as PX4 has
//! them: `MavlinkReceiver::handle_message_vision_position_estimate` / `handle_message_odometry`
//! (`src/modules/mavlink/mavlink_receiver.cpp`) build a `vehicle_odometry` sample, and
//! `EKF2::UpdateExtVisionSample` (`src/modules/ekf2/EKF2.cpp`) turns it into the EKF's
//! external-vision sample, with the variance floors of `EKF2_EVP_NOISE`, `EKF2_EVA_NOISE` and
//! `EKF2_EVV_NOISE` (each group falls back to the floor when a reported variance is NaN or
//! `EKF2_EV_NOISE_MD` is 1).

use ekf2::types::ExtVisionSample;
use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use nalgebra::{Quaternion, UnitQuaternion};

/// `vehicle_odometry`'s frames (`msg/VehicleOdometry.msg`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum PoseFrame {
    Unknown,
    Ned,
    Frd,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum VelocityFrame {
    Unknown,
    Ned,
    Frd,
    BodyFrd,
}

/// A `vehicle_odometry` sample as the receiver publishes it on `vehicle_visual_odometry`.
#[derive(Clone, Copy, Debug)]
pub struct VehicleOdometry {
    pub timestamp_sample_us: i64,
    pose_frame: PoseFrame,
    position: [f32; 3],
    /// w, x, y, z.
    q: [f32; 4],
    velocity_frame: VelocityFrame,
    velocity: [f32; 3],
    position_variance: [f32; 3],
    orientation_variance: [f32; 3],
    velocity_variance: [f32; 3],
    pub reset_counter: u8,
    quality: i8,
}

/// Why a pose message did not reach EKF2.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NotForEkf {
    /// `estimator_type` MOCAP goes to `vehicle_mocap_odometry`, which EKF2 does not read.
    Mocap,
    /// Other estimator types are refused with "ODOMETRY: estimator_type %u unsupported".
    UnsupportedEstimator,
    /// Nothing usable: no finite position, velocity or valid attitude in a known frame.
    NothingValid,
}

const NAN3: [f32; 3] = [f32::NAN; 3];

fn finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// `handle_message_vision_position_estimate`; `timestamp_sample_us` is `sync_stamp(usec)`.
fn from_vision_position_estimate(
    m: &apm::VISION_POSITION_ESTIMATE_DATA,
    timestamp_sample_us: i64,
) -> VehicleOdometry {
    // PX4's `Quatf(Eulerf(roll, pitch, yaw))` is the 3-2-1 sequence, as nalgebra's.
    let q = UnitQuaternion::from_euler_angles(m.roll, m.pitch, m.yaw);
    let c = &m.covariance;
    VehicleOdometry {
        timestamp_sample_us,
        pose_frame: PoseFrame::Ned,
        position: [m.x, m.y, m.z],
        q: [q.w, q.i, q.j, q.k],
        velocity_frame: VelocityFrame::Unknown,
        velocity: NAN3,
        position_variance: [c[0], c[6], c[11]],
        orientation_variance: [c[15], c[18], c[20]],
        velocity_variance: NAN3,
        reset_counter: m.reset_counter,
        // The message has no quality field: PX4 leaves it 0.
        quality: 0,
    }
}

/// `handle_message_odometry`.
fn from_odometry(
    m: &apm::ODOMETRY_DATA,
    timestamp_sample_us: i64,
) -> Result<VehicleOdometry, NotForEkf> {
    use apm::MavEstimatorType as E;
    use apm::MavFrame as F;
    match m.estimator_type {
        E::MAV_ESTIMATOR_TYPE_UNKNOWN
        | E::MAV_ESTIMATOR_TYPE_NAIVE
        | E::MAV_ESTIMATOR_TYPE_VISION
        | E::MAV_ESTIMATOR_TYPE_VIO => {}
        E::MAV_ESTIMATOR_TYPE_MOCAP => return Err(NotForEkf::Mocap),
        _ => return Err(NotForEkf::UnsupportedEstimator),
    }
    let naive = m.estimator_type == E::MAV_ESTIMATOR_TYPE_NAIVE;
    let (x, y, z) = (m.x, m.y, m.z);
    let (pose_frame, position) = if finite(&[x, y, z]) {
        match m.frame_id {
            F::MAV_FRAME_LOCAL_NED => (PoseFrame::Ned, [x, y, z]),
            F::MAV_FRAME_LOCAL_ENU => (PoseFrame::Ned, [y, x, -z]),
            F::MAV_FRAME_LOCAL_FRD => (PoseFrame::Frd, [x, y, z]),
            F::MAV_FRAME_LOCAL_FLU => (PoseFrame::Frd, [x, -y, -z]),
            _ => (PoseFrame::Unknown, NAN3),
        }
    } else {
        (PoseFrame::Unknown, NAN3)
    };
    let c = &m.pose_covariance;
    let position_variance = match (pose_frame, naive, m.frame_id) {
        (PoseFrame::Unknown, _, _) | (_, true, _) => NAN3,
        (_, _, F::MAV_FRAME_LOCAL_ENU) => [c[6], c[0], c[11]],
        _ => [c[0], c[6], c[11]],
    };
    // The quaternion is taken as sent, also for ENU/FLU frames (a TODO in PX4).
    let q = if finite(&m.q) { m.q } else { [f32::NAN; 4] };
    let orientation_variance = if naive { NAN3 } else { [c[15], c[18], c[20]] };
    let (vx, vy, vz) = (m.vx, m.vy, m.vz);
    // PX4 still takes the BODY_NED names that MAVLink deprecated in favour of BODY_FRD.
    #[allow(deprecated)]
    let (velocity_frame, velocity) = if finite(&[vx, vy, vz]) {
        match m.child_frame_id {
            F::MAV_FRAME_LOCAL_NED => (VelocityFrame::Ned, [vx, vy, vz]),
            F::MAV_FRAME_LOCAL_ENU => (VelocityFrame::Ned, [vy, vx, -vz]),
            F::MAV_FRAME_LOCAL_FRD => (VelocityFrame::Frd, [vx, vy, vz]),
            F::MAV_FRAME_LOCAL_FLU => (VelocityFrame::Frd, [vx, -vy, -vz]),
            F::MAV_FRAME_BODY_NED | F::MAV_FRAME_BODY_OFFSET_NED | F::MAV_FRAME_BODY_FRD => {
                (VelocityFrame::BodyFrd, [vx, vy, vz])
            }
            _ => (VelocityFrame::Unknown, NAN3),
        }
    } else {
        (VelocityFrame::Unknown, NAN3)
    };
    let v = &m.velocity_covariance;
    let velocity_variance = match (naive, m.child_frame_id) {
        (true, _) => NAN3,
        (_, F::MAV_FRAME_LOCAL_ENU) => [v[6], v[0], v[11]],
        _ => [v[0], v[6], v[11]],
    };
    Ok(VehicleOdometry {
        timestamp_sample_us,
        pose_frame,
        position,
        q,
        velocity_frame,
        velocity,
        position_variance,
        orientation_variance,
        velocity_variance,
        reset_counter: m.reset_counter,
        quality: m.quality,
    })
}

/// EKF2's external-vision parameters that shape a sample (PX4 defaults in [`Default`]).
#[derive(Clone, Copy, Debug)]
pub struct EvNoise {
    /// `EKF2_EVP_NOISE` (m), `EKF2_EVA_NOISE` (rad), `EKF2_EVV_NOISE` (m/s).
    pub position_m: f32,
    pub attitude_rad: f32,
    pub velocity_mps: f32,
    /// `EKF2_EV_NOISE_MD`: 0 takes the message's variances (floored), 1 the parameters only.
    pub noise_mode: i32,
}

impl Default for EvNoise {
    fn default() -> Self {
        EvNoise {
            position_m: 0.1,
            attitude_rad: 0.1,
            velocity_mps: 0.1,
            noise_mode: 0,
        }
    }
}

/// One group's variances: the reported ones floored at noise², or noise² alone.
fn floored(reported: [f32; 3], noise: f32, mode: i32) -> [f32; 3] {
    let n = noise * noise;
    if mode == 0 && finite(&reported) {
        reported.map(|r| r.max(n))
    } else {
        [n; 3]
    }
}

/// `EKF2::UpdateExtVisionSample`: the EKF's sample, or nothing when no part of it is usable.
pub fn ext_vision_sample(o: &VehicleOdometry, noise: &EvNoise) -> Option<ExtVisionSample> {
    use ekf2::types::{PositionFrame as P, VelocityFrame as V};
    let mut s = ExtVisionSample {
        time_us: o.timestamp_sample_us.max(0) as u64,
        pos: NAN3,
        quat: [f32::NAN; 4],
        vel: NAN3,
        pos_var: NAN3,
        ang_var: NAN3,
        vel_var: NAN3,
        pos_frame: P::LocalFrameFrd as u8,
        vel_frame: V::BodyFrameFrd as u8,
        reset_counter: o.reset_counter,
        quality: o.quality,
    };
    let velocity_frame = match o.velocity_frame {
        VelocityFrame::Ned => Some(V::LocalFrameNed),
        VelocityFrame::Frd => Some(V::LocalFrameFrd),
        VelocityFrame::BodyFrd => Some(V::BodyFrameFrd),
        VelocityFrame::Unknown => None,
    };
    let velocity_valid = finite(&o.velocity) && velocity_frame.is_some();
    if let (true, Some(f)) = (velocity_valid, velocity_frame) {
        s.vel = o.velocity;
        s.vel_frame = f as u8;
        s.vel_var = floored(o.velocity_variance, noise.velocity_mps, noise.noise_mode);
    }
    let pose_frame = match o.pose_frame {
        PoseFrame::Ned => Some(P::LocalFrameNed),
        PoseFrame::Frd => Some(P::LocalFrameFrd),
        PoseFrame::Unknown => None,
    };
    let position_valid = finite(&o.position) && pose_frame.is_some();
    if let (true, Some(f)) = (position_valid, pose_frame) {
        s.pos = o.position;
        s.pos_frame = f as u8;
        s.pos_var = floored(o.position_variance, noise.position_m, noise.noise_mode);
    }
    let q = o.q;
    let norm = q.iter().map(|x| x * x).sum::<f32>().sqrt();
    let attitude_valid = finite(&q)
        && q.iter().any(|x| *x != 0.0)
        && q.iter().all(|x| x.abs() <= 1.0 + 1e-5)
        && (1.0 - norm).abs() <= 1e-5;
    if attitude_valid {
        let u = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
        s.quat = [u.w, u.i, u.j, u.k];
        s.ang_var = floored(o.orientation_variance, noise.attitude_rad, noise.noise_mode);
    }
    (velocity_valid || position_valid || attitude_valid).then_some(s)
}

/// A pose message as PX4 takes it: the EKF's sample, or why there is none.
pub fn receive(
    msg: &MavMessage,
    sync_stamp: impl Fn(u64) -> i64,
    noise: &EvNoise,
) -> Option<Result<ExtVisionSample, NotForEkf>> {
    let odometry = match msg {
        MavMessage::VISION_POSITION_ESTIMATE(m) => {
            Ok(from_vision_position_estimate(m, sync_stamp(m.usec)))
        }
        MavMessage::ODOMETRY(m) => from_odometry(m, sync_stamp(m.time_usec)),
        _ => return None,
    };
    Some(odometry.and_then(|o| ext_vision_sample(&o, noise).ok_or(NotForEkf::NothingValid)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn odometry(frame: apm::MavFrame, cov: [f32; 21]) -> MavMessage {
        MavMessage::ODOMETRY(apm::ODOMETRY_DATA {
            time_usec: 1_000,
            x: 1.0,
            y: 2.0,
            z: -3.0,
            q: [1.0, 0.0, 0.0, 0.0],
            vx: f32::NAN,
            vy: f32::NAN,
            vz: f32::NAN,
            pose_covariance: cov,
            frame_id: frame,
            child_frame_id: apm::MavFrame::MAV_FRAME_BODY_FRD,
            estimator_type: apm::MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO,
            quality: 80,
            ..Default::default()
        })
    }

    #[test]
    fn variances_are_floored_per_group_and_nan_falls_back_to_the_parameter() {
        let mut cov = [0.0f32; 21];
        (cov[0], cov[6], cov[11]) = (1e-4, 0.04, 1e-4);
        (cov[15], cov[18], cov[20]) = (f32::NAN, 1e-4, 1e-4);
        let noise = EvNoise::default();
        let s = receive(
            &odometry(apm::MavFrame::MAV_FRAME_LOCAL_FRD, cov),
            |u| u as i64 + 7,
            &noise,
        );
        let s = s
            .and_then(Result::ok)
            .map(|s| (s.time_us, s.pos_var, s.ang_var, s.pos_frame, s.quality));
        let (t, pos_var, ang_var, frame, quality) = s.unwrap_or_default();
        assert_eq!(t, 1_007);
        assert_eq!(pos_var, [0.010000001, 0.04, 0.010000001]);
        assert_eq!(
            ang_var, [0.010000001; 3],
            "one NaN: the whole group at EKF2_EVA_NOISE²"
        );
        assert_eq!(frame, ekf2::types::PositionFrame::LocalFrameFrd as u8);
        assert_eq!(quality, 80);
    }

    #[test]
    fn an_unsupported_frame_loses_the_position_and_mocap_never_reaches_the_ekf() {
        let noise = EvNoise::default();
        let s = receive(
            &odometry(apm::MavFrame::MAV_FRAME_GLOBAL, [0.0; 21]),
            |u| u as i64,
            &noise,
        );
        let s = s.and_then(Result::ok);
        assert!(
            s.is_some_and(|s| s.pos[0].is_nan() && s.quat[0] == 1.0),
            "attitude only"
        );
        let MavMessage::ODOMETRY(mut m) = odometry(apm::MavFrame::MAV_FRAME_LOCAL_NED, [0.0; 21])
        else {
            return;
        };
        m.estimator_type = apm::MavEstimatorType::MAV_ESTIMATOR_TYPE_MOCAP;
        let r = receive(&MavMessage::ODOMETRY(m), |u| u as i64, &noise);
        assert_eq!(r.map(|r| r.err()), Some(Some(NotForEkf::Mocap)));
    }
}
