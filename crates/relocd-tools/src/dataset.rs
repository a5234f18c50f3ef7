//! Datasets on disk in the EuRoC MAV "ASL" folder layout, written by the synthetic renderer so
//! that one reader serves rendered and real sequences. Poses are `world_from_body`; time is ns.
//!
//! Layout (Burri et al., IJRR 2016): `mav0/camN/data.csv` (`timestamp [ns],filename`) with the
//! images in `mav0/camN/data/`, and `mav0/state_groundtruth_estimate0/data.csv` (17 columns:
//! time ns, position xyz m, quaternion wxyz, velocity, gyro and accelerometer biases); the body
//! is the IMU frame.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

use relocd_core::trajectory::StampedPose;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("cannot read {file}: {source}")]
    Read {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {file}: {source}")]
    Write {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Layout { path: PathBuf, message: String },
    #[error("{file}: line {line}: {message}")]
    Parse {
        file: PathBuf,
        line: usize,
        message: String,
    },
}

/// A pinhole camera of an EuRoC-layout rig.
#[derive(Clone, Debug)]
pub struct CameraInfo {
    pub width: u32,
    pub height: u32,
    /// fu, fv, cu, cv in pixels.
    pub intrinsics: [f64; 4],
    /// Radial-tangential k1, k2, p1, p2.
    pub distortion: [f64; 4],
    /// body←sensor.
    pub t_bs: Isometry3<f64>,
    pub rate_hz: f64,
}

/// Writes files in the EuRoC ASL layout under `root/mav0/`.
pub struct AslWriter {
    mav0: PathBuf,
}

fn write_file(path: &Path, text: &str) -> Result<(), DatasetError> {
    std::fs::write(path, text).map_err(|source| DatasetError::Write {
        file: path.to_path_buf(),
        source,
    })
}

fn mkdir(path: &Path) -> Result<(), DatasetError> {
    std::fs::create_dir_all(path).map_err(|source| DatasetError::Write {
        file: path.to_path_buf(),
        source,
    })
}

impl AslWriter {
    pub fn create(root: &Path, cameras: &[CameraInfo]) -> Result<AslWriter, DatasetError> {
        let mav0 = root.join("mav0");
        mkdir(&mav0.join("state_groundtruth_estimate0"))?;
        write_file(
            &mav0.join("body.yaml"),
            "%YAML:1.0\ncomment: relocd synthetic stereo rig (EuRoC cam0/cam1 geometry)\n",
        )?;
        for (i, cam) in cameras.iter().enumerate() {
            let dir = mav0.join(format!("cam{i}"));
            mkdir(&dir.join("data"))?;
            write_file(&dir.join("sensor.yaml"), &sensor_yaml(i, cam))?;
            write_file(&dir.join("data.csv"), "#timestamp [ns],filename\n")?;
        }
        Ok(AslWriter { mav0 })
    }

    /// Path of camera `cam`'s image at `t_ns`.
    pub fn image_path(&self, cam: usize, t_ns: i64) -> PathBuf {
        self.mav0
            .join(format!("cam{cam}"))
            .join("data")
            .join(format!("{t_ns}.png"))
    }

    /// Writes the image index of a camera (one line per frame, in time order).
    pub fn write_index(&self, cam: usize, stamps_ns: &[i64]) -> Result<(), DatasetError> {
        let mut s = String::from("#timestamp [ns],filename\n");
        for t in stamps_ns {
            let _ = writeln!(s, "{t},{t}.png");
        }
        write_file(&self.mav0.join(format!("cam{cam}")).join("data.csv"), &s)
    }

    /// Writes `state_groundtruth_estimate0/data.csv` (17 columns; biases zero). Velocities are
    /// central differences of the positions.
    pub fn write_groundtruth(&self, poses: &[StampedPose]) -> Result<(), DatasetError> {
        let mut s = String::from(
            "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n",
        );
        for (i, p) in poses.iter().enumerate() {
            let (a, b) = (
                &poses[i.saturating_sub(1)],
                &poses[(i + 1).min(poses.len() - 1)],
            );
            let dt = (b.t_ns - a.t_ns) as f64 * 1e-9;
            let v = if dt > 0.0 {
                (b.world_from_body.translation.vector - a.world_from_body.translation.vector) / dt
            } else {
                Vector3::zeros()
            };
            let t = p.world_from_body.translation.vector;
            let q = p.world_from_body.rotation.coords;
            let _ = writeln!(
                s,
                "{},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},0,0,0,0,0,0",
                p.t_ns, t.x, t.y, t.z, q.w, q.x, q.y, q.z, v.x, v.y, v.z
            );
        }
        write_file(
            &self
                .mav0
                .join("state_groundtruth_estimate0")
                .join("data.csv"),
            &s,
        )
    }
}

/// A camera's `sensor.yaml` as EuRoC writes it, `%YAML:1.0` directive included.
fn sensor_yaml(index: usize, cam: &CameraInfo) -> String {
    let m = cam.t_bs.to_homogeneous();
    let row = |r: usize| {
        (0..4)
            .map(|c| format!("{:.12}", m[(r, c)]))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let [fu, fv, cu, cv] = cam.intrinsics;
    let [k1, k2, p1, p2] = cam.distortion;
    format!(
        "%YAML:1.0\n# General sensor definitions.\nsensor_type: camera\ncomment: relocd synthetic cam{index}\n\n\
         # Sensor extrinsics wrt. the body-frame.\nT_BS:\n  cols: 4\n  rows: 4\n  data: [{},\n         {},\n         {},\n         {}]\n\n\
         # Camera specific definitions.\nrate_hz: {}\nresolution: [{}, {}]\ncamera_model: pinhole\n\
         intrinsics: [{fu}, {fv}, {cu}, {cv}] #fu, fv, cu, cv\ndistortion_model: radial-tangential\n\
         distortion_coefficients: [{k1}, {k2}, {p1}, {p2}]\n",
        row(0),
        row(1),
        row(2),
        row(3),
        cam.rate_hz,
        cam.width,
        cam.height
    )
}

/// Columns of an EuRoC `state_groundtruth_estimate0/data.csv` line.
const GROUNDTRUTH_COLUMNS: usize = 17;

/// Ground-truth poses further apart than this are not interpolated (a gap in the recording).
pub const GROUNDTRUTH_MAX_GAP_NS: i64 = 100_000_000;

/// One image of a camera's `data.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct AslFrame {
    pub t_ns: i64,
    pub image: PathBuf,
}

/// Ground truth `world_from_body` in time order, interpolated between samples.
#[derive(Clone, Debug)]
pub struct GroundTruth {
    pub poses: Vec<StampedPose>,
}

impl GroundTruth {
    /// `world_from_body` at `t_ns` (linear in position, slerp in rotation); `None` outside the
    /// recording or across a gap of more than [`GROUNDTRUTH_MAX_GAP_NS`].
    pub fn at(&self, t_ns: i64) -> Option<Isometry3<f64>> {
        let i = self.poses.partition_point(|p| p.t_ns <= t_ns);
        let a = self.poses.get(i.checked_sub(1)?)?;
        if a.t_ns == t_ns {
            return Some(a.world_from_body);
        }
        let b = self.poses.get(i)?;
        if b.t_ns - a.t_ns > GROUNDTRUTH_MAX_GAP_NS {
            return None;
        }
        let s = (t_ns - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
        Some(a.world_from_body.lerp_slerp(&b.world_from_body, s))
    }
}

/// Reads a sequence in the EuRoC ASL layout under `root/mav0/`.
pub struct AslReader {
    mav0: PathBuf,
}

fn read_file(path: &Path) -> Result<String, DatasetError> {
    relocd_core::util::text_file::read_text(path, relocd_core::util::text_file::TABLE_MAX_BYTES)
        .map_err(|source| DatasetError::Read {
            file: path.to_path_buf(),
            source,
        })
}

/// The data lines of a csv: 1-based line number and comma-separated, trimmed fields; `#` lines
/// (the header) and blank lines are skipped.
fn csv_rows(text: &str) -> impl Iterator<Item = (usize, Vec<&str>)> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
        .map(|(n, l)| (n + 1, l.split(',').map(str::trim).collect()))
}

impl AslReader {
    /// A reader of `root/mav0`; fails when that folder does not exist.
    pub fn open(root: &Path) -> Result<AslReader, DatasetError> {
        let mav0 = root.join("mav0");
        if !mav0.is_dir() {
            return Err(DatasetError::Layout {
                path: mav0,
                message: "no such folder; expected an EuRoC ASL sequence (mav0/cam0/data.csv, ...)"
                    .to_string(),
            });
        }
        Ok(AslReader { mav0 })
    }

    /// `mav0/cam<cam>/sensor.yaml`.
    pub fn sensor_yaml(&self, cam: usize) -> PathBuf {
        self.mav0.join(format!("cam{cam}")).join("sensor.yaml")
    }

    /// The frames of `mav0/cam<cam>/data.csv` (`timestamp [ns],filename`), strictly increasing
    /// in time. Image files are not opened here.
    pub fn camera_frames(&self, cam: usize) -> Result<Vec<AslFrame>, DatasetError> {
        let dir = self.mav0.join(format!("cam{cam}"));
        let file = dir.join("data.csv");
        let text = read_file(&file)?;
        let mut frames: Vec<AslFrame> = Vec::new();
        for (line, f) in csv_rows(&text) {
            let bad = |message: String| DatasetError::Parse {
                file: file.clone(),
                line,
                message,
            };
            let [t, name] = f.as_slice() else {
                return Err(bad(format!(
                    "expected 2 fields, timestamp [ns],filename; found {}",
                    f.len()
                )));
            };
            let t_ns: i64 = t
                .parse()
                .map_err(|_| bad(format!("{t:?} is not a timestamp in ns")))?;
            if name.is_empty() {
                return Err(bad("empty filename".to_string()));
            }
            if let Some(prev) = frames.last()
                && t_ns <= prev.t_ns
            {
                return Err(bad(format!(
                    "timestamp {t_ns} ns is not after the previous line's {} ns",
                    prev.t_ns
                )));
            }
            frames.push(AslFrame {
                t_ns,
                image: dir.join("data").join(name),
            });
        }
        if frames.is_empty() {
            return Err(DatasetError::Layout {
                path: file,
                message: "no frames (only comments or blank lines)".to_string(),
            });
        }
        Ok(frames)
    }

    /// `mav0/state_groundtruth_estimate0/data.csv` (see [`read_groundtruth_csv`]).
    pub fn groundtruth(&self) -> Result<GroundTruth, DatasetError> {
        read_groundtruth_csv(
            &self
                .mav0
                .join("state_groundtruth_estimate0")
                .join("data.csv"),
        )
    }
}

/// Reads an EuRoC `state_groundtruth_estimate0/data.csv`: 17 numeric columns per line (time ns,
/// p xyz, q wxyz, v xyz, gyro and accelerometer biases), strictly increasing times, non-zero
/// finite quaternions (normalised here). The body is EuRoC's IMU frame.
pub fn read_groundtruth_csv(file: &Path) -> Result<GroundTruth, DatasetError> {
    let file = file.to_path_buf();
    let text = read_file(&file)?;
    let mut poses: Vec<StampedPose> = Vec::new();
    for (line, f) in csv_rows(&text) {
        let bad = |message: String| DatasetError::Parse {
            file: file.clone(),
            line,
            message,
        };
        if f.len() != GROUNDTRUTH_COLUMNS {
            return Err(bad(format!(
                "expected {GROUNDTRUTH_COLUMNS} fields (time ns, p xyz, q wxyz, v xyz, gyro bias xyz, accel bias xyz), found {}",
                f.len()
            )));
        }
        let t_ns: i64 = f[0]
            .parse()
            .map_err(|_| bad(format!("{:?} is not a timestamp in ns", f[0])))?;
        let mut v = [0f64; GROUNDTRUTH_COLUMNS - 1];
        for (i, (x, s)) in v.iter_mut().zip(&f[1..]).enumerate() {
            *x = s
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(format!("field {}: {s:?} is not a finite number", i + 2)))?;
        }
        let q = Quaternion::new(v[3], v[4], v[5], v[6]);
        if q.norm() < 1e-9 {
            return Err(bad("zero-length quaternion".to_string()));
        }
        if let Some(prev) = poses.last()
            && t_ns <= prev.t_ns
        {
            return Err(bad(format!(
                "timestamp {t_ns} ns is not after the previous line's {} ns",
                prev.t_ns
            )));
        }
        poses.push(StampedPose {
            t_ns,
            world_from_body: Isometry3::from_parts(
                Translation3::new(v[0], v[1], v[2]),
                UnitQuaternion::from_quaternion(q),
            ),
        });
    }
    if poses.is_empty() {
        return Err(DatasetError::Layout {
            path: file,
            message: "no ground-truth poses (only comments or blank lines)".to_string(),
        });
    }
    Ok(GroundTruth { poses })
}
