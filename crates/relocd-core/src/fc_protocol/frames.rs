//! Frame conversion from the VIO's convention (ENU world, FLU body) to the autopilot's (NED
//! local frame, FRD body), as PX4 and ArduPilot expect for external vision input.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// NED←ENU: swaps x and y, negates z. It is its own inverse.
fn ned_from_enu() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}

/// FLU←FRD (and FRD←FLU): negates y and z.
fn flu_from_frd() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0))
}

/// A position or velocity vector from the ENU world frame to NED.
pub fn vector_ned_from_enu(v_enu: &Vector3<f64>) -> Vector3<f64> {
    ned_from_enu() * v_enu
}

/// The body attitude world←body from ENU/FLU to NED/FRD.
pub fn attitude_ned_frd_from_enu_flu(q_enu_flu: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let r = ned_from_enu() * q_enu_flu.to_rotation_matrix().matrix() * flu_from_frd();
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r))
}

/// Covariance diagonal (x, y, z, roll, pitch, yaw) from ENU/FLU to NED/FRD: the x/y and the
/// roll/pitch variances swap places (exact for a diagonal covariance).
pub fn covariance_diag_ned_from_enu(d: &[f32; 6]) -> [f32; 6] {
    [d[1], d[0], d[2], d[4], d[3], d[5]]
}

/// Indices of the diagonal inside MAVLink's 21-element upper-triangular 6×6 covariance.
pub const COVARIANCE_DIAGONAL_INDICES: [usize; 6] = [0, 6, 11, 15, 18, 20];

/// MAVLink covariance array from a diagonal. A diagonal with any element that is not a finite,
/// non-negative variance (NaN first element: not provided) goes out as MAVLink's "unknown",
/// NaN in the first element: PX4's EKF2 then uses `EKF2_EVP_NOISE` / `EKF2_EVA_NOISE`, and
/// ArduPilot `VISO_POS_M_NSE` / `VISO_YAW_M_NSE`, where a negative or infinite variance would
/// be taken as it is (PX4 floors it, ArduPilot takes its square root).
pub fn mavlink_covariance(diag: &[f32; 6]) -> [f32; 21] {
    let mut c = [0.0f32; 21];
    if !diag.iter().all(|v| v.is_finite() && *v >= 0.0) {
        c[0] = f32::NAN;
        return c;
    }
    for (k, &i) in COVARIANCE_DIAGONAL_INDICES.iter().enumerate() {
        c[i] = diag[k];
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_finite_non_negative_variances_go_out_and_anything_else_is_unknown() {
        let good = mavlink_covariance(&[1e-4, 2e-4, 3e-4, 1e-5, 2e-5, 3e-5]);
        assert_eq!(
            [good[0], good[6], good[11], good[15], good[18], good[20]],
            [1e-4, 2e-4, 3e-4, 1e-5, 2e-5, 3e-5]
        );
        for bad in [
            [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, f32::INFINITY, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, f32::NAN],
        ] {
            let c = mavlink_covariance(&bad);
            assert!(
                c[0].is_nan() && c[1..].iter().all(|v| *v == 0.0),
                "{bad:?} -> {c:?}"
            );
        }
    }

    #[test]
    fn position_enu_123_is_ned_21_minus3() {
        assert_eq!(
            vector_ned_from_enu(&Vector3::new(1.0, 2.0, 3.0)),
            Vector3::new(2.0, 1.0, -3.0)
        );
    }

    #[test]
    fn facing_east_in_enu_is_yaw_90_in_ned() {
        let q = attitude_ned_frd_from_enu_flu(&UnitQuaternion::identity());
        let (roll, pitch, yaw) = q.euler_angles();
        assert!(roll.abs() < 1e-12 && pitch.abs() < 1e-12);
        assert!((yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn facing_north_and_pitching_nose_up_keeps_the_sense() {
        // ENU yaw +90° (facing north), then nose up by 10° (FLU pitch is negative about +y_left).
        let q_enu = UnitQuaternion::from_euler_angles(0.0, -10f64.to_radians(), 90f64.to_radians());
        let (roll, pitch, yaw) = attitude_ned_frd_from_enu_flu(&q_enu).euler_angles();
        assert!(roll.abs() < 1e-9);
        assert!((pitch - 10f64.to_radians()).abs() < 1e-9, "pitch {pitch}");
        assert!(yaw.abs() < 1e-9, "yaw {yaw}");
    }
}
