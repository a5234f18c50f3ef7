//! SITL mission files: the scene, the flight, the rendering options and the scripted kidnaps.
//!
//! Missions are YAML (see `missions/default.yaml`); unknown keys are errors and every error
//! names the file and the key path.

use std::path::{Path, PathBuf};

use serde::Deserialize;

#[derive(Debug, thiserror::Error)]
pub enum MissionError {
    #[error("cannot read mission {file}: {source}")]
    Read {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("mission {file}: {path}: {message}")]
    Invalid {
        file: PathBuf,
        path: String,
        message: String,
    },
}

#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Mission {
    pub name: String,
    /// Stereo frame rate, Hz.
    #[serde(default = "default_camera_rate_hz")]
    pub camera_rate_hz: f64,
    pub scene: SceneSpec,
    /// `waypoints: [...]` or `euroc_groundtruth: {...}`.
    #[serde(with = "serde_norway::with::singleton_map")]
    pub trajectory: TrajectorySpec,
    #[serde(default)]
    pub render: RenderSpec,
    /// Time windows in which the camera is blocked and the VIO loses track; at the end of each,
    /// the VIO re-initialises in a new world frame.
    #[serde(default)]
    pub kidnaps: Vec<Kidnap>,
}

fn default_camera_rate_hz() -> f64 {
    20.0
}

/// The virtual room: an axis-aligned box with the origin in a floor corner, x east, y north,
/// z up (ENU), with textured wall panels and a few boxes and pillars.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    /// Room extent x, y, z in metres.
    pub room_size_m: [f64; 3],
    /// Seeds the texture layout and the obstacles.
    pub seed: u64,
    /// Free-standing boxes on the floor.
    #[serde(default = "default_boxes")]
    pub boxes: u32,
    /// Floor-to-ceiling pillars.
    #[serde(default = "default_pillars")]
    pub pillars: u32,
}

fn default_boxes() -> u32 {
    3
}
fn default_pillars() -> u32 {
    2
}

#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum TrajectorySpec {
    /// A smooth flight through timed waypoints (position and heading of the vehicle).
    Waypoints(Vec<Waypoint>),
    /// An EuRoC ground-truth trajectory (TUM file) replayed inside the room.
    EurocGroundtruth {
        /// TUM file; relative paths are resolved against the mission file's folder.
        file: PathBuf,
        /// Added to every position so that the trajectory sits inside the room, metres.
        offset_m: [f64; 3],
        /// Seconds of the file to use from its start (all when absent).
        #[serde(default)]
        duration_s: Option<f64>,
    },
}

/// The vehicle (FLU body) at a time: position in the room (ENU) and heading.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Waypoint {
    pub t_s: f64,
    pub position_m: [f64; 3],
    /// Heading, degrees counter-clockwise from east (ENU yaw).
    pub yaw_deg: f64,
}

#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RenderSpec {
    /// Seeds sensor noise and exposure changes.
    #[serde(default = "default_render_seed")]
    pub seed: u64,
    /// Standard deviation of additive sensor noise, in 8-bit grey levels.
    #[serde(default = "default_noise")]
    pub noise_std_dn: f64,
    /// Largest relative change of exposure between frames (0.05 = ±5 %).
    #[serde(default = "default_exposure")]
    pub exposure_jitter: f64,
}

fn default_render_seed() -> u64 {
    1
}
fn default_noise() -> f64 {
    1.5
}
fn default_exposure() -> f64 {
    0.05
}

impl Default for RenderSpec {
    fn default() -> Self {
        RenderSpec {
            seed: default_render_seed(),
            noise_std_dn: default_noise(),
            exposure_jitter: default_exposure(),
        }
    }
}

#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Kidnap {
    pub start_s: f64,
    pub end_s: f64,
}

impl Mission {
    /// Loads and checks a mission file.
    pub fn load(path: &Path) -> Result<Mission, MissionError> {
        let text = std::fs::read_to_string(path).map_err(|source| MissionError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        let mut mission = Self::parse(&text, path)?;
        if let TrajectorySpec::EurocGroundtruth { file, .. } = &mut mission.trajectory
            && file.is_relative()
        {
            *file = path.parent().unwrap_or(Path::new(".")).join(&*file);
        }
        Ok(mission)
    }

    /// Parses mission text; `file` names the source in errors.
    pub fn parse(text: &str, file: &Path) -> Result<Mission, MissionError> {
        let de = serde_norway::Deserializer::from_str(text);
        let mission: Mission =
            serde_path_to_error::deserialize(de).map_err(|e| MissionError::Invalid {
                file: file.to_path_buf(),
                path: e.path().to_string(),
                message: e.inner().to_string(),
            })?;
        mission.check(file)?;
        Ok(mission)
    }

    /// Flight duration in seconds (for waypoints: the last waypoint's time).
    pub fn waypoint_duration_s(&self) -> Option<f64> {
        match &self.trajectory {
            TrajectorySpec::Waypoints(w) => w.last().map(|w| w.t_s),
            TrajectorySpec::EurocGroundtruth { duration_s, .. } => *duration_s,
        }
    }

    fn check(&self, file: &Path) -> Result<(), MissionError> {
        let bad = |path: &str, message: String| MissionError::Invalid {
            file: file.to_path_buf(),
            path: path.to_string(),
            message,
        };
        if !(1.0..=200.0).contains(&self.camera_rate_hz) {
            return Err(bad(
                "camera_rate_hz",
                format!("{} Hz is outside [1, 200]", self.camera_rate_hz),
            ));
        }
        let [sx, sy, sz] = self.scene.room_size_m;
        if [sx, sy, sz].iter().any(|s| !(1.0..=100.0).contains(s)) {
            return Err(bad(
                "scene.room_size_m",
                "each side must be within [1, 100] m".to_string(),
            ));
        }
        if let TrajectorySpec::Waypoints(w) = &self.trajectory {
            if w.len() < 2 {
                return Err(bad(
                    "trajectory.waypoints",
                    "needs at least two waypoints".to_string(),
                ));
            }
            for (i, p) in w.iter().enumerate() {
                if i > 0 && p.t_s <= w[i - 1].t_s {
                    return Err(bad(
                        &format!("trajectory.waypoints[{i}].t_s"),
                        "times must increase".to_string(),
                    ));
                }
                let inside = p
                    .position_m
                    .iter()
                    .zip([sx, sy, sz])
                    .all(|(c, s)| *c > 0.05 && *c < s - 0.05);
                if !inside {
                    return Err(bad(
                        &format!("trajectory.waypoints[{i}].position_m"),
                        format!(
                            "{:?} is not inside the room {:?}",
                            p.position_m, self.scene.room_size_m
                        ),
                    ));
                }
            }
        }
        let mut last_end = 0.0;
        for (i, k) in self.kidnaps.iter().enumerate() {
            if !(k.start_s > last_end && k.end_s > k.start_s) {
                return Err(bad(
                    &format!("kidnaps[{i}]"),
                    "windows must be ordered, not overlap, and end after they start".to_string(),
                ));
            }
            if self.waypoint_duration_s().is_some_and(|d| k.end_s >= d) {
                return Err(bad(
                    &format!("kidnaps[{i}].end_s"),
                    "ends after the flight".to_string(),
                ));
            }
            last_end = k.end_s;
        }
        if self.render.noise_std_dn < 0.0 || !(0.0..0.5).contains(&self.render.exposure_jitter) {
            return Err(bad(
                "render",
                "noise_std_dn must be >= 0 and exposure_jitter in [0, 0.5)".to_string(),
            ));
        }
        Ok(())
    }
}
