//! Calibration parsing (EuRoC `sensor.yaml` with its `%YAML:1.0` directive, Kalibr camchain),
//! clear errors for broken files, and the stereo rectification derived from it.

use std::path::Path;

use crate::geometry_support;

use geometry_support::{EUROC_CAM0, euroc_stereo};
use relocd_flight::geometry::calibration::{
    CalibrationError, CameraCalibration, StereoCalibration,
};

#[test]
fn euroc_sensor_yaml_with_opencv_directive_parses() {
    let cal = euroc_stereo();
    assert_eq!((cal.left.width_px, cal.left.height_px), (752, 480));
    assert_eq!(cal.left.intrinsics_px, [458.654, 457.296, 367.215, 248.375]);
    assert_eq!(cal.right.distortion[0], -0.28368365);
    // T_BS translation is carried over exactly.
    let t = cal.left.body_from_sensor.translation.vector;
    assert!((t.x + 0.0216401454975).abs() < 1e-12 && (t.y + 0.064676986768).abs() < 1e-12);
    // EuRoC's cameras sit about 11 cm apart along the body y axis.
    let baseline = cal.right_from_left().translation.vector.norm();
    assert!((baseline - 0.110).abs() < 0.002, "baseline {baseline} m");
}

#[test]
fn rectification_gives_a_horizontal_baseline_and_shared_intrinsics() {
    let rect = euroc_stereo()
        .rectification()
        .unwrap_or_else(|e| panic!("{e}"));
    assert!((rect.camera.baseline_m - 0.110).abs() < 0.002, "{rect:?}");
    assert!(
        rect.camera.f_px > 350.0 && rect.camera.f_px < 470.0,
        "{rect:?}"
    );
    assert!(
        (rect.camera.cx_px - 376.0).abs() < 40.0 && (rect.camera.cy_px - 240.0).abs() < 40.0,
        "{rect:?}"
    );
    // The rectified left camera stays close to cam0: its optical axis in the body frame is
    // within a couple of degrees of cam0's.
    let cam0 = euroc_stereo().left.body_from_sensor;
    let z_rect = rect.camera.body_from_cam.rotation * nalgebra::Vector3::z();
    let z_cam0 = cam0.rotation * nalgebra::Vector3::z();
    assert!(z_rect.angle(&z_cam0).to_degrees() < 3.0);
}

#[test]
fn kalibr_camchain_matches_the_euroc_files() {
    let euroc = euroc_stereo();
    let row = |m: nalgebra::Matrix4<f64>, i: usize| {
        format!(
            "[{}, {}, {}, {}]",
            m[(i, 0)],
            m[(i, 1)],
            m[(i, 2)],
            m[(i, 3)]
        )
    };
    let cam = |c: &CameraCalibration, name: &str| {
        let m = c.body_from_sensor.inverse().to_homogeneous();
        let k = c.intrinsics_px;
        let d = c.distortion;
        format!(
            "{name}:\n  T_cam_imu:\n  - {}\n  - {}\n  - {}\n  - {}\n  camera_model: pinhole\n  distortion_coeffs: [{}, {}, {}, {}]\n  distortion_model: radtan\n  intrinsics: [{}, {}, {}, {}]\n  resolution: [752, 480]\n  rostopic: /{name}/image_raw\n",
            row(m, 0),
            row(m, 1),
            row(m, 2),
            row(m, 3),
            d[0],
            d[1],
            d[2],
            d[3],
            k[0],
            k[1],
            k[2],
            k[3]
        )
    };
    let text = format!("{}{}", cam(&euroc.left, "cam0"), cam(&euroc.right, "cam1"));
    let kalibr = StereoCalibration::from_kalibr_str(&text, "camchain.yaml")
        .unwrap_or_else(|e| panic!("{e}\n{text}"));
    assert_eq!(kalibr.left.intrinsics_px, euroc.left.intrinsics_px);
    assert_eq!(kalibr.right.distortion, euroc.right.distortion);
    let d = kalibr.left.body_from_sensor.inverse() * euroc.left.body_from_sensor;
    assert!(d.translation.vector.norm() < 1e-9 && d.rotation.angle() < 1e-9);
}

fn field_error(text: &str) -> (String, String) {
    match CameraCalibration::from_euroc_str(text, "broken.yaml") {
        Err(CalibrationError::Field {
            file,
            field,
            message,
        }) => {
            assert_eq!(file, "broken.yaml");
            (field, message)
        }
        other => panic!("expected a field error, got {other:?}"),
    }
}

#[test]
fn broken_calibrations_name_the_field() {
    let (f, _) = field_error(&EUROC_CAM0.replace("T_BS:", "T_XX:"));
    assert_eq!(f, "T_BS");
    let (f, m) = field_error(&EUROC_CAM0.replace(
        "intrinsics: [458.654, 457.296, 367.215, 248.375]",
        "intrinsics: [458.654, 457.296, 367.215]",
    ));
    assert_eq!(f, "intrinsics");
    assert!(m.contains("expected 4 numbers, found 3"), "{m}");
    let (f, m) = field_error(&EUROC_CAM0.replace("radial-tangential", "equidistant"));
    assert_eq!(f, "distortion_model");
    assert!(m.contains("equidistant"), "{m}");
    // A T_BS whose rotation block is scaled is no rigid transform.
    let (f, m) = field_error(&EUROC_CAM0.replace(
        "data: [0.0148655429818, -0.999880929698",
        "data: [0.5148655429818, -0.999880929698",
    ));
    assert_eq!(f, "T_BS.data");
    assert!(m.contains("not a rotation"), "{m}");
    let (f, _) =
        field_error(&EUROC_CAM0.replace("resolution: [752, 480]", "resolution: [752.5, 480]"));
    assert_eq!(f, "resolution");
    assert!(matches!(
        CameraCalibration::from_euroc_str("%YAML:1.0\nT_BS: [unclosed", "bad.yaml"),
        Err(CalibrationError::Syntax { .. })
    ));
}

#[test]
fn missing_calibration_file_is_a_read_error_naming_it() {
    let missing = Path::new("/nonexistent/relocd/sensorLeft.yaml");
    match StereoCalibration::from_euroc_files(missing, missing) {
        Err(e @ CalibrationError::Read { .. }) => assert!(
            e.to_string()
                .contains("/nonexistent/relocd/sensorLeft.yaml"),
            "{e}"
        ),
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_stereo_pair_needs_equal_resolutions_and_a_baseline() {
    let cal = euroc_stereo();
    let mut small = cal.right.clone();
    small.width_px = 640;
    assert!(matches!(
        StereoCalibration::new(cal.left.clone(), small),
        Err(CalibrationError::Stereo { .. })
    ));
    assert!(matches!(
        StereoCalibration::new(cal.left.clone(), cal.left.clone()),
        Err(CalibrationError::Stereo { .. })
    ));
}
