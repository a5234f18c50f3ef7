//! Datasets on disk: TUM trajectory files and the EuRoC MAV "ASL" folder layout (written by the
//! synthetic renderer so that one reader serves rendered and real sequences).
//!
//! Poses are `world_T_body` as [`Isometry3`]; time is nanoseconds.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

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
    #[error("{file}:{line}: {message}")]
    Parse {
        file: PathBuf,
        line: usize,
        message: String,
    },
}

/// A pose with its time.
#[derive(Clone, Debug, PartialEq)]
pub struct StampedPose {
    pub t_ns: u64,
    /// world←body.
    pub world_t_body: Isometry3<f64>,
}

/// Reads a TUM trajectory (`t[s] x y z qx qy qz qw` per line, `#` comments). Times must
/// increase; quaternions must be unit within 1e-3 (they are renormalised).
pub fn read_tum(path: &Path) -> Result<Vec<StampedPose>, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Read {
        file: path.to_path_buf(),
        source,
    })?;
    let err = |line: usize, message: String| DatasetError::Parse {
        file: path.to_path_buf(),
        line,
        message,
    };
    let mut out: Vec<StampedPose> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|f| {
                f.parse::<f64>()
                    .map_err(|_| err(i + 1, format!("'{f}' is not a number")))
            })
            .collect::<Result<_, _>>()?;
        if v.len() != 8 {
            return Err(err(
                i + 1,
                format!(
                    "expected 8 columns (t x y z qx qy qz qw), found {}",
                    v.len()
                ),
            ));
        }
        if v.iter().any(|x| !x.is_finite()) || v[0] < 0.0 {
            return Err(err(i + 1, "non-finite value or negative time".to_string()));
        }
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        if (q.norm() - 1.0).abs() > 1e-3 {
            return Err(err(i + 1, format!("quaternion norm {} is not 1", q.norm())));
        }
        let t_ns = (v[0] * 1e9).round() as u64;
        if out.last().is_some_and(|p| p.t_ns >= t_ns) {
            return Err(err(i + 1, "time does not increase".to_string()));
        }
        out.push(StampedPose {
            t_ns,
            world_t_body: Isometry3::from_parts(
                Translation3::new(v[1], v[2], v[3]),
                UnitQuaternion::from_quaternion(q),
            ),
        });
    }
    if out.len() < 2 {
        return Err(err(0, "fewer than two poses".to_string()));
    }
    Ok(out)
}

/// Writes a TUM trajectory (the format `evo_ape tum` reads).
pub fn write_tum(path: &Path, poses: &[StampedPose]) -> Result<(), DatasetError> {
    let mut s = String::from("# t[s] x y z qx qy qz qw (world_T_body)\n");
    for p in poses {
        let t = p.world_t_body.translation.vector;
        let q = p.world_t_body.rotation.coords;
        let _ = writeln!(
            s,
            "{:.9} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}",
            p.t_ns as f64 * 1e-9,
            t.x,
            t.y,
            t.z,
            q.x,
            q.y,
            q.z,
            q.w
        );
    }
    std::fs::write(path, s).map_err(|source| DatasetError::Write {
        file: path.to_path_buf(),
        source,
    })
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
    pub fn image_path(&self, cam: usize, t_ns: u64) -> PathBuf {
        self.mav0
            .join(format!("cam{cam}"))
            .join("data")
            .join(format!("{t_ns}.png"))
    }

    /// Writes the image index of a camera (one line per frame, in time order).
    pub fn write_index(&self, cam: usize, stamps_ns: &[u64]) -> Result<(), DatasetError> {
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
            let dt = (b.t_ns.saturating_sub(a.t_ns)) as f64 * 1e-9;
            let v = if dt > 0.0 {
                (b.world_t_body.translation.vector - a.world_t_body.translation.vector) / dt
            } else {
                Vector3::zeros()
            };
            let t = p.world_t_body.translation.vector;
            let q = p.world_t_body.rotation.coords;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tum_round_trips_and_reports_bad_lines() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("t.tum");
        let poses = vec![
            StampedPose {
                t_ns: 1_000_000_000,
                world_t_body: Isometry3::new(Vector3::new(1.0, 2.0, 3.0), Vector3::z() * 0.3),
            },
            StampedPose {
                t_ns: 1_050_000_000,
                world_t_body: Isometry3::new(Vector3::new(1.1, 2.0, 3.0), Vector3::z() * 0.31),
            },
        ];
        write_tum(&path, &poses).expect("write");
        let back = read_tum(&path).expect("read");
        assert_eq!(back.len(), 2);
        assert_eq!(back[1].t_ns, 1_050_000_000);
        assert!(
            (back[0].world_t_body.translation.vector - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-6
        );

        std::fs::write(&path, "1.0 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n").expect("write");
        let e = read_tum(&path)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.ends_with("t.tum:2: time does not increase"), "{e}");
        std::fs::write(&path, "1.0 0 0 0 0 0 0\n").expect("write");
        let e = read_tum(&path)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("t.tum:1: expected 8 columns"), "{e}");
    }
}
