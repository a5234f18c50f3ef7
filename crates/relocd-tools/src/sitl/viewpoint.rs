//! `relocd eval viewpoint`: kidnap recovery against the heading change between the first visit
//! of a place and its revisit, measured through the real daemon.
//!
//! A scenario is one flight in a rendered room: a first pass along the south wall facing it, a
//! kidnap (camera blocked, the VIO re-initialised in a new frame), and a revisit of the same
//! stretch of wall 0.5 m further out with the heading turned by the scenario's angle, the path
//! shifted along the wall towards the turn so that the position differs from the first pass by
//! at most 1.5 m. A negative scenario revisits a room the first pass never saw (the same texture
//! pool, another seed and layout).
//!
//! Each part of a flight is rendered as its own mission and cached, so that one first pass
//! serves every angle; a scenario's sequence is the two parts joined in one EuRoC ASL folder
//! (hard links) with the kidnap's frames between them, and `relocd sitl`'s replay runs it
//! through a `relocd run` child process and the MAVLink stand-in.
//!
//! "Same place" is view overlap from the renderer's geometry: the share of one keyframe's scene
//! points (a pixel grid, ray-cast) that the other sees unoccluded ([`Scene::visible_share`]),
//! the larger of the two ways round. Unlike a distance and angle rule it sees a 45° revisit of one
//! wall as the same place and a 0° look at another wall as a different one. The merge delay is
//! also given after the stricter "known view": the first revisit keyframe half of whose own view
//! the first pass saw (an oblique view from further out can hold a whole old view in a corner).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion};

use super::error::SitlError;
use super::flight::flu_from_imu;
use super::harness::ReplayOptions;
use super::render::{Scene, euroc_cameras};
use super::replay;
use super::report;
use super::sequence::{self, Frame, Sequence};
use crate::dataset::{AslWriter, CameraInfo};
use crate::plot;
use relocd_core::mission::{
    Kidnap, Mission, RenderSpec, ReplaySpec, SceneSpec, TrajectorySpec, VioSpec, Waypoint,
};
use relocd_core::trajectory::{self, KeyframeRow, StampedPose};
use relocd_core::util::rng::SimRng;
use relocd_core::util::stats::percentile_of;
use relocd_flight::daemon::stage_stats::StageStats;
use relocd_flight::place::descriptor::Descriptor;

/// Camera rate of the scenarios; every frame is a keyframe (4 keyframes/s as in the default
/// mission, and no frames rendered that the daemon would not look at).
const RATE_HZ: f64 = 4.0;
/// Distance of the first pass from the wall, and how much further out the revisit flies (m).
const FIRST_PASS_STANDOFF_M: f64 = 1.8;
const REVISIT_EXTRA_STANDOFF_M: f64 = 0.5;
/// Largest position offset between the passes (m): the along-wall shift is what remains of it.
const MAX_POSITION_OFFSET_M: f64 = 1.5;
/// First pass: this far along the wall in this long (m, s); the revisit flies back over it,
/// starting and ending `REVISIT_OVERHANG_M` beyond it.
const FIRST_PASS_LENGTH_M: f64 = 2.5;
const FIRST_PASS_S: f64 = 6.0;
const REVISIT_OVERHANG_M: f64 = 1.0;
const REVISIT_S: f64 = 9.0;
/// The kidnap between the passes (s).
const KIDNAP_S: f64 = 2.0;
/// A revisit keyframe shows the first pass's place when at least this share of its scene
/// points is seen by some first-pass keyframe; a retrieved keyframe is right when it sees at
/// least this share, and clearly wrong below [`WRONG_OVERLAP`].
pub const SAME_PLACE_OVERLAP: f64 = 0.5;
pub const WRONG_OVERLAP: f64 = 0.1;
/// Pixel step of the overlap's ray grid (a 31 × 20 grid on 752 × 480 images).
const OVERLAP_GRID_PX: u32 = 24;
/// A merge (or loop) whose relative pose is off by more than this from ground truth is false.
pub const FALSE_MERGE_M: f64 = 0.3;
pub const FALSE_MERGE_DEG: f64 = 3.0;

/// What the sweep covers.
#[derive(Clone, Debug)]
pub struct SweepSpec {
    /// Rooms with a first pass; every angle is flown in each.
    pub rooms: u32,
    /// Negative scenarios (revisits of rooms never seen), spread over the angles.
    pub negatives: u32,
    pub angles_deg: Vec<f64>,
    /// Seeds the rooms: tune on one seed, report on another.
    pub seed: u64,
}

/// How the sweep runs its scenarios.
pub struct SweepOptions {
    pub out: PathBuf,
    pub cache: PathBuf,
    pub textures: PathBuf,
    /// The daemon, stand-in and Python of the replay (`out` is set per scenario).
    pub replay: ReplayOptions,
    /// Daemon parameter overrides, in the layout of `params/default.yaml` (as a mission's
    /// `params`).
    pub params: Option<serde_norway::Value>,
}

/// One room of the sweep and where its flights go (south wall, y = 0; ENU, metres).
#[derive(Clone, Debug)]
struct Room {
    scene: SceneSpec,
    /// Height of the flight and where the first pass starts along the wall.
    z_m: f64,
    start_x_m: f64,
    /// +1: the revisit turns towards +x (east), -1 towards -x.
    turn: f64,
}

fn mix(a: u64, b: u64) -> u64 {
    SimRng::new(a ^ SimRng::new(b).next_u64()).next_u64()
}

impl Room {
    /// Room `index` of the stream `seed` (positives and negatives use different streams).
    fn new(seed: u64, index: u32) -> Room {
        let mut rng = SimRng::new(mix(seed, u64::from(index)));
        let length = 8.5 + 1.5 * rng.uniform();
        let depth = 4.5 + 2.0 * rng.uniform();
        let height = 2.7 + 0.4 * rng.uniform();
        let scene_seed = rng.next_u64();
        let boxes = 1 + rng.below(3) as u32;
        let pillars = rng.below(3) as u32;
        let z_m = 1.2 + 0.4 * rng.uniform();
        let start_x_m = length / 2.0 - FIRST_PASS_LENGTH_M / 2.0 + 0.6 * (rng.uniform() - 0.5);
        let turn = if rng.uniform() < 0.5 { 1.0 } else { -1.0 };
        let mut room = Room {
            scene: SceneSpec {
                room_size_m: [length, depth, height],
                seed: scene_seed,
                boxes,
                pillars,
                keep_clear_m: Vec::new(),
            },
            z_m,
            start_x_m,
            turn,
        };
        // Obstacles keep clear of every path either pass could take at any angle, so that the
        // room is the same whichever angles a sweep flies.
        let reach = REVISIT_OVERHANG_M + MAX_POSITION_OFFSET_M;
        let (x0, x1) = (start_x_m - reach, start_x_m + FIRST_PASS_LENGTH_M + reach);
        let steps = ((x1 - x0) / 0.25).ceil() as usize;
        for i in 0..=steps {
            let x = x0 + (x1 - x0) * i as f64 / steps as f64;
            for y in [
                FIRST_PASS_STANDOFF_M,
                FIRST_PASS_STANDOFF_M + REVISIT_EXTRA_STANDOFF_M,
            ] {
                room.scene.keep_clear_m.push([x, y, z_m]);
            }
        }
        room
    }

    /// A pass along the wall from `x_from` to `x_to` at `standoff_m`, heading `yaw_deg` with a
    /// few degrees of wobble, over `duration_s`.
    fn pass(
        &self,
        x_from: f64,
        x_to: f64,
        standoff_m: f64,
        yaw_deg: f64,
        duration_s: f64,
    ) -> Vec<Waypoint> {
        let wobble = [
            (0.0, 0.0, 0.0),
            (0.05, 0.05, 4.0),
            (-0.05, -0.05, -4.0),
            (0.0, 0.0, 0.0),
        ];
        wobble
            .iter()
            .enumerate()
            .map(|(i, (dy, dz, dyaw))| {
                let s = i as f64 / (wobble.len() - 1) as f64;
                Waypoint {
                    t_s: s * duration_s,
                    position_m: [x_from + (x_to - x_from) * s, standoff_m + dy, self.z_m + dz],
                    yaw_deg: yaw_deg + dyaw,
                }
            })
            .collect()
    }

    fn first_pass(&self) -> Vec<Waypoint> {
        let x = self.start_x_m;
        self.pass(
            x,
            x + FIRST_PASS_LENGTH_M,
            FIRST_PASS_STANDOFF_M,
            -90.0,
            FIRST_PASS_S,
        )
    }

    /// The along-wall shift of the revisit at `angle_deg`: towards where the turned camera
    /// looks from, so the views meet again, within the position offset allowed.
    fn revisit_shift_m(angle_deg: f64) -> f64 {
        let standoff = FIRST_PASS_STANDOFF_M + REVISIT_EXTRA_STANDOFF_M;
        let max_shift = (MAX_POSITION_OFFSET_M.powi(2) - REVISIT_EXTRA_STANDOFF_M.powi(2)).sqrt();
        (standoff * angle_deg.to_radians().tan()).min(max_shift)
    }

    /// The revisit, flown back over the first pass's stretch with the heading turned.
    fn revisit(&self, angle_deg: f64) -> Vec<Waypoint> {
        let shift = -self.turn * Self::revisit_shift_m(angle_deg);
        let x = self.start_x_m + shift;
        self.pass(
            x + FIRST_PASS_LENGTH_M + REVISIT_OVERHANG_M,
            x - REVISIT_OVERHANG_M,
            FIRST_PASS_STANDOFF_M + REVISIT_EXTRA_STANDOFF_M,
            -90.0 + self.turn * angle_deg,
            REVISIT_S,
        )
    }

    /// A rendered part of a flight as its own mission, checked as a mission file would be.
    fn part(
        &self,
        name: String,
        waypoints: Vec<Waypoint>,
        render_seed: u64,
    ) -> Result<Mission, SitlError> {
        let mission = Mission {
            name,
            camera_rate_hz: RATE_HZ,
            dataset: None,
            scene: Some(self.scene.clone()),
            trajectory: Some(TrajectorySpec::Waypoints(waypoints)),
            render: RenderSpec {
                seed: render_seed,
                ..RenderSpec::default()
            },
            vio: VioSpec::default(),
            replay: ReplaySpec { keyframe_every: 1 },
            params: None,
            folder: PathBuf::new(),
            kidnaps: Vec::new(),
            fleet: None,
        };
        mission.validate(Path::new(&mission.name))?;
        Ok(mission)
    }
}

/// One scenario: which room's first pass, which room is revisited and at what angle.
#[derive(Clone, Debug)]
struct Scenario {
    name: String,
    first_room: usize,
    /// `None`: the revisit is in the first room (a positive).
    negative_room: Option<usize>,
    angle_deg: f64,
    seed: u64,
}

/// One verified inter-world loop of a scenario.
#[derive(Clone, Debug, serde::Serialize)]
pub struct LoopOutcome {
    pub query_s: f64,
    pub score: f32,
    /// Relative-pose error against ground truth (m, deg); none for a negative.
    pub error: Option<(f64, f64)>,
    /// The query's overlap with the matched keyframe.
    pub overlap: f64,
    pub pnp_inliers: u32,
    pub view_agreement: f64,
    /// How far its inliers reach (m, see `record::messages::LoopRecord::support_m`).
    pub support_m: f64,
    /// Yaw (deg) of the turned view it was verified on (0: the plain check).
    pub turned_yaw_deg: i32,
}

/// What one scenario gave.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ScenarioResult {
    pub name: String,
    pub negative: bool,
    pub angle_deg: f64,
    pub position_offset_m: f64,
    pub revisit_keyframes: usize,
    /// Revisit keyframes showing the first pass's place (overlap ≥ [`SAME_PLACE_OVERLAP`]).
    pub revisit_queries: usize,
    /// Largest overlap of any revisit keyframe with any first-pass keyframe.
    pub max_overlap: f64,
    /// Flight time of the first revisit keyframe that shows the first pass's place.
    pub first_revisit_s: Option<f64>,
    /// Flight time of the first revisit keyframe at least [`SAME_PLACE_OVERLAP`] of whose own
    /// view some first-pass keyframe saw: the stricter reading, where the camera shows mostly
    /// known scenery, not an old view held as a small part of a wider, oblique one.
    pub first_known_view_s: Option<f64>,
    /// Flight time of the keyframe whose loop joined the revisit's world to the first.
    pub merged_s: Option<f64>,
    pub merge_delay_s: Option<f64>,
    /// `merged_s` after `first_known_view_s`.
    pub known_view_delay_s: Option<f64>,
    /// Relative-pose error of the merging loop against ground truth (m, deg).
    pub merge_error_m: Option<f64>,
    pub merge_error_deg: Option<f64>,
    /// Error of the map's world-to-world transform at the merging loop's two keyframes, from
    /// the graph's final keyframe poses (every loop since included), against ground truth
    /// (m, deg): what the output went on with.
    pub graph_error_m: Option<f64>,
    pub graph_error_deg: Option<f64>,
    /// A negative that merged, or a merge whose loop or whose map transform is off by more
    /// than the false-merge bounds.
    pub false_merge: bool,
    pub inter_world_loops: u64,
    /// Per revisit keyframe: time (s), and its best overlap with a first-pass keyframe as the
    /// share of its own points seen and as the share of the other's points it sees.
    pub overlap_profile: Vec<(f64, f64, f64)>,
    pub loops: Vec<LoopOutcome>,
    /// Inter-world loops of a negative, or off by more than the false-merge bounds.
    pub false_loops: u64,
    /// Retrieval among the first pass's keyframes, by descriptor cosine.
    pub hits_at_1: usize,
    pub hits_at_5: usize,
    /// Per query: the best similarity of a true match and of a clearly wrong one.
    pub best_true_similarity: Vec<f64>,
    pub best_wrong_similarity: Vec<f64>,
    pub keyframes_in_graph: u64,
    pub candidates: u64,
    /// Geometric rejections by reason, and verified loops held for a second opinion.
    pub rejected: std::collections::BTreeMap<String, u64>,
    pub loops_held: u64,
    /// Mean stage times (ms) and their counts, from the daemon's summary.
    pub stage_ms: HashMap<String, (f64, u64)>,
}

/// Figures of one angle.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AngleRow {
    pub angle_deg: f64,
    pub scenarios: usize,
    pub merged: usize,
    pub merge_rate: f64,
    pub delay_median_s: Option<f64>,
    pub delay_max_s: Option<f64>,
    /// Largest merge delay after the first known view (see `ScenarioResult`).
    pub known_view_delay_max_s: Option<f64>,
    pub recall_at_1: Option<f64>,
    pub recall_at_5: Option<f64>,
    pub true_similarity: Option<f64>,
    pub wrong_similarity: Option<f64>,
    pub false_merges: usize,
    pub false_loops: u64,
}

/// Figures of the negative scenarios.
#[derive(Clone, Debug, serde::Serialize)]
pub struct NegativeRow {
    pub scenarios: usize,
    pub false_merges: usize,
    pub false_loops: u64,
    /// Mean over revisit keyframes of the best similarity to the unseen room's first pass.
    pub best_similarity: Option<f64>,
}

/// Per-keyframe cost of the image stages over all scenarios.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CostRow {
    pub keyframes: u64,
    pub descriptor_ms: f64,
    pub features_ms: f64,
    pub search_ms: f64,
    /// Geometric checks per keyframe, and their time per keyframe.
    pub verifications_per_keyframe: f64,
    pub verification_ms: f64,
    /// Descriptor, search and verification per keyframe (features are the store's, needed
    /// whatever the policy).
    pub policy_ms: f64,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct SweepReport {
    pub angles: Vec<AngleRow>,
    pub negatives: NegativeRow,
    pub cost: CostRow,
    pub scenarios: Vec<ScenarioResult>,
}

fn setup(message: String) -> SitlError {
    SitlError::Setup(message)
}

/// The scenarios of a sweep: every angle in every room, then the negatives.
fn scenarios(spec: &SweepSpec) -> Vec<Scenario> {
    let mut out = Vec::new();
    for room in 0..spec.rooms as usize {
        for (a, &angle_deg) in spec.angles_deg.iter().enumerate() {
            out.push(Scenario {
                name: format!("room{room}-{angle_deg:.0}deg"),
                first_room: room,
                negative_room: None,
                angle_deg,
                seed: mix(spec.seed, (room * 100 + a) as u64),
            });
        }
    }
    for k in 0..spec.negatives as usize {
        let angle_deg = spec.angles_deg[k % spec.angles_deg.len()];
        out.push(Scenario {
            name: format!("negative{k}-{angle_deg:.0}deg"),
            first_room: k % spec.rooms.max(1) as usize,
            negative_room: Some(k),
            angle_deg,
            seed: mix(spec.seed ^ 0x4e45_4741_5449_5645, k as u64),
        });
    }
    out
}

/// Joins two rendered parts into one ASL sequence in `root`: the first part, `KIDNAP_S` of
/// kidnap frames (the last image again; the replay blanks them) while the vehicle is carried
/// to the second part's start, then the second part. Returns the kidnap window.
fn join_parts(first: &Sequence, second: &Sequence, root: &Path) -> Result<Kidnap, SitlError> {
    let _ = std::fs::remove_dir_all(root);
    let writer = AslWriter::create(root, &euroc_cameras(RATE_HZ))?;
    let period_ns = (1e9 / RATE_HZ).round() as i64;
    let (Some(last), Some(next)) = (first.frames.last(), second.frames.first()) else {
        return Err(setup("a rendered part has no frames".to_string()));
    };
    let t0 = first.frames[0].t_ns;
    let fill = (KIDNAP_S * RATE_HZ).round() as i64;
    let mut frames: Vec<Frame> = first.frames.clone();
    for k in 1..=fill {
        let s = k as f64 / (fill + 1) as f64;
        frames.push(Frame {
            t_ns: last.t_ns + k * period_ns,
            truth_imu: Isometry3::from_parts(
                Translation3::from(
                    last.truth_imu
                        .translation
                        .vector
                        .lerp(&next.truth_imu.translation.vector, s),
                ),
                last.truth_imu.rotation.slerp(&next.truth_imu.rotation, s),
            ),
            ..last.clone()
        });
    }
    let shift = last.t_ns + (fill + 1) * period_ns - next.t_ns;
    frames.extend(second.frames.iter().map(|f| Frame {
        t_ns: f.t_ns + shift,
        ..f.clone()
    }));
    for f in &frames {
        for (cam, src) in [(0, &f.left), (1, &f.right)] {
            let dst = writer.image_path(cam, f.t_ns);
            if std::fs::hard_link(src, &dst).is_err() {
                std::fs::copy(src, &dst).map_err(|source| SitlError::Io {
                    what: "copying a rendered image to",
                    path: dst.clone(),
                    source,
                })?;
            }
        }
    }
    let stamps: Vec<i64> = frames.iter().map(|f| f.t_ns).collect();
    writer.write_index(0, &stamps)?;
    writer.write_index(1, &stamps)?;
    let truth: Vec<StampedPose> = frames
        .iter()
        .map(|f| StampedPose {
            t_ns: f.t_ns,
            world_from_body: f.truth_imu,
        })
        .collect();
    writer.write_groundtruth(&truth)?;
    // A millisecond early at both ends: the first kidnap frame is inside, the first frame of
    // the second part is not.
    let secs = |t: i64| (t - t0) as f64 * 1e-9 - 1e-3;
    Ok(Kidnap {
        start_s: secs(last.t_ns + period_ns),
        end_s: secs(next.t_ns + shift),
        restart: false,
        compact_map: false,
    })
}

/// A rendered part of a flight and its keyframes' descriptors.
struct Part {
    seq: Sequence,
    descriptors: Vec<Vec<f32>>,
}

fn describe_part(seq: Sequence, descriptor: &mut Descriptor) -> Result<Part, SitlError> {
    let mut descriptors = Vec::with_capacity(seq.frames.len());
    for f in &seq.frames {
        let img =
            opencv::imgcodecs::imread(f.left.as_os_str(), opencv::imgcodecs::IMREAD_GRAYSCALE)
                .map_err(|source| SitlError::OpenCv {
                    path: f.left.clone(),
                    source,
                })?;
        let d = descriptor
            .describe(&img)
            .map_err(|source| SitlError::Describe {
                path: f.left.clone(),
                source,
            })?;
        descriptors.push(d);
    }
    Ok(Part { seq, descriptors })
}

/// Renders (or finds in the cache) a part of a flight and describes its keyframes.
fn render_part(
    mission: &Mission,
    options: &SweepOptions,
    descriptor: &mut Descriptor,
) -> Result<Part, SitlError> {
    let seq = sequence::prepare_sequence(mission, &options.cache, &options.textures)?;
    describe_part(seq, descriptor)
}

/// Overlap of every second-part keyframe (rows) with every first-part keyframe (columns), both
/// ways round: (share of the second view's points the first sees, and the other way).
fn overlaps(
    scene: &Scene,
    cam: &CameraInfo,
    first: &Sequence,
    second: &Sequence,
) -> Vec<Vec<(f64, f64)>> {
    let points = |seq: &Sequence| -> Vec<Vec<Point3<f64>>> {
        seq.frames
            .iter()
            .map(|f| scene.view_points(cam, &f.truth_imu, OVERLAP_GRID_PX))
            .collect()
    };
    let (first_points, second_points) = (points(first), points(second));
    second
        .frames
        .iter()
        .zip(&second_points)
        .map(|(q, q_points)| {
            first
                .frames
                .iter()
                .zip(&first_points)
                .map(|(m, m_points)| {
                    (
                        scene.visible_share(cam, &m.truth_imu, q_points),
                        scene.visible_share(cam, &q.truth_imu, m_points),
                    )
                })
                .collect()
        })
        .collect()
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    f64::from(relocd_flight::place::detector::dot_f32(a, b))
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// The relative-pose error (m, deg) of a loop against the true poses of its keyframes.
fn loop_error(
    l: &relocd_core::recorded::LoopRecord,
    truth: &HashMap<i64, Isometry3<f64>>,
) -> Option<(f64, f64)> {
    let (q, m) = (truth.get(&l.query_t_ns)?, truth.get(&l.matched_t_ns)?);
    let [x, y, z] = l.query_from_matched_m;
    let [qx, qy, qz, qw] = l.query_from_matched_xyzw;
    let measured = Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz)),
    );
    Some(relative_pose_error(&measured, q, m))
}

/// How far (m, deg) an estimate of `query_from_matched` is from the truth, given the true poses
/// of the two keyframes.
fn relative_pose_error(
    query_from_matched: &Isometry3<f64>,
    true_query: &Isometry3<f64>,
    true_matched: &Isometry3<f64>,
) -> (f64, f64) {
    let error = query_from_matched.inverse() * (true_query.inverse() * true_matched);
    (
        error.translation.vector.norm(),
        error.rotation.angle().to_degrees(),
    )
}

/// The error (m, deg) of the map's world-to-world transform at a loop's two keyframes: their
/// relative pose in the graph's final trajectory `rows` against the true one. `None` when
/// either is missing or they ended in different sets.
fn graph_error(
    rows: &[KeyframeRow],
    query_id: u64,
    matched_id: u64,
    truth: &HashMap<i64, Isometry3<f64>>,
) -> Option<(f64, f64)> {
    let find = |id: u64| rows.iter().find(|r| r.id == id);
    let (q, m) = (find(query_id)?, find(matched_id)?);
    if q.reference != m.reference {
        return None;
    }
    let (tq, tm) = (truth.get(&q.t_ns)?, truth.get(&m.t_ns)?);
    let mapped = q.ref_from_body.inverse() * m.ref_from_body;
    Some(relative_pose_error(&mapped, tq, tm))
}

/// Runs one scenario through the daemon and measures it (`scene`: the room of both parts, for
/// the overlap; none for a negative).
fn run_scenario(
    s: &Scenario,
    first: &Part,
    second: &Part,
    scene: Option<&Scene>,
    position_offset_m: f64,
    options: &SweepOptions,
) -> Result<ScenarioResult, SitlError> {
    let dir = options.out.join("scenarios").join(&s.name);
    let kidnap = join_parts(&first.seq, &second.seq, &dir.join("sequence"))?;
    let mission = Mission {
        name: format!("viewpoint-{}", s.name),
        camera_rate_hz: RATE_HZ,
        dataset: Some(dir.join("sequence")),
        scene: None,
        trajectory: None,
        render: RenderSpec::default(),
        vio: VioSpec {
            seed: s.seed,
            ..VioSpec::default()
        },
        replay: ReplaySpec { keyframe_every: 1 },
        params: options.params.clone(),
        folder: PathBuf::new(),
        kidnaps: vec![kidnap.clone()],
        fleet: None,
    };
    let seq = sequence::prepare_sequence(&mission, &options.cache, &options.textures)?;
    let vio = sequence::vio_poses(&mission, &seq)?;
    let replay_options = ReplayOptions {
        out: dir.clone(),
        ..options.replay.clone()
    };
    // The sweep prints a line per scenario; the replay's own lines would drown them.
    let record = replay::run_replay(&mission, &seq, &vio, &replay_options, &mut |_| {})?;
    let sitl_report = report::build_report(&mission, &seq, &record, false, &dir)?;
    let report_file = dir.join("report.json");
    let text = serde_json::to_string_pretty(&sitl_report)
        .map_err(|e| setup(format!("encoding {}: {e}", report_file.display())))?;
    std::fs::write(&report_file, text).map_err(|source| SitlError::Io {
        what: "writing",
        path: report_file.clone(),
        source,
    })?;
    let stages: StageStats = record.summary.stages.clone().unwrap_or_default();

    let t0 = seq.frames[0].t_ns;
    let secs = |t: i64| (t - t0) as f64 * 1e-9;
    let imu_from_flu = flu_from_imu().inverse();
    let truth: HashMap<i64, Isometry3<f64>> = seq
        .frames
        .iter()
        .map(|f| (f.t_ns, f.truth_imu * imu_from_flu))
        .collect();
    // The second part's frames in the joined sequence are its last ones.
    let offset = seq.frames.len() - second.seq.frames.len();
    let revisit_t: Vec<i64> = seq.frames[offset..].iter().map(|f| f.t_ns).collect();

    let both = match scene {
        Some(scene) => overlaps(scene, &euroc_cameras(RATE_HZ)[0], &first.seq, &second.seq),
        None => vec![vec![(0.0, 0.0); first.seq.frames.len()]; second.seq.frames.len()],
    };
    let profile: Vec<(f64, f64, f64)> = both
        .iter()
        .zip(&revisit_t)
        .map(|(row, t)| {
            let best = |f: fn(&(f64, f64)) -> f64| row.iter().map(f).fold(0.0, f64::max);
            (secs(*t), best(|o| o.0), best(|o| o.1))
        })
        .collect();
    let overlap: Vec<Vec<f64>> = both
        .iter()
        .map(|row| row.iter().map(|o| o.0.max(o.1)).collect())
        .collect();
    let mut result = ScenarioResult {
        name: s.name.clone(),
        negative: s.negative_room.is_some(),
        angle_deg: s.angle_deg,
        position_offset_m,
        revisit_keyframes: revisit_t.len(),
        revisit_queries: 0,
        max_overlap: 0.0,
        first_revisit_s: None,
        first_known_view_s: profile
            .iter()
            .find(|p| p.1 >= SAME_PLACE_OVERLAP)
            .map(|p| p.0),
        merged_s: None,
        merge_delay_s: None,
        known_view_delay_s: None,
        merge_error_m: None,
        merge_error_deg: None,
        graph_error_m: None,
        graph_error_deg: None,
        false_merge: false,
        inter_world_loops: 0,
        overlap_profile: profile,
        loops: Vec::new(),
        false_loops: 0,
        hits_at_1: 0,
        hits_at_5: 0,
        best_true_similarity: Vec::new(),
        best_wrong_similarity: Vec::new(),
        keyframes_in_graph: stages.keyframes_in_graph,
        candidates: stages.candidates,
        rejected: stages.loops_rejected.clone(),
        loops_held: stages.loops_held,
        stage_ms: stages
            .latency
            .iter()
            .map(|(k, v)| (k.clone(), (v.mean_ms, v.count)))
            .collect(),
    };
    for (r, row) in overlap.iter().enumerate() {
        let best = row.iter().copied().fold(0.0, f64::max);
        result.max_overlap = result.max_overlap.max(best);
        let sims: Vec<f64> = first
            .descriptors
            .iter()
            .map(|d| cosine(&second.descriptors[r], d))
            .collect();
        let best_of = |keep: &dyn Fn(f64) -> bool| {
            sims.iter()
                .zip(row)
                .filter(|(_, o)| keep(**o))
                .map(|(s, _)| *s)
                .reduce(f64::max)
        };
        if let Some(w) = best_of(&|o| o < WRONG_OVERLAP) {
            result.best_wrong_similarity.push(w);
        }
        if best < SAME_PLACE_OVERLAP {
            continue;
        }
        result.revisit_queries += 1;
        if result.first_revisit_s.is_none() {
            result.first_revisit_s = Some(secs(revisit_t[r]));
        }
        let mut ranked: Vec<usize> = (0..sims.len()).collect();
        ranked.sort_by(|a, b| sims[*b].total_cmp(&sims[*a]));
        let hit = |k: usize| ranked.iter().take(k).any(|&m| row[m] >= SAME_PLACE_OVERLAP);
        result.hits_at_1 += usize::from(hit(1));
        result.hits_at_5 += usize::from(hit(5));
        if let Some(t) = best_of(&|o| o >= SAME_PLACE_OVERLAP) {
            result.best_true_similarity.push(t);
        }
    }
    let off =
        |e: Option<(f64, f64)>| e.is_none_or(|(m, d)| m > FALSE_MERGE_M || d > FALSE_MERGE_DEG);
    let first_index: HashMap<i64, usize> = seq.frames[..first.seq.frames.len()]
        .iter()
        .enumerate()
        .map(|(i, f)| (f.t_ns, i))
        .collect();
    let revisit_index: HashMap<i64, usize> =
        revisit_t.iter().enumerate().map(|(i, t)| (*t, i)).collect();
    for l in stages
        .loops
        .iter()
        .filter(|l| l.query_world != l.matched_world)
    {
        result.inter_world_loops += 1;
        let error = (!result.negative).then(|| loop_error(l, &truth)).flatten();
        if result.negative || off(error) {
            result.false_loops += 1;
        }
        let seen = revisit_index
            .get(&l.query_t_ns)
            .zip(first_index.get(&l.matched_t_ns))
            .map_or(0.0, |(r, m)| overlap[*r][*m]);
        result.loops.push(LoopOutcome {
            query_s: secs(l.query_t_ns),
            score: l.score,
            error,
            overlap: seen,
            pnp_inliers: l.pnp_inliers,
            view_agreement: l.view_agreement,
            support_m: l.support_m,
            turned_yaw_deg: l.turned_yaw_deg,
        });
    }
    // World 1 is the revisit's (the VIO's second session).
    if let Some(m) = stages
        .merges
        .iter()
        .find(|m| m.world == 1 && m.reference == 0)
    {
        result.merged_s = Some(secs(m.t_ns));
        result.merge_delay_s = result.first_revisit_s.map(|r| secs(m.t_ns) - r);
        result.known_view_delay_s = result.first_known_view_s.map(|r| secs(m.t_ns) - r);
        let error = stages
            .loops
            .iter()
            .find(|l| l.query_id == m.query_id && l.matched_id == m.matched_id)
            .and_then(|l| loop_error(l, &truth));
        result.merge_error_m = error.map(|e| e.0);
        result.merge_error_deg = error.map(|e| e.1);
        let rows = trajectory::read_keyframes_csv(&record.trajectory_csv)?;
        let mapped = graph_error(&rows, m.query_id, m.matched_id, &truth);
        result.graph_error_m = mapped.map(|e| e.0);
        result.graph_error_deg = mapped.map(|e| e.1);
        result.false_merge = result.negative || off(error) || off(mapped);
    }
    Ok(result)
}

/// Runs the sweep; `print` gets progress lines.
pub fn run_sweep(
    spec: &SweepSpec,
    options: &SweepOptions,
    descriptor: &mut Descriptor,
    print: &mut dyn FnMut(&str),
) -> Result<SweepReport, SitlError> {
    if spec.angles_deg.is_empty() || spec.rooms == 0 {
        return Err(setup(
            "the sweep needs at least one room and one angle".to_string(),
        ));
    }
    if let Some(a) = spec.angles_deg.iter().find(|a| !(0.0..=80.0).contains(*a)) {
        return Err(setup(format!("angle {a} deg is outside [0, 80]")));
    }
    let rooms: Vec<Room> = (0..spec.rooms).map(|i| Room::new(spec.seed, i)).collect();
    let unseen: Vec<Room> = (0..spec.negatives)
        .map(|i| Room::new(spec.seed ^ 0x554e_5345_454e, i))
        .collect();
    let list = scenarios(spec);
    let mut firsts: HashMap<usize, (Part, Scene)> = HashMap::new();
    let mut results = Vec::with_capacity(list.len());
    for (i, s) in list.iter().enumerate() {
        let room = &rooms[s.first_room];
        if let std::collections::hash_map::Entry::Vacant(slot) = firsts.entry(s.first_room) {
            let part = room.part(
                format!("vp{}-r{}-first", spec.seed, s.first_room),
                room.first_pass(),
                1,
            )?;
            let path: Vec<nalgebra::Vector3<f64>> = super::flight::body_poses(&part)?
                .iter()
                .map(|p| p.world_from_body.translation.vector)
                .collect();
            let scene = Scene::build(&part, &options.textures, &path)?;
            slot.insert((render_part(&part, options, descriptor)?, scene));
        }
        let (revisit_room, label) = match s.negative_room {
            None => (room, format!("r{}", s.first_room)),
            Some(k) => (&unseen[k], format!("u{k}")),
        };
        let part = revisit_room.part(
            format!("vp{}-{label}-{:.0}deg", spec.seed, s.angle_deg),
            revisit_room.revisit(s.angle_deg),
            2,
        )?;
        let second = render_part(&part, options, descriptor)?;
        let (first, scene) = &firsts[&s.first_room];
        let shift = Room::revisit_shift_m(s.angle_deg);
        let offset = shift.hypot(REVISIT_EXTRA_STANDOFF_M);
        let scene = s.negative_room.is_none().then_some(scene);
        let r = run_scenario(s, first, &second, scene, offset, options)?;
        print(&format!(
            "viewpoint {}/{}: {} ({}): first revisit {}, merged {}, R@1 {}/{}, {} inter-world loops ({} false){}",
            i + 1,
            list.len(),
            s.name,
            if r.negative { "negative" } else { "positive" },
            r.first_revisit_s
                .map_or("-".to_string(), |t| format!("{t:.2} s")),
            r.merge_delay_s
                .map(|d| format!("{d:+.2} s after it"))
                .or(r.merged_s.map(|t| format!("at {t:.2} s")))
                .unwrap_or_else(|| "no".to_string()),
            r.hits_at_1,
            r.revisit_queries,
            r.inter_world_loops,
            r.false_loops,
            if r.false_merge { ", FALSE MERGE" } else { "" }
        ));
        results.push(r);
    }
    Ok(summarise(spec, results))
}

fn summarise(spec: &SweepSpec, scenarios: Vec<ScenarioResult>) -> SweepReport {
    let angles = spec
        .angles_deg
        .iter()
        .map(|&angle_deg| {
            let of: Vec<&ScenarioResult> = scenarios
                .iter()
                .filter(|r| !r.negative && r.angle_deg == angle_deg)
                .collect();
            let merged = of.iter().filter(|r| r.merged_s.is_some()).count();
            let mut delays: Vec<f64> = of.iter().filter_map(|r| r.merge_delay_s).collect();
            let queries: usize = of.iter().map(|r| r.revisit_queries).sum();
            let recall = |hits: usize| (queries > 0).then(|| hits as f64 / queries as f64);
            let all = |f: &dyn Fn(&ScenarioResult) -> &Vec<f64>| {
                mean(
                    &of.iter()
                        .flat_map(|r| f(r).iter().copied())
                        .collect::<Vec<_>>(),
                )
            };
            AngleRow {
                angle_deg,
                scenarios: of.len(),
                merged,
                merge_rate: merged as f64 / of.len().max(1) as f64,
                delay_median_s: (!delays.is_empty()).then(|| percentile_of(&mut delays, 0.5)),
                delay_max_s: delays.iter().copied().reduce(f64::max),
                known_view_delay_max_s: of
                    .iter()
                    .filter_map(|r| r.known_view_delay_s)
                    .reduce(f64::max),
                recall_at_1: recall(of.iter().map(|r| r.hits_at_1).sum()),
                recall_at_5: recall(of.iter().map(|r| r.hits_at_5).sum()),
                true_similarity: all(&|r| &r.best_true_similarity),
                wrong_similarity: all(&|r| &r.best_wrong_similarity),
                false_merges: of.iter().filter(|r| r.false_merge).count(),
                false_loops: of.iter().map(|r| r.false_loops).sum(),
            }
        })
        .collect();
    let neg: Vec<&ScenarioResult> = scenarios.iter().filter(|r| r.negative).collect();
    let negatives = NegativeRow {
        scenarios: neg.len(),
        false_merges: neg.iter().filter(|r| r.false_merge).count(),
        false_loops: neg.iter().map(|r| r.false_loops).sum(),
        best_similarity: mean(
            &neg.iter()
                .flat_map(|r| r.best_wrong_similarity.iter().copied())
                .collect::<Vec<_>>(),
        ),
    };
    let keyframes: u64 = scenarios.iter().map(|r| r.keyframes_in_graph).sum();
    let per_kf = |stage: &str| {
        let total: f64 = scenarios
            .iter()
            .filter_map(|r| r.stage_ms.get(stage))
            .map(|(ms, n)| ms * *n as f64)
            .sum();
        total / keyframes.max(1) as f64
    };
    let checks: u64 = scenarios
        .iter()
        .filter_map(|r| r.stage_ms.get("geometry"))
        .map(|(_, n)| n)
        .sum();
    let (descriptor_ms, search_ms, verification_ms) =
        (per_kf("descriptor"), per_kf("detect"), per_kf("geometry"));
    let cost = CostRow {
        keyframes,
        descriptor_ms,
        features_ms: per_kf("features"),
        search_ms,
        verifications_per_keyframe: checks as f64 / keyframes.max(1) as f64,
        verification_ms,
        policy_ms: descriptor_ms + search_ms + verification_ms,
    };
    SweepReport {
        angles,
        negatives,
        cost,
        scenarios,
    }
}

/// The sweep's table, a line each.
pub fn table_lines(r: &SweepReport) -> Vec<String> {
    let f = |x: Option<f64>, d: usize| x.map_or("-".to_string(), |v| format!("{v:.d$}"));
    let mut lines = vec![
        "angle  scenarios  merged  rate   delay median/max s  (known view max)  R@1    R@5    sim true/wrong  false merges (loops)".to_string(),
    ];
    for a in &r.angles {
        lines.push(format!(
            "{:>4.0}°  {:>9}  {:>6}  {:>4.2}   {:>6}/{:<6}          ({:>6})         {:>5}  {:>5}  {:>5}/{:<5}     {} ({})",
            a.angle_deg,
            a.scenarios,
            a.merged,
            a.merge_rate,
            f(a.delay_median_s, 2),
            f(a.delay_max_s, 2),
            f(a.known_view_delay_max_s, 2),
            f(a.recall_at_1, 2),
            f(a.recall_at_5, 2),
            f(a.true_similarity, 3),
            f(a.wrong_similarity, 3),
            a.false_merges,
            a.false_loops
        ));
    }
    let n = &r.negatives;
    lines.push(format!(
        "negatives: {} scenarios, {} false merges ({} false loops), best similarity to the unseen room {}",
        n.scenarios,
        n.false_merges,
        n.false_loops,
        f(n.best_similarity, 3)
    ));
    let c = &r.cost;
    lines.push(format!(
        "per keyframe ({} keyframes): descriptor {:.1} ms, search {:.2} ms, {:.2} verifications {:.1} ms (features {:.1} ms)",
        c.keyframes, c.descriptor_ms, c.search_ms, c.verifications_per_keyframe, c.verification_ms, c.features_ms
    ));
    lines
}

/// Merge rate and Recall@1 against the heading change.
pub fn plot_sweep(r: &SweepReport, title: &str, path: &Path) -> Result<(), plot::PlotError> {
    let line = |f: &dyn Fn(&AngleRow) -> Option<f64>| {
        vec![
            r.angles
                .iter()
                .filter_map(|a| f(a).map(|y| (a.angle_deg, y)))
                .collect::<Vec<_>>(),
        ]
    };
    let series = [
        plot::Series {
            label: "kidnaps merged".to_string(),
            colour: plot::colour(0),
            width_px: 3,
            lines: line(&|a| Some(a.merge_rate)),
        },
        plot::Series {
            label: "Recall@1 of revisit keyframes".to_string(),
            colour: plot::colour(2),
            width_px: 2,
            lines: line(&|a| a.recall_at_1),
        },
        plot::Series {
            label: "Recall@5".to_string(),
            colour: plot::colour(1),
            width_px: 1,
            lines: line(&|a| a.recall_at_5),
        },
    ];
    let max_angle = r.angles.iter().map(|a| a.angle_deg).fold(0.0, f64::max);
    let chart = plot::Chart {
        title,
        x_label: "heading change from the first pass (deg)",
        y_label: "fraction",
        x_range: plot::padded(0.0, max_angle.max(1.0), 0.03),
        y_range: 0.0..1.05,
        size_px: (640, 460),
    };
    plot::draw(path, &chart, &[], &series)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// The map error compares the two keyframes' relative pose in the final trajectory with the
    /// true one, whatever frame each is in; a set apart, or a keyframe missing, gives none.
    #[test]
    fn graph_error_measures_the_relative_pose_of_the_merging_pair() {
        let row = |id, t_ns, reference, ref_from_body| KeyframeRow {
            t_ns,
            id,
            world: 0,
            reference,
            ref_from_body,
        };
        let true_q = Isometry3::new(Vector3::new(1.0, 2.0, 0.5), Vector3::new(0.0, 0.0, 0.3));
        let true_m = Isometry3::new(Vector3::new(3.0, 1.0, 0.5), Vector3::new(0.0, 0.0, -0.4));
        let truth = HashMap::from([(10, true_q), (20, true_m)]);
        // The map in another frame, with the query turned 2° about z too far.
        let map_from_truth =
            Isometry3::new(Vector3::new(-5.0, 0.5, 0.0), Vector3::new(0.0, 0.0, 1.0));
        let turned = Isometry3::rotation(Vector3::new(0.0, 0.0, 2f64.to_radians()));
        let rows = vec![
            row(1, 10, 0, map_from_truth * true_q * turned),
            row(2, 20, 0, map_from_truth * true_m),
        ];
        let (m, deg) = graph_error(&rows, 1, 2, &truth).expect("both keyframes in one set");
        assert!((deg - 2.0).abs() < 1e-9, "{deg}°");
        assert!(
            m > 0.01,
            "a turn at the query moves the matched keyframe: {m} m"
        );
        let exact = vec![
            row(1, 10, 0, map_from_truth * true_q),
            row(2, 20, 0, map_from_truth * true_m),
        ];
        let (m, deg) = graph_error(&exact, 1, 2, &truth).expect("both keyframes in one set");
        assert!(m < 1e-9 && deg < 1e-6, "{m} m, {deg}°");
        let apart = vec![row(1, 10, 0, true_q), row(2, 20, 1, true_m)];
        assert_eq!(graph_error(&apart, 1, 2, &truth), None);
        assert_eq!(graph_error(&exact, 1, 3, &truth), None);
    }

    #[test]
    fn revisits_keep_within_the_offset_and_the_room() {
        for index in 0..20 {
            let room = Room::new(7, index);
            room.part("first".into(), room.first_pass(), 1)
                .expect("the first pass is a valid mission");
            for angle in [0.0, 15.0, 30.0, 45.0, 60.0, 80.0] {
                let shift = Room::revisit_shift_m(angle);
                assert!(shift.hypot(REVISIT_EXTRA_STANDOFF_M) <= MAX_POSITION_OFFSET_M + 1e-9);
                let revisit = room.revisit(angle);
                room.part("revisit".into(), revisit.clone(), 2)
                    .expect("the revisit stays inside the room");
                // The heading is turned by the angle (the wobble aside), towards the shift.
                assert!((revisit[0].yaw_deg - (-90.0 + room.turn * angle)).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn scenarios_cover_every_angle_in_every_room_then_the_negatives() {
        let spec = SweepSpec {
            rooms: 3,
            negatives: 4,
            angles_deg: vec![0.0, 30.0],
            seed: 1,
        };
        let list = scenarios(&spec);
        assert_eq!(list.len(), 3 * 2 + 4);
        assert!(list[..6].iter().all(|s| s.negative_room.is_none()));
        assert!(list[6..].iter().all(|s| s.negative_room.is_some()));
        let names: std::collections::HashSet<&str> = list.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names.len(), list.len(), "scenario names are unique");
    }
}
