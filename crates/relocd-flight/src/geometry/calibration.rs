//! Stereo camera calibration from EuRoC `sensor.yaml` files or a Kalibr `camchain.yaml`, and the
//! stereo rectification derived from it.
//!
//! Frames: the body frame `B` is the vehicle's IMU frame (EuRoC and Kalibr both use it); a
//! camera's sensor frame `S` is OpenCV's (x right, y down, z forward). `body_from_sensor` maps
//! points from `S` into `B` (EuRoC's `T_BS`). The rectification is computed once per
//! calibration (OpenCV `stereoRectify` + `initUndistortRectifyMap`), because remapping is then a
//! table lookup per image.

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use opencv::core::{Mat, Rect, Size};
use opencv::prelude::*;
use serde_norway::Value as Yaml;

#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("cannot read calibration file {file}: {source}")]
    Read {
        file: String,
        source: std::io::Error,
    },
    #[error("{file} is not valid YAML: {message}")]
    Syntax { file: String, message: String },
    #[error("{file}: {field}: {message}")]
    Field {
        file: String,
        field: String,
        message: String,
    },
    #[error("stereo calibration ({left} + {right}): {message}")]
    Stereo {
        left: String,
        right: String,
        message: String,
    },
    #[error("OpenCV failed while {stage}: {source}")]
    OpenCv {
        stage: &'static str,
        source: opencv::Error,
    },
}

/// One pinhole camera with radial-tangential distortion.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraCalibration {
    /// Where the calibration came from (file and camera), for error messages.
    pub source: String,
    pub width_px: u32,
    pub height_px: u32,
    /// `[fu, fv, cu, cv]` in pixels.
    pub intrinsics_px: [f64; 4],
    /// Radial-tangential coefficients `[k1, k2, p1, p2]` (OpenCV order).
    pub distortion: [f64; 4],
    /// Body ← sensor (EuRoC `T_BS`; the inverse of Kalibr's `T_cam_imu`).
    pub body_from_sensor: Isometry3<f64>,
}

/// The two cameras of a stereo pair; `left` is the reference camera (EuRoC `cam0`).
#[derive(Clone, Debug, PartialEq)]
pub struct StereoCalibration {
    pub left: CameraCalibration,
    pub right: CameraCalibration,
}

/// Rectified stereo geometry and the remap tables that produce it.
///
/// After rectification both images share the pinhole intrinsics `f_px, cx_px, cy_px` (no
/// distortion), rows are epipolar lines, and a point at depth `z` appears with disparity
/// `f_px * baseline_m / z`.
pub struct StereoRectification {
    /// The rectified left camera (what a keyframe's features are measured in).
    pub camera: RectifiedCamera,
    left_map: (Mat, Mat),
    right_map: (Mat, Mat),
}

/// A rectified left camera: pinhole, no distortion, and its stereo baseline.
#[derive(Clone, Debug, PartialEq)]
pub struct RectifiedCamera {
    pub width_px: u32,
    pub height_px: u32,
    pub f_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    /// Distance between the two rectified optical centres.
    pub baseline_m: f64,
    /// Body ← rectified left camera.
    pub body_from_cam: Isometry3<f64>,
}

fn remap(src: &impl opencv::core::ToInputArray, map: &(Mat, Mat)) -> Result<Mat, opencv::Error> {
    let mut dst = Mat::default();
    opencv::imgproc::remap(
        src,
        &mut dst,
        &map.0,
        &map.1,
        opencv::imgproc::INTER_LINEAR,
        opencv::core::BORDER_CONSTANT,
        opencv::core::Scalar::all(0.0),
    )?;
    Ok(dst)
}

impl std::fmt::Debug for StereoRectification {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StereoRectification")
            .field("camera", &self.camera)
            .finish_non_exhaustive()
    }
}

fn read_text(path: &Path) -> Result<String, CalibrationError> {
    relocd_core::util::text_file::read_text(path, relocd_core::util::text_file::CONFIG_MAX_BYTES)
        .map_err(|source| CalibrationError::Read {
            file: path.display().to_string(),
            source,
        })
}

/// Parses YAML that may begin with OpenCV's `%YAML:1.0` directive (not valid YAML 1.1/1.2: the
/// standard form is `%YAML 1.1`), which is dropped. OpenCV `!!opencv-matrix` tags are accepted
/// through [`untag`].
fn parse_yaml(text: &str, file: &str) -> Result<Yaml, CalibrationError> {
    let body: String = text
        .lines()
        .filter(|l| !l.trim_start().starts_with("%YAML"))
        .collect::<Vec<_>>()
        .join("\n");
    relocd_core::util::text_file::check_yaml_nesting(&body).map_err(|(line, what)| {
        CalibrationError::Syntax {
            file: file.to_string(),
            message: format!("line {line}: {what}"),
        }
    })?;
    serde_norway::from_str(&body).map_err(|e| CalibrationError::Syntax {
        file: file.to_string(),
        message: e.to_string(),
    })
}

fn untag(y: &Yaml) -> &Yaml {
    match y {
        Yaml::Tagged(t) => untag(&t.value),
        other => other,
    }
}

/// Field access with errors that name the file and the field.
struct Fields<'a> {
    file: &'a str,
    prefix: String,
    map: &'a serde_norway::Mapping,
}

impl<'a> Fields<'a> {
    fn new(file: &'a str, prefix: &str, y: &'a Yaml) -> Result<Self, CalibrationError> {
        match untag(y) {
            Yaml::Mapping(map) => Ok(Fields {
                file,
                prefix: prefix.to_string(),
                map,
            }),
            _ => Err(CalibrationError::Field {
                file: file.to_string(),
                field: if prefix.is_empty() {
                    "(top level)".to_string()
                } else {
                    prefix.to_string()
                },
                message: "expected a mapping".to_string(),
            }),
        }
    }

    fn path(&self, key: &str) -> String {
        if self.prefix.is_empty() {
            key.to_string()
        } else {
            format!("{}.{key}", self.prefix)
        }
    }

    fn err(&self, key: &str, message: impl Into<String>) -> CalibrationError {
        CalibrationError::Field {
            file: self.file.to_string(),
            field: self.path(key),
            message: message.into(),
        }
    }

    fn get(&self, key: &str) -> Result<&'a Yaml, CalibrationError> {
        self.map
            .get(key)
            .map(untag)
            .ok_or_else(|| self.err(key, "missing"))
    }

    fn opt_text(&self, key: &str) -> Result<Option<&'a str>, CalibrationError> {
        match self.map.get(key).map(untag) {
            None => Ok(None),
            Some(Yaml::String(s)) => Ok(Some(s.as_str())),
            Some(_) => Err(self.err(key, "expected text")),
        }
    }

    /// A flat list of numbers of exactly `n` entries.
    fn numbers(&self, key: &str, n: usize) -> Result<Vec<f64>, CalibrationError> {
        let y = self.get(key)?;
        let list = numbers_of(y).ok_or_else(|| self.err(key, "expected a list of numbers"))?;
        if list.len() != n {
            return Err(self.err(key, format!("expected {n} numbers, found {}", list.len())));
        }
        Ok(list)
    }

    fn number(&self, key: &str) -> Result<f64, CalibrationError> {
        match self.get(key)? {
            Yaml::Number(n) => n.as_f64().ok_or_else(|| self.err(key, "expected a number")),
            _ => Err(self.err(key, "expected a number")),
        }
    }

    fn fields(&self, key: &str) -> Result<Fields<'a>, CalibrationError> {
        Fields::new(self.file, &self.path(key), self.get(key)?)
    }
}

/// Numbers of a flat or nested (row-major) list.
fn numbers_of(y: &Yaml) -> Option<Vec<f64>> {
    match untag(y) {
        Yaml::Sequence(items) => {
            let mut out = Vec::new();
            for item in items {
                match untag(item) {
                    Yaml::Number(n) => out.push(n.as_f64()?),
                    Yaml::Sequence(_) => out.extend(numbers_of(item)?),
                    _ => return None,
                }
            }
            Some(out)
        }
        _ => None,
    }
}

/// A rigid transform from 16 row-major numbers; the rotation block must be orthonormal (to
/// 1e-3, the precision calibration files are printed with) and right-handed.
fn isometry_from_rows(
    m: &[f64],
    fields: &Fields<'_>,
    key: &str,
) -> Result<Isometry3<f64>, CalibrationError> {
    let m4 = Matrix4::from_row_slice(m);
    let r: Matrix3<f64> = m4.fixed_view::<3, 3>(0, 0).into_owned();
    let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
    if !m.iter().all(|x| x.is_finite()) || ortho > 1e-3 || r.determinant() <= 0.0 {
        return Err(fields.err(
            key,
            format!(
                "the 3x3 block is not a rotation (|R'R - I| = {ortho:.2e}, det = {:.3})",
                r.determinant()
            ),
        ));
    }
    let bottom = [m4[(3, 0)], m4[(3, 1)], m4[(3, 2)], m4[(3, 3)]];
    if bottom != [0.0, 0.0, 0.0, 1.0] {
        return Err(fields.err(
            key,
            format!("last row must be [0, 0, 0, 1], found {bottom:?}"),
        ));
    }
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Ok(Isometry3::from_parts(
        Translation3::new(m4[(0, 3)], m4[(1, 3)], m4[(2, 3)]),
        rot,
    ))
}

/// Intrinsics, distortion and resolution shared by both file formats.
fn camera_from_fields(
    f: &Fields<'_>,
    source: String,
    distortion_key: &str,
    body_from_sensor: Isometry3<f64>,
) -> Result<CameraCalibration, CalibrationError> {
    if let Some(model) = f.opt_text("camera_model")?
        && model != "pinhole"
    {
        return Err(f.err(
            "camera_model",
            format!("only pinhole is supported, found {model:?}"),
        ));
    }
    match f.opt_text("distortion_model")? {
        Some("radial-tangential" | "radtan") | None => {}
        Some(other) => {
            return Err(f.err(
                "distortion_model",
                format!("only radial-tangential (radtan) is supported, found {other:?}"),
            ));
        }
    }
    let res = f.numbers("resolution", 2)?;
    if res
        .iter()
        .any(|v| *v < 1.0 || v.fract() != 0.0 || *v > 65535.0)
    {
        return Err(f.err(
            "resolution",
            format!("expected two positive integers, found {res:?}"),
        ));
    }
    let k = f.numbers("intrinsics", 4)?;
    if k.iter().any(|v| !v.is_finite()) || k[0] <= 0.0 || k[1] <= 0.0 {
        return Err(f.err(
            "intrinsics",
            format!("expected [fu, fv, cu, cv] with fu, fv > 0, found {k:?}"),
        ));
    }
    let d = f.numbers(distortion_key, 4)?;
    if d.iter().any(|v| !v.is_finite()) {
        return Err(f.err(distortion_key, "coefficients must be finite"));
    }
    Ok(CameraCalibration {
        source,
        width_px: res[0] as u32,
        height_px: res[1] as u32,
        intrinsics_px: [k[0], k[1], k[2], k[3]],
        distortion: [d[0], d[1], d[2], d[3]],
        body_from_sensor,
    })
}

impl CameraCalibration {
    /// Reads an EuRoC (ASL) camera `sensor.yaml`.
    pub fn from_euroc_file(path: &Path) -> Result<Self, CalibrationError> {
        Self::from_euroc_str(&read_text(path)?, &path.display().to_string())
    }

    /// Parses the text of an EuRoC camera `sensor.yaml`; `file` names it in errors.
    pub fn from_euroc_str(text: &str, file: &str) -> Result<Self, CalibrationError> {
        let doc = parse_yaml(text, file)?;
        let f = Fields::new(file, "", &doc)?;
        let tbs = f.fields("T_BS")?;
        let (rows, cols) = (tbs.number("rows")?, tbs.number("cols")?);
        if rows != 4.0 || cols != 4.0 {
            return Err(tbs.err(
                "rows",
                format!("expected a 4x4 matrix, found {rows}x{cols}"),
            ));
        }
        let data = tbs.numbers("data", 16)?;
        let body_from_sensor = isometry_from_rows(&data, &tbs, "data")?;
        camera_from_fields(
            &f,
            file.to_string(),
            "distortion_coefficients",
            body_from_sensor,
        )
    }
}

impl StereoCalibration {
    /// Checks that two cameras form a usable stereo pair: same resolution and a baseline.
    pub fn new(
        left: CameraCalibration,
        right: CameraCalibration,
    ) -> Result<Self, CalibrationError> {
        let err = |message: String| CalibrationError::Stereo {
            left: left.source.clone(),
            right: right.source.clone(),
            message,
        };
        if (left.width_px, left.height_px) != (right.width_px, right.height_px) {
            return Err(err(format!(
                "resolutions differ: {}x{} vs {}x{}",
                left.width_px, left.height_px, right.width_px, right.height_px
            )));
        }
        let baseline = (left.body_from_sensor.translation.vector
            - right.body_from_sensor.translation.vector)
            .norm();
        if baseline < 1e-3 {
            return Err(err(format!(
                "baseline is {baseline} m; the cameras must be apart"
            )));
        }
        Ok(StereoCalibration { left, right })
    }

    /// Reads EuRoC `cam0/sensor.yaml` (left) and `cam1/sensor.yaml` (right).
    pub fn from_euroc_files(left: &Path, right: &Path) -> Result<Self, CalibrationError> {
        Self::new(
            CameraCalibration::from_euroc_file(left)?,
            CameraCalibration::from_euroc_file(right)?,
        )
    }

    /// The files [`StereoCalibration::load`] reads for `path`, each with its name relative to
    /// the calibration (`cam0/sensor.yaml`, or a Kalibr file's own name), so that a copy laid
    /// out by those names loads the same.
    pub fn source_files(path: &Path) -> Vec<(String, std::path::PathBuf)> {
        if !path.is_dir() {
            let name = path.file_name().map_or_else(
                || "camchain.yaml".into(),
                |n| n.to_string_lossy().into_owned(),
            );
            return vec![(name, path.to_path_buf())];
        }
        let mav0 = if path.join("mav0").is_dir() {
            path.join("mav0")
        } else {
            path.to_path_buf()
        };
        ["cam0/sensor.yaml", "cam1/sensor.yaml"]
            .iter()
            .map(|n| (n.to_string(), mav0.join(n)))
            .collect()
    }

    /// Reads the calibration `path` names: an EuRoC `mav0` folder (or the sequence folder
    /// holding it) with `cam0/sensor.yaml` and `cam1/sensor.yaml`, or a Kalibr camchain file.
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        if !path.is_dir() {
            return Self::from_kalibr_file(path);
        }
        let mav0 = if path.join("mav0").is_dir() {
            path.join("mav0")
        } else {
            path.to_path_buf()
        };
        Self::from_euroc_files(
            &mav0.join("cam0/sensor.yaml"),
            &mav0.join("cam1/sensor.yaml"),
        )
    }

    /// Reads a Kalibr `camchain.yaml` (or `camchain-imucam.yaml`): `cam0` is the left camera,
    /// `cam1` the right; `T_cam_imu` gives each camera's pose (body = IMU).
    pub fn from_kalibr_file(path: &Path) -> Result<Self, CalibrationError> {
        Self::from_kalibr_str(&read_text(path)?, &path.display().to_string())
    }

    /// Parses the text of a Kalibr camchain; `file` names it in errors.
    pub fn from_kalibr_str(text: &str, file: &str) -> Result<Self, CalibrationError> {
        let doc = parse_yaml(text, file)?;
        let top = Fields::new(file, "", &doc)?;
        let mut cams = Vec::with_capacity(2);
        for name in ["cam0", "cam1"] {
            let f = top.fields(name)?;
            let m = f.numbers("T_cam_imu", 16)?;
            let cam_from_imu = isometry_from_rows(&m, &f, "T_cam_imu")?;
            cams.push(camera_from_fields(
                &f,
                format!("{file} {name}"),
                "distortion_coeffs",
                cam_from_imu.inverse(),
            )?);
        }
        let right = cams.pop();
        let left = cams.pop();
        match (left, right) {
            (Some(l), Some(r)) => Self::new(l, r),
            _ => Err(top.err("cam0", "two cameras expected")),
        }
    }

    /// Right sensor ← left sensor.
    pub fn right_from_left(&self) -> Isometry3<f64> {
        self.right.body_from_sensor.inverse() * self.left.body_from_sensor
    }

    /// Computes the rectification (OpenCV `stereoRectify` with zero disparity at infinity and
    /// `alpha = 0`, so rectified images hold only valid pixels) and its remap tables.
    pub fn rectification(&self) -> Result<StereoRectification, CalibrationError> {
        let cv = |stage: &'static str| move |source| CalibrationError::OpenCv { stage, source };
        let size = Size::new(self.left.width_px as i32, self.left.height_px as i32);
        let k = |c: &CameraCalibration| {
            let [fu, fv, cu, cvv] = c.intrinsics_px;
            Mat::from_slice_2d(&[[fu, 0.0, cu], [0.0, fv, cvv], [0.0, 0.0, 1.0]])
        };
        let k1 = k(&self.left).map_err(cv("building the left camera matrix"))?;
        let k2 = k(&self.right).map_err(cv("building the right camera matrix"))?;
        let d1 = Mat::from_slice(&self.left.distortion)
            .map_err(cv("building distortion"))?
            .clone_pointee();
        let d2 = Mat::from_slice(&self.right.distortion)
            .map_err(cv("building distortion"))?
            .clone_pointee();
        let rl = self.right_from_left();
        let rm = rl.rotation.to_rotation_matrix();
        let r_rows: Vec<[f64; 3]> = (0..3)
            .map(|i| [rm[(i, 0)], rm[(i, 1)], rm[(i, 2)]])
            .collect();
        let r = Mat::from_slice_2d(&r_rows).map_err(cv("building R"))?;
        let tv = rl.translation.vector;
        let t = Mat::from_slice_2d(&[[tv.x], [tv.y], [tv.z]]).map_err(cv("building T"))?;
        let (mut r1, mut r2, mut p1, mut p2, mut q) = (
            Mat::default(),
            Mat::default(),
            Mat::default(),
            Mat::default(),
            Mat::default(),
        );
        let (mut roi1, mut roi2) = (Rect::default(), Rect::default());
        opencv::calib3d::stereo_rectify(
            &k1,
            &d1,
            &k2,
            &d2,
            size,
            &r,
            &t,
            &mut r1,
            &mut r2,
            &mut p1,
            &mut p2,
            &mut q,
            opencv::calib3d::CALIB_ZERO_DISPARITY,
            0.0,
            size,
            Some(&mut roi1),
            Some(&mut roi2),
        )
        .map_err(cv("computing stereoRectify"))?;
        let at = |m: &Mat, r: i32, c: i32| m.at_2d::<f64>(r, c).copied();
        let f_px = at(&p1, 0, 0).map_err(cv("reading P1"))?;
        let cx_px = at(&p1, 0, 2).map_err(cv("reading P1"))?;
        let cy_px = at(&p1, 1, 2).map_err(cv("reading P1"))?;
        let p2_tx = at(&p2, 0, 3).map_err(cv("reading P2"))?;
        let baseline_m = -p2_tx / f_px;
        if !(f_px.is_finite() && f_px > 0.0 && baseline_m.is_finite() && baseline_m > 0.0) {
            return Err(CalibrationError::Stereo {
                left: self.left.source.clone(),
                right: self.right.source.clone(),
                message: format!(
                    "rectification is degenerate (f = {f_px} px, baseline = {baseline_m} m); is the right camera to the right of the left one?"
                ),
            });
        }
        let mut r1m = Matrix3::zeros();
        for i in 0..3 {
            for j in 0..3 {
                r1m[(i, j)] = at(&r1, i as i32, j as i32).map_err(cv("reading R1"))?;
            }
        }
        // R1 maps left-sensor points into the rectified frame: rect = R1 * sensor.
        let sensor_r_rect =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r1m.transpose()));
        let body_from_rect = self.left.body_from_sensor
            * Isometry3::from_parts(Translation3::identity(), sensor_r_rect);
        let maps = |kk: &Mat, d: &Mat, rr: &Mat, p: &Mat| -> Result<(Mat, Mat), CalibrationError> {
            let (mut m1, mut m2) = (Mat::default(), Mat::default());
            opencv::calib3d::init_undistort_rectify_map(
                kk,
                d,
                rr,
                p,
                size,
                opencv::core::CV_16SC2,
                &mut m1,
                &mut m2,
            )
            .map_err(cv("computing the rectification maps"))?;
            Ok((m1, m2))
        };
        let left_map = maps(&k1, &d1, &r1, &p1)?;
        let right_map = maps(&k2, &d2, &r2, &p2)?;
        tracing::debug!(
            f_px,
            cx_px,
            cy_px,
            baseline_m,
            "stereo rectification computed"
        );
        Ok(StereoRectification {
            camera: RectifiedCamera {
                width_px: self.left.width_px,
                height_px: self.left.height_px,
                f_px,
                cx_px,
                cy_px,
                baseline_m,
                body_from_cam: body_from_rect,
            },
            left_map,
            right_map,
        })
    }
}

impl StereoRectification {
    /// Undistorts and rectifies a raw left/right pair (bilinear interpolation).
    pub fn rectify(
        &self,
        left: &impl opencv::core::ToInputArray,
        right: &impl opencv::core::ToInputArray,
    ) -> Result<(Mat, Mat), opencv::Error> {
        Ok((self.rectify_left(left)?, remap(right, &self.right_map)?))
    }

    /// The left image alone, rectified.
    pub fn rectify_left(
        &self,
        left: &impl opencv::core::ToInputArray,
    ) -> Result<Mat, opencv::Error> {
        remap(left, &self.left_map)
    }
}

/// `T_vio_body←calibration_body` from `camera.body_*`.
pub fn vio_body_from_calibration(c: &relocd_core::params::CameraParams) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(c.body_x_m, c.body_y_m, c.body_z_m),
        UnitQuaternion::from_euler_angles(
            c.body_roll_deg.to_radians(),
            c.body_pitch_deg.to_radians(),
            c.body_yaw_deg.to_radians(),
        ),
    )
}
