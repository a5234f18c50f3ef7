//! Datasets on disk in the EuRoC MAV "ASL" folder layout, written by the synthetic renderer so
//! that one reader serves rendered and real sequences. Poses are `world_T_body`; time is ns.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Vector3};

use crate::trajectory::StampedPose;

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
                (b.world_T_body.translation.vector - a.world_T_body.translation.vector) / dt
            } else {
                Vector3::zeros()
            };
            let t = p.world_T_body.translation.vector;
            let q = p.world_T_body.rotation.coords;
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
