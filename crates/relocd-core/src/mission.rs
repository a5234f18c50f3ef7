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
    /// A recorded EuRoC ASL sequence (the folder holding `mav0/`, or `mav0` itself) to replay
    /// instead of a rendered one; relative paths are resolved against the mission's folder.
    /// Without it, `scene` and `trajectory` describe the sequence to render.
    #[serde(default)]
    pub dataset: Option<PathBuf>,
    #[serde(default)]
    pub scene: Option<SceneSpec>,
    /// `waypoints: [...]` or `euroc_groundtruth: {...}`.
    #[serde(default, with = "serde_norway::with::singleton_map")]
    pub trajectory: Option<TrajectorySpec>,
    #[serde(default)]
    pub render: RenderSpec,
    /// Where the replayed VIO comes from.
    #[serde(default)]
    pub vio: VioSpec,
    #[serde(default)]
    pub replay: ReplaySpec,
    /// Daemon parameters for this mission, in the layout of `params/default.yaml` (keys not
    /// given keep their defaults; relative paths are taken from the mission's folder, as a
    /// parameters file's are from its own).
    #[serde(default)]
    pub params: Option<serde_norway::Value>,
    /// The folder of the mission file (empty for a mission parsed from text).
    #[serde(skip)]
    pub folder: PathBuf,
    /// Time windows in which the camera is blocked and the VIO loses track; at the end of each,
    /// the VIO re-initialises in a new world frame. A window with `restart: true` also stops
    /// the daemon and starts a new one (see [`Kidnap::restart`]).
    #[serde(default)]
    pub kidnaps: Vec<Kidnap>,
    /// Several vehicles at once in the same room, each with its own VIO frame and daemon,
    /// linked over Zenoh on loopback (docs/fleet.md); the mission's own trajectory and VIO are
    /// the first vehicle's.
    #[serde(default)]
    pub fleet: Option<FleetSpec>,
}

/// The vehicles of a fleet mission besides the first.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FleetSpec {
    /// The fleet id (`fleet.vehicle_id`) of the vehicle that flies the mission's trajectory.
    #[serde(default = "default_first_id")]
    pub first_id: u8,
    /// The other vehicles (one to four).
    pub vehicles: Vec<FleetVehicle>,
    /// Run `relocd station` beside the vehicles, writing the fleet's map.
    #[serde(default)]
    pub station: bool,
    /// A window (mission time, s) in which the station is stopped; it catches up when it starts
    /// again.
    #[serde(default)]
    pub station_off_s: Option<[f64; 2]>,
    /// After the fleet lands, one more flight loads the station's map as its prior map: the
    /// second vehicle's flight again, in another VIO frame. Needs `station`.
    #[serde(default)]
    pub prior_map_flight: bool,
}

fn default_first_id() -> u8 {
    1
}

/// One more vehicle of a fleet mission.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FleetVehicle {
    /// Its fleet id, unique in the mission.
    pub id: u8,
    /// Its flight, on the mission's clock.
    pub waypoints: Vec<Waypoint>,
    /// Where its VIO's first frame lies in the room: it took off elsewhere, facing elsewhere.
    #[serde(default)]
    pub vio_frame: VioFrame,
    /// Seeds its VIO drift (the first vehicle's `vio.seed` plus its id when absent).
    #[serde(default)]
    pub vio_seed: Option<u64>,
    /// Flies another room: the scene with this seed instead of the mission's (a negative:
    /// vehicles that never see each other's places must never join).
    #[serde(default)]
    pub scene_seed: Option<u64>,
}

/// A VIO's first world frame in the room (ENU): origin and heading.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct VioFrame {
    #[serde(default)]
    pub origin_m: [f64; 3],
    #[serde(default)]
    pub yaw_deg: f64,
}

fn default_camera_rate_hz() -> f64 {
    20.0
}

/// Longest flight a mission may describe, seconds (a limit on untrusted input: the renderer
/// allocates per frame).
pub const MAX_FLIGHT_S: f64 = 3600.0;
/// Most frames a rendered mission may ask for (duration × camera rate).
pub const MAX_RENDERED_FRAMES: f64 = 100_000.0;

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
    /// Points (ENU, metres) that obstacles keep clear of besides the mission's own flight:
    /// missions that render parts of one flight give the whole path here, so that every part
    /// sees the same room.
    #[serde(default)]
    pub keep_clear_m: Vec<[f64; 3]>,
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

/// The VIO the replay publishes: simulated from ground truth with drift, or a recorded estimate.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct VioSpec {
    /// A recorded VIO trajectory (TUM: `t[s] x y z qx qy qz qw` of the IMU body in the VIO's
    /// frame) to replay instead of simulating one; relative to the mission's folder.
    #[serde(default)]
    pub recorded: Option<PathBuf>,
    /// Systematic position drift, % of the distance travelled (a typical stereo VIO: about 1).
    #[serde(default = "default_drift_pct")]
    pub drift_pct: f64,
    /// Yaw drift rate, degrees per metre travelled (drawn once per VIO session with this std).
    #[serde(default = "default_yaw_drift")]
    pub yaw_drift_deg_per_m: f64,
    /// Largest offset of a re-initialised VIO's origin from the room's, metres (its yaw is
    /// uniform in 0-360 degrees).
    #[serde(default = "default_reinit_offset")]
    pub reinit_offset_m: f64,
    /// Tracked features reported while the VIO tracks (0 during kidnaps).
    #[serde(default = "default_features")]
    pub tracked_features: u32,
    /// Seeds the drift and the re-initialised frames.
    #[serde(default = "default_render_seed")]
    pub seed: u64,
    /// The first session's frame in the room; by default the room's own (a VIO initialised
    /// at take-off from the room's origin, facing east).
    #[serde(default)]
    pub first_frame: VioFrame,
}

fn default_drift_pct() -> f64 {
    1.0
}
fn default_yaw_drift() -> f64 {
    0.1
}
fn default_reinit_offset() -> f64 {
    5.0
}
fn default_features() -> u32 {
    150
}

impl Default for VioSpec {
    fn default() -> Self {
        VioSpec {
            recorded: None,
            drift_pct: default_drift_pct(),
            yaw_drift_deg_per_m: default_yaw_drift(),
            reinit_offset_m: default_reinit_offset(),
            tracked_features: default_features(),
            seed: default_render_seed(),
            first_frame: VioFrame::default(),
        }
    }
}

/// How the replay feeds the daemon.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ReplaySpec {
    /// Every n-th camera frame is a keyframe (the VIO publishes a pose at every frame).
    #[serde(default = "default_keyframe_every")]
    pub keyframe_every: u32,
}

fn default_keyframe_every() -> u32 {
    5
}

impl Default for ReplaySpec {
    fn default() -> Self {
        ReplaySpec {
            keyframe_every: default_keyframe_every(),
        }
    }
}

#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Kidnap {
    pub start_s: f64,
    pub end_s: f64,
    /// relocd is off during this window: the daemon is stopped at its start and a new one
    /// started at its end (a reboot, or the gap between two flights). With a map file the new
    /// daemon loads what the old one saved.
    #[serde(default)]
    pub restart: bool,
    /// With `restart`: the map file is compacted while relocd is off, as `relocd map compact`
    /// does (the parameters' `map.cover_*` rule), so that the next flight loads the compacted
    /// map.
    #[serde(default)]
    pub compact_map: bool,
}

impl Mission {
    /// Loads and checks a mission file.
    pub fn load(path: &Path) -> Result<Mission, MissionError> {
        let text =
            crate::util::text_file::read_text(path, crate::util::text_file::CONFIG_MAX_BYTES)
                .map_err(|source| MissionError::Read {
                    file: path.to_path_buf(),
                    source,
                })?;
        let mut mission = Self::parse(&text, path)?;
        let folder = path.parent().unwrap_or(Path::new("."));
        let resolve = |file: &mut PathBuf| {
            if file.is_relative() {
                *file = folder.join(&*file);
            }
        };
        if let Some(TrajectorySpec::EurocGroundtruth { file, .. }) = &mut mission.trajectory {
            resolve(file);
        }
        if let Some(d) = &mut mission.dataset {
            resolve(d);
        }
        if let Some(r) = &mut mission.vio.recorded {
            resolve(r);
        }
        mission.folder = std::path::absolute(folder).unwrap_or_else(|_| folder.to_path_buf());
        Ok(mission)
    }

    /// Parses mission text; `file` names the source in errors.
    pub fn parse(text: &str, file: &Path) -> Result<Mission, MissionError> {
        crate::util::text_file::check_yaml_nesting(text).map_err(|(line, what)| {
            MissionError::Invalid {
                file: file.to_path_buf(),
                path: format!("line {line}"),
                message: what,
            }
        })?;
        let de = serde_norway::Deserializer::from_str(text);
        let mission: Mission =
            serde_path_to_error::deserialize(de).map_err(|e| MissionError::Invalid {
                file: file.to_path_buf(),
                path: e.path().to_string(),
                message: e.inner().to_string(),
            })?;
        mission.validate(file)?;
        Ok(mission)
    }

    /// Flight duration in seconds (for waypoints: the last waypoint's time).
    pub fn waypoint_duration_s(&self) -> Option<f64> {
        match self.trajectory.as_ref()? {
            TrajectorySpec::Waypoints(w) => w.last().map(|w| w.t_s),
            TrajectorySpec::EurocGroundtruth { duration_s, .. } => *duration_s,
        }
    }

    /// The scene and trajectory of a mission that renders its sequence.
    pub fn rendered(&self) -> Option<(&SceneSpec, &TrajectorySpec)> {
        self.scene.as_ref().zip(self.trajectory.as_ref())
    }

    /// Checks a mission built in code as [`Mission::parse`] checks a file's; `file` names it
    /// in errors.
    pub fn validate(&self, file: &Path) -> Result<(), MissionError> {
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
        let (scene, trajectory) = match (&self.dataset, self.rendered()) {
            (Some(_), None) if self.scene.is_none() && self.trajectory.is_none() => {
                return self.check_common(file);
            }
            (None, Some(x)) => x,
            _ => {
                return Err(bad(
                    "dataset",
                    "give either `dataset` (a recorded EuRoC sequence) or both `scene` and `trajectory` (a rendered one)".to_string(),
                ));
            }
        };
        let [sx, sy, sz] = scene.room_size_m;
        if [sx, sy, sz].iter().any(|s| !(1.0..=100.0).contains(s)) {
            return Err(bad(
                "scene.room_size_m",
                "each side must be within [1, 100] m".to_string(),
            ));
        }
        if let Some(i) = scene
            .keep_clear_m
            .iter()
            .position(|p| p.iter().any(|c| !c.is_finite()))
        {
            return Err(bad(
                &format!("scene.keep_clear_m[{i}]"),
                "coordinates must be finite numbers".to_string(),
            ));
        }
        if let TrajectorySpec::Waypoints(w) = trajectory {
            if w.len() < 2 {
                return Err(bad(
                    "trajectory.waypoints",
                    "needs at least two waypoints".to_string(),
                ));
            }
            for (i, p) in w.iter().enumerate() {
                let t_path = format!("trajectory.waypoints[{i}].t_s");
                if !(0.0..=MAX_FLIGHT_S).contains(&p.t_s) {
                    return Err(bad(
                        &t_path,
                        format!("{} s is not a time in [0, {MAX_FLIGHT_S}] s", p.t_s),
                    ));
                }
                if i > 0 && p.t_s <= w[i - 1].t_s {
                    return Err(bad(&t_path, "times must increase".to_string()));
                }
                if !p.yaw_deg.is_finite() {
                    return Err(bad(
                        &format!("trajectory.waypoints[{i}].yaw_deg"),
                        format!("{} is not a finite heading in degrees", p.yaw_deg),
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
                            p.position_m, scene.room_size_m
                        ),
                    ));
                }
            }
        }
        if let Some(d) = self.waypoint_duration_s() {
            let frames = d * self.camera_rate_hz;
            if frames > MAX_RENDERED_FRAMES {
                return Err(bad(
                    "trajectory",
                    format!(
                        "{d} s at {} Hz is {frames:.0} frames to render, more than {MAX_RENDERED_FRAMES}",
                        self.camera_rate_hz
                    ),
                ));
            }
        }
        if let TrajectorySpec::EurocGroundtruth {
            offset_m,
            duration_s,
            ..
        } = trajectory
        {
            if offset_m.iter().any(|c| !c.is_finite()) {
                return Err(bad(
                    "trajectory.euroc_groundtruth.offset_m",
                    "coordinates must be finite numbers".to_string(),
                ));
            }
            if duration_s.is_some_and(|d| d.is_nan() || d <= 0.0 || d > MAX_FLIGHT_S) {
                return Err(bad(
                    "trajectory.euroc_groundtruth.duration_s",
                    format!("must be in (0, {MAX_FLIGHT_S}] s"),
                ));
            }
        }
        if !(0.0..=255.0).contains(&self.render.noise_std_dn)
            || !(0.0..0.5).contains(&self.render.exposure_jitter)
        {
            return Err(bad(
                "render",
                "noise_std_dn must be in [0, 255] and exposure_jitter in [0, 0.5)".to_string(),
            ));
        }
        self.check_common(file)
    }

    /// Checks of the parts every mission has.
    fn check_common(&self, file: &Path) -> Result<(), MissionError> {
        let bad = |path: &str, message: String| MissionError::Invalid {
            file: file.to_path_buf(),
            path: path.to_string(),
            message,
        };
        let v = &self.vio;
        for (name, value, max) in [
            ("vio.drift_pct", v.drift_pct, 100.0),
            ("vio.yaw_drift_deg_per_m", v.yaw_drift_deg_per_m, 90.0),
            ("vio.reinit_offset_m", v.reinit_offset_m, 1000.0),
        ] {
            if !(0.0..=max).contains(&value) {
                return Err(bad(name, format!("{value} is outside [0, {max}]")));
            }
        }
        if !(1..=1000).contains(&self.replay.keyframe_every) {
            return Err(bad(
                "replay.keyframe_every",
                format!("{} is outside [1, 1000]", self.replay.keyframe_every),
            ));
        }
        if let Some(p) = &self.params {
            let text = serde_norway::to_string(p).map_err(|e| bad("params", e.to_string()))?;
            crate::params::Params::from_yaml_str(&text, &format!("{} (params)", file.display()))
                .map_err(|e| bad("params", e.to_string()))?;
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
            if k.compact_map && !k.restart {
                return Err(bad(
                    &format!("kidnaps[{i}].compact_map"),
                    "needs restart: true (the map is compacted while relocd is off)".to_string(),
                ));
            }
            last_end = k.end_s;
        }
        let f = &self.vio.first_frame;
        if f.origin_m
            .iter()
            .chain([&f.yaw_deg])
            .any(|c| !c.is_finite())
        {
            return Err(bad("vio.first_frame", "must be finite numbers".to_string()));
        }
        if let Some(fleet) = &self.fleet {
            self.check_fleet(fleet, file)?;
        }
        Ok(())
    }

    /// A fleet mission: distinct ids, each vehicle's flight inside the room and in time, no
    /// kidnaps (each vehicle flies one world; a fleet join is the recovery measured).
    fn check_fleet(&self, fleet: &FleetSpec, file: &Path) -> Result<(), MissionError> {
        let bad = |path: &str, message: String| MissionError::Invalid {
            file: file.to_path_buf(),
            path: path.to_string(),
            message,
        };
        let Some((scene, TrajectorySpec::Waypoints(_))) = self.rendered() else {
            return Err(bad(
                "fleet",
                "a fleet mission renders its room: it needs scene and trajectory.waypoints"
                    .to_string(),
            ));
        };
        if !(1..=4).contains(&fleet.vehicles.len()) {
            return Err(bad(
                "fleet.vehicles",
                format!(
                    "{} vehicles; one to four besides the first",
                    fleet.vehicles.len()
                ),
            ));
        }
        if !self.kidnaps.is_empty() {
            return Err(bad(
                "kidnaps",
                "a fleet mission has none: each vehicle flies in its own frame".to_string(),
            ));
        }
        let mut ids = vec![fleet.first_id];
        let duration = self.waypoint_duration_s().unwrap_or(0.0);
        for (i, v) in fleet.vehicles.iter().enumerate() {
            if v.id == 0 || ids.contains(&v.id) {
                return Err(bad(
                    &format!("fleet.vehicles[{i}].id"),
                    format!("{} is 0 or already taken", v.id),
                ));
            }
            ids.push(v.id);
            let part = Mission {
                trajectory: Some(TrajectorySpec::Waypoints(v.waypoints.clone())),
                scene: Some(scene.clone()),
                fleet: None,
                ..self.clone()
            };
            part.validate(file).map_err(|e| match e {
                MissionError::Invalid { path, message, .. } => bad(
                    &format!(
                        "fleet.vehicles[{i}].{}",
                        path.trim_start_matches("trajectory.")
                    ),
                    message,
                ),
                other => other,
            })?;
            let frame = &v.vio_frame;
            if frame
                .origin_m
                .iter()
                .chain([&frame.yaw_deg])
                .any(|c| !c.is_finite())
            {
                return Err(bad(
                    &format!("fleet.vehicles[{i}].vio_frame"),
                    "must be finite numbers".to_string(),
                ));
            }
        }
        if fleet.prior_map_flight && !fleet.station {
            return Err(bad(
                "fleet.prior_map_flight",
                "needs station: true (the flight loads the station's map)".to_string(),
            ));
        }
        if let Some([a, b]) = fleet.station_off_s
            && !(fleet.station && a > 0.0 && b > a && b < duration)
        {
            return Err(bad(
                "fleet.station_off_s",
                format!(
                    "[{a}, {b}] needs station: true and a window inside the flight (0, {duration}) s"
                ),
            ));
        }
        Ok(())
    }
}
