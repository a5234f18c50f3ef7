//! Test fixtures shared by the geometry tests: the EuRoC stereo calibration as text (so tests of
//! parsing and of bad input need no data files).

use relocd_flight::geometry::calibration::{CameraCalibration, StereoCalibration};

/// EuRoC cam0/cam1 as shipped (V1_01), including OpenCV's `%YAML:1.0` first line.
pub const EUROC_CAM0: &str = "%YAML:1.0
# General sensor definitions.
camera_id: camera
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
";

pub const EUROC_CAM1: &str = "%YAML:1.0
T_BS:
  cols: 4
  rows: 4
  data: [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556,
         0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024,
        -0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [457.587, 456.134, 379.999, 255.238] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28368365,  0.07451284, -0.00010473, -3.55590700e-05]
";

pub fn euroc_stereo() -> StereoCalibration {
    let l = CameraCalibration::from_euroc_str(EUROC_CAM0, "cam0/sensor.yaml");
    let r = CameraCalibration::from_euroc_str(EUROC_CAM1, "cam1/sensor.yaml");
    match (l, r) {
        (Ok(l), Ok(r)) => StereoCalibration::new(l, r).unwrap_or_else(|e| panic!("{e}")),
        (l, r) => panic!("{l:?} {r:?}"),
    }
}
