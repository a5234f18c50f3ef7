//! Trajectories: TUM files, absolute trajectory error and the keyframe trajectory CSV.
//!
//! TUM format (Sturm et al., IROS 2012): one pose per line, `t[s] x y z qx qy qz qw`, the pose
//! being `world_from_body`; `#` starts a comment.

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Quaternion, Translation3, UnitQuaternion, Vector3};

#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error("cannot read trajectory {file}: {source}")]
    Read {
        file: String,
        source: std::io::Error,
    },
    #[error("cannot write trajectory {file}: {source}")]
    Write {
        file: String,
        source: std::io::Error,
    },
    #[error("{file}:{line}: {message}")]
    Parse {
        file: String,
        line: usize,
        message: String,
    },
    #[error(
        "ATE needs matching, non-empty trajectories (estimate {estimate}, truth {truth} poses)"
    )]
    Mismatch { estimate: usize, truth: usize },
}

/// One pose of a trajectory: time in ns and `world_from_body`.
#[derive(Clone, Debug, PartialEq)]
pub struct StampedPose {
    pub t_ns: i64,
    pub world_from_body: Isometry3<f64>,
}

/// True when every component of the pose is finite (a NaN quaternion stays "unit" in nalgebra).
pub fn is_finite_pose(p: &Isometry3<f64>) -> bool {
    p.translation.vector.iter().all(|x| x.is_finite())
        && p.rotation.coords.iter().all(|x| x.is_finite())
}

/// Reads a TUM trajectory. The quaternion is normalised; a zero-length one is an error.
pub fn read_tum(path: &Path) -> Result<Vec<StampedPose>, TrajectoryError> {
    let file = path.display().to_string();
    let text = crate::util::text_file::read_text(path, crate::util::text_file::TABLE_MAX_BYTES)
        .map_err(|source| TrajectoryError::Read {
            file: file.clone(),
            source,
        })?;
    parse_tum(&text, &file)
}

/// Parses TUM text; `file` names the source in errors.
pub fn parse_tum(text: &str, file: &str) -> Result<Vec<StampedPose>, TrajectoryError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let err = |message: String| TrajectoryError::Parse {
            file: file.to_string(),
            line: i + 1,
            message,
        };
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|f| {
                f.parse::<f64>()
                    .map_err(|_| err(format!("{f:?} is not a number")))
            })
            .collect::<Result<_, _>>()?;
        if v.len() != 8 {
            return Err(err(format!(
                "expected 8 fields `t x y z qx qy qz qw`, found {}",
                v.len()
            )));
        }
        if v.iter().any(|x| !x.is_finite()) {
            return Err(err("fields must be finite".to_string()));
        }
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        if q.norm() < 1e-9 {
            return Err(err("quaternion has zero length".to_string()));
        }
        let t_ns = (v[0] * 1e9).round() as i64;
        if out.last().is_some_and(|p: &StampedPose| p.t_ns >= t_ns) {
            return Err(err("time does not increase".to_string()));
        }
        out.push(StampedPose {
            t_ns,
            world_from_body: Isometry3::from_parts(
                Translation3::new(v[1], v[2], v[3]),
                UnitQuaternion::from_quaternion(q),
            ),
        });
    }
    Ok(out)
}

/// Writes a TUM trajectory (what `evo_ape tum` reads).
pub fn write_tum(path: &Path, poses: &[StampedPose]) -> Result<(), TrajectoryError> {
    use std::fmt::Write as _;
    let mut s = String::from("# t[s] x y z qx qy qz qw (world_from_body)\n");
    for p in poses {
        let t = p.world_from_body.translation.vector;
        let q = p.world_from_body.rotation.coords;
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
    std::fs::write(path, s).map_err(|source| TrajectoryError::Write {
        file: path.display().to_string(),
        source,
    })
}

/// Rigid transform `T` minimising `Σ |truth_i − T·estimate_i|²` (Horn 1987 / Umeyama 1991
/// without scale), found from the SVD of the cross-covariance.
pub fn align_rigid(
    estimate: &[Vector3<f64>],
    truth: &[Vector3<f64>],
) -> Result<Isometry3<f64>, TrajectoryError> {
    if estimate.is_empty() || estimate.len() != truth.len() {
        return Err(TrajectoryError::Mismatch {
            estimate: estimate.len(),
            truth: truth.len(),
        });
    }
    let n = estimate.len() as f64;
    let mu_e = estimate.iter().sum::<Vector3<f64>>() / n;
    let mu_t = truth.iter().sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    for (e, t) in estimate.iter().zip(truth) {
        cov += (t - mu_t) * (e - mu_e).transpose();
    }
    let svd = cov.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Ok(Isometry3::translation(
            mu_t.x - mu_e.x,
            mu_t.y - mu_e.y,
            mu_t.z - mu_e.z,
        ));
    };
    let mut s = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * v_t;
    let rot = UnitQuaternion::from_matrix(&r);
    let t = mu_t - rot * mu_e;
    Ok(Isometry3::from_parts(Translation3::from(t), rot))
}

/// Absolute trajectory error: RMSE of positions (m) after the best rigid alignment.
pub fn ate_rmse_m(
    estimate: &[Vector3<f64>],
    truth: &[Vector3<f64>],
) -> Result<f64, TrajectoryError> {
    let t = align_rigid(estimate, truth)?;
    let sum: f64 = estimate
        .iter()
        .zip(truth)
        .map(|(e, g)| (t * nalgebra::Point3::from(*e) - nalgebra::Point3::from(*g)).norm_squared())
        .sum();
    Ok((sum / estimate.len() as f64).sqrt())
}

/// One row of the daemon's final keyframe trajectory (`relocd run --trajectory-out`).
#[derive(Clone, Debug, PartialEq)]
pub struct KeyframeRow {
    pub t_ns: i64,
    pub id: u64,
    pub world: u32,
    /// The reference (oldest) world of the keyframe's set: the frame of `ref_from_body`.
    pub reference: u32,
    /// FLU body in the reference world (ENU).
    pub ref_from_body: Isometry3<f64>,
}

/// The reference world of the first world's set (the frame its merged keyframes are in) and
/// how many worlds of a final keyframe trajectory ended outside that set. The first world is
/// the lowest numbered (0, unless a fleet's worlds came before the flight's).
pub fn first_set(rows: &[KeyframeRow]) -> (u32, u64) {
    let first = rows.iter().map(|r| r.world).min().unwrap_or(0);
    let reference0 = rows
        .iter()
        .find(|r| r.world == first)
        .map_or(0, |r| r.reference);
    let mut outside: Vec<u32> = rows
        .iter()
        .filter(|r| r.reference != reference0)
        .map(|r| r.world)
        .collect();
    outside.sort_unstable();
    outside.dedup();
    (reference0, outside.len() as u64)
}

/// Header line of the keyframe CSV.
pub const KEYFRAME_CSV_HEADER: &str = "t_ns,id,world,reference,x_m,y_m,z_m,qx,qy,qz,qw";

pub fn write_keyframes_csv(path: &Path, rows: &[KeyframeRow]) -> Result<(), TrajectoryError> {
    let mut text = format!("{KEYFRAME_CSV_HEADER}\n");
    for k in rows {
        let p = k.ref_from_body.translation.vector;
        let q = k.ref_from_body.rotation.coords;
        text.push_str(&format!(
            "{},{},{},{},{:.6},{:.6},{:.6},{:.9},{:.9},{:.9},{:.9}\n",
            k.t_ns, k.id, k.world, k.reference, p.x, p.y, p.z, q.x, q.y, q.z, q.w
        ));
    }
    std::fs::write(path, text).map_err(|source| TrajectoryError::Write {
        file: path.display().to_string(),
        source,
    })
}

pub fn read_keyframes_csv(path: &Path) -> Result<Vec<KeyframeRow>, TrajectoryError> {
    let file = path.display().to_string();
    let text = crate::util::text_file::read_text(path, crate::util::text_file::TABLE_MAX_BYTES)
        .map_err(|source| TrajectoryError::Read {
            file: file.clone(),
            source,
        })?;
    let mut rows = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let bad = |message: String| TrajectoryError::Parse {
            file: file.clone(),
            line: n + 1,
            message,
        };
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != 11 {
            return Err(bad(format!(
                "expected 11 fields ({KEYFRAME_CSV_HEADER}), found {}",
                f.len()
            )));
        }
        let num = |i: usize| -> Result<f64, TrajectoryError> {
            f[i].parse::<f64>()
                .map_err(|_| bad(format!("field {} is not a number: {:?}", i + 1, f[i])))
        };
        let int = |i: usize| -> Result<i64, TrajectoryError> {
            f[i].parse::<i64>()
                .map_err(|_| bad(format!("field {} is not an integer: {:?}", i + 1, f[i])))
        };
        let q =
            UnitQuaternion::from_quaternion(Quaternion::new(num(10)?, num(7)?, num(8)?, num(9)?));
        rows.push(KeyframeRow {
            t_ns: int(0)?,
            id: int(1)? as u64,
            world: int(2)? as u32,
            reference: int(3)? as u32,
            ref_from_body: Isometry3::from_parts(Translation3::new(num(4)?, num(5)?, num(6)?), q),
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::rng::SimRng;

    #[test]
    fn the_first_set_is_world_0s_reference_and_counts_worlds_left_outside() {
        let row = |world, reference| KeyframeRow {
            t_ns: 0,
            id: 0,
            world,
            reference,
            ref_from_body: Isometry3::identity(),
        };
        // Worlds 1 and 2 joined world 0 (reference 0); world 3 (two keyframes) and 4 did not.
        let rows = [
            row(0, 0),
            row(1, 0),
            row(2, 0),
            row(3, 3),
            row(3, 3),
            row(4, 3),
        ];
        assert_eq!(first_set(&rows), (0, 2));
        assert_eq!(first_set(&[]), (0, 0));
    }

    #[test]
    fn tum_round_trips_and_reports_bad_lines() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("t.tum");
        let poses: Vec<StampedPose> = [(1_000_000_000, 1.0), (1_050_000_000, 1.1)]
            .iter()
            .map(|&(t_ns, x)| StampedPose {
                t_ns,
                world_from_body: Isometry3::new(Vector3::new(x, 2.0, 3.0), Vector3::z() * 0.3),
            })
            .collect();
        write_tum(&path, &poses).expect("write");
        let back = read_tum(&path).expect("read");
        assert_eq!(back.len(), 2);
        assert_eq!(back[1].t_ns, 1_050_000_000);
        assert!(
            (back[0].world_from_body.translation.vector - Vector3::new(1.0, 2.0, 3.0)).norm()
                < 1e-6
        );
        let e = parse_tum("1.0 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n", "t.tum")
            .err()
            .map(|e| e.to_string());
        assert_eq!(e.as_deref(), Some("t.tum:2: time does not increase"));
        let e = parse_tum("1.0 0 0 0 0 0 0\n", "t.tum")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.starts_with("t.tum:1: expected 8 fields"), "{e}");
    }

    #[test]
    fn alignment_recovers_a_rigid_motion() {
        let mut rng = SimRng::new(3);
        let truth: Vec<Vector3<f64>> = (0..50)
            .map(|_| Vector3::new(rng.normal(), rng.normal(), rng.normal()))
            .collect();
        let t = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.1, 0.4, -1.2));
        let est: Vec<Vector3<f64>> = truth
            .iter()
            .map(|p| (t.inverse() * nalgebra::Point3::from(*p)).coords)
            .collect();
        let ate = ate_rmse_m(&est, &truth).unwrap_or(f64::NAN);
        assert!(ate < 1e-9, "ate {ate}");
    }

    #[test]
    fn tum_errors_name_the_line() {
        let e = parse_tum("# c\n0 1 2 3 0 0 0 1\n1 2 3\n", "x.tum");
        assert!(matches!(e, Err(TrajectoryError::Parse { line: 3, .. })));
    }
}
