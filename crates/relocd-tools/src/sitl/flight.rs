//! The rig's flight as poses at the camera times: waypoints turned into a smooth drone-like
//! path, or an EuRoC ground-truth trajectory moved into the room.
//!
//! The rig's body frame is EuRoC's IMU frame (x up, y right, z forward), so the EuRoC camera
//! extrinsics apply unchanged; waypoints describe the vehicle's FLU body and are converted.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use relocd_core::mission::{Mission, TrajectorySpec, Waypoint};
use relocd_core::trajectory::{self, StampedPose, TrajectoryError};

/// Time of the first frame, ns: a plausible UNIX time like EuRoC's stamps.
pub const FIRST_FRAME_NS: i64 = 1_700_000_000_000_000_000;

/// FLU vehicle body ← EuRoC IMU body: IMU x = up, y = right, z = forward.
pub fn flu_from_imu() -> Isometry3<f64> {
    let r = Matrix3::from_columns(&[
        Vector3::new(0.0, 0.0, 1.0),
        Vector3::new(0.0, -1.0, 0.0),
        Vector3::new(1.0, 0.0, 0.0),
    ]);
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    )
}

/// Cubic Hermite interpolation of a scalar track with Catmull-Rom tangents and zero tangents
/// at both ends (the vehicle starts and ends in a hover).
fn hermite(ts: &[f64], xs: &[f64], t: f64) -> f64 {
    let n = ts.len().min(xs.len());
    if n < 2 {
        return xs.first().copied().unwrap_or(0.0);
    }
    let t = t.clamp(ts[0], ts[n - 1]);
    let k = ts.windows(2).position(|w| t <= w[1]).unwrap_or(n - 2);
    let tangent = |i: usize| -> f64 {
        if i == 0 || i == n - 1 {
            0.0
        } else {
            (xs[i + 1] - xs[i - 1]) / (ts[i + 1] - ts[i - 1])
        }
    };
    let h = ts[k + 1] - ts[k];
    let s = (t - ts[k]) / h;
    let (s2, s3) = (s * s, s * s * s);
    (2.0 * s3 - 3.0 * s2 + 1.0) * xs[k]
        + (s3 - 2.0 * s2 + s) * h * tangent(k)
        + (-2.0 * s3 + 3.0 * s2) * xs[k + 1]
        + (s3 - s2) * h * tangent(k + 1)
}

/// The vehicle pose (FLU body in the room's ENU frame) along the waypoints at `t_s`.
pub fn waypoint_pose(w: &[Waypoint], t_s: f64) -> Isometry3<f64> {
    let ts: Vec<f64> = w.iter().map(|p| p.t_s).collect();
    // Unwrap the headings so the spline turns the short way.
    let mut yaw: Vec<f64> = Vec::with_capacity(w.len());
    for p in w {
        let y = p.yaw_deg.to_radians();
        let y = match yaw.last() {
            Some(&prev) => {
                prev + (y - prev + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
                    - std::f64::consts::PI
            }
            None => y,
        };
        yaw.push(y);
    }
    let axis = |i: usize| w.iter().map(|p| p.position_m[i]).collect::<Vec<_>>();
    let position = Vector3::new(
        hermite(&ts, &axis(0), t_s),
        hermite(&ts, &axis(1), t_s),
        hermite(&ts, &axis(2), t_s),
    );
    Isometry3::new(position, Vector3::z() * hermite(&ts, &yaw, t_s))
}

/// The rig body (EuRoC IMU frame) at every camera time of the mission.
pub fn body_poses(mission: &Mission) -> Result<Vec<StampedPose>, TrajectoryError> {
    let period_ns = (1e9 / mission.camera_rate_hz).round() as i64;
    let Some(spec) = &mission.trajectory else {
        return Err(TrajectoryError::Parse {
            file: mission.name.clone(),
            line: 0,
            message: "the mission has no trajectory to fly (it replays a recorded dataset)"
                .to_string(),
        });
    };
    match spec {
        TrajectorySpec::Waypoints(w) => {
            let duration = w.last().map(|p| p.t_s).unwrap_or(0.0);
            let frames = (duration * mission.camera_rate_hz).floor() as i64 + 1;
            Ok((0..frames)
                .map(|i| {
                    let t_s = i as f64 / mission.camera_rate_hz;
                    StampedPose {
                        t_ns: FIRST_FRAME_NS + i * period_ns,
                        world_from_body: waypoint_pose(w, t_s) * flu_from_imu(),
                    }
                })
                .collect())
        }
        TrajectorySpec::EurocGroundtruth {
            file,
            offset_m,
            duration_s,
        } => {
            let gt = trajectory::read_tum(file)?;
            let t0 = gt[0].t_ns;
            let end = gt[gt.len() - 1].t_ns;
            let end = duration_s.map_or(end, |d| end.min(t0 + (d * 1e9) as i64));
            let offset = Vector3::from(*offset_m);
            let mut out = Vec::new();
            let mut k = 0;
            let mut t = t0;
            while t <= end {
                while k + 2 < gt.len() && gt[k + 1].t_ns < t {
                    k += 1;
                }
                let (a, b) = (&gt[k], &gt[k + 1]);
                let s = ((t - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64).clamp(0.0, 1.0);
                let p = a
                    .world_from_body
                    .translation
                    .vector
                    .lerp(&b.world_from_body.translation.vector, s)
                    + offset;
                let q = a
                    .world_from_body
                    .rotation
                    .slerp(&b.world_from_body.rotation, s);
                out.push(StampedPose {
                    t_ns: FIRST_FRAME_NS + (t - t0),
                    world_from_body: Isometry3::from_parts(Translation3::from(p), q),
                });
                t += period_ns;
            }
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn waypoints_are_met_and_the_path_is_smooth() {
        let w = vec![
            Waypoint {
                t_s: 0.0,
                position_m: [1.0, 1.0, 1.0],
                yaw_deg: 170.0,
            },
            Waypoint {
                t_s: 2.0,
                position_m: [3.0, 1.0, 1.5],
                yaw_deg: -170.0,
            },
            Waypoint {
                t_s: 4.0,
                position_m: [3.0, 3.0, 1.5],
                yaw_deg: -100.0,
            },
        ];
        let p = waypoint_pose(&w, 2.0);
        assert!((p.translation.vector - Vector3::new(3.0, 1.0, 1.5)).norm() < 1e-12);
        // 170° to -170° is a 20° turn through 180°, not 340° the other way.
        let mid = waypoint_pose(&w, 1.0).rotation.euler_angles().2;
        assert!(mid.abs() > 2.9, "yaw at 1 s is {mid}");
        // No jumps between consecutive 20 Hz frames.
        for i in 0..80 {
            let (a, b) = (
                waypoint_pose(&w, i as f64 / 20.0),
                waypoint_pose(&w, (i + 1) as f64 / 20.0),
            );
            assert!((a.translation.vector - b.translation.vector).norm() < 0.1);
        }
    }

    #[test]
    fn imu_frame_looks_forward() {
        // The IMU z axis (the camera's viewing direction) is the vehicle's forward x axis.
        let z_in_flu = flu_from_imu().rotation * Vector3::z();
        assert!((z_in_flu - Vector3::x()).norm() < 1e-12);
        let x_in_flu = flu_from_imu().rotation * Vector3::x();
        assert!((x_in_flu - Vector3::z()).norm() < 1e-12);
    }
}
