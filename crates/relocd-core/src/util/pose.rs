//! Poses from the flat arrays that messages and files carry.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// `a_from_b` from the position of b in a (m) and the orientation of b in a as a quaternion
/// `[x, y, z, w]` (normalised here).
pub fn pose_from_parts(position_m: [f64; 3], orientation_xyzw: [f64; 4]) -> Isometry3<f64> {
    let [x, y, z, w] = orientation_xyzw;
    Isometry3::from_parts(
        Translation3::from(position_m),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

/// The rotation by `yaw_rad` about z (up in ENU).
pub fn yaw_rotation(yaw_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_rad)
}
