//! The SITL report: what the daemon did with the replay, measured against ground truth from
//! three sources that do not share code with the daemon's output path: the poses the
//! flight-controller stand-in recorded (`.tlog`), the daemon's final keyframe trajectory, and
//! the replay's own record of what it published.
//!
//! ATE is the RMSE of positions after one rigid alignment (Horn/Umeyama, no scale), as
//! `evo_ape tum gt.tum out.tum -a` computes it; RPE is the RMSE of the translation error of
//! relative poses [`RPE_SPAN_S`] apart within one world.

// Frames are spelled as in the maths: `a_T_b` is the pose of frame b in frame a.
#![allow(non_snake_case)]

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use mavlink::dialects::ardupilotmega::MavMessage;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{CV_8UC3, Mat, Point, Scalar};
use opencv::imgproc;

use super::mission::Mission;
use super::replay::{PublishedSample, ReplayRecord, Sequence, SitlError};
use super::tlog::{TlogRecord, read_tlog};
use crate::calibration::CameraCalibration;
use crate::dataset::AslReader;
use crate::metrics::LatencySummary;
use crate::place_eval::SamePlace;
use crate::trajectory::{self, KeyframeRow, StampedPose};

/// Span of the relative-pose error.
pub const RPE_SPAN_S: f64 = 1.0;
/// A pose change this much larger than the true motion between two consecutive outputs is a
/// jump the autopilot must be told about (by `reset_counter`).
pub const JUMP_M: f64 = 0.25;
/// relocd's MAVLink component (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).
const RELOCD_COMPONENT: u8 = 197;

/// One kidnap of the mission and how the daemon recovered from it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct KidnapOutcome {
    pub start_s: f64,
    pub end_s: f64,
    /// The world the VIO re-initialised into after the kidnap.
    pub world: u32,
    /// Flight time of the world's first keyframe that shows a place an earlier world saw.
    pub first_revisit_s: Option<f64>,
    /// Flight time of the keyframe whose loop joined the world to the first world's set.
    pub merged_s: Option<f64>,
    pub merge_delay_from_end_s: Option<f64>,
    pub merge_delay_from_revisit_s: Option<f64>,
    /// `direct`, or `chained` through other worlds.
    pub merge_link: Option<String>,
}

/// Wall-clock figures: they describe this machine and this run, and differ between runs.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TimingFigures {
    pub replay_s: f64,
    pub realtime_factor: f64,
    pub daemon_cpu_cores: f64,
    pub peak_rss_mb: f64,
    pub latency: BTreeMap<String, LatencySummary>,
}

/// The report (`report.json`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SitlReport {
    pub mission: String,
    pub mode: String,
    pub flight_s: f64,
    pub vio_samples: usize,
    pub keyframes: u64,
    pub keyframes_in_graph: u64,
    pub keyframes_dropped: u64,
    pub loop_candidates: u64,
    pub loops_accepted: u64,
    pub loops_rejected: u64,
    pub loops_rejected_by_reason: BTreeMap<String, u64>,
    pub worlds_created: u64,
    pub worlds_unmerged: u64,
    pub kidnaps: Vec<KidnapOutcome>,
    pub max_merge_delay_s: Option<f64>,
    pub ate_raw_m: f64,
    pub ate_corrected_m: f64,
    pub ate_output_m: Option<f64>,
    pub rpe_raw_m: f64,
    pub rpe_corrected_m: f64,
    pub rpe_output_m: Option<f64>,
    /// Output samples the online ATE covers (their world was merged when they were sent).
    pub output_poses_merged: usize,
    pub output_poses: usize,
    pub reset_steps: u64,
    /// VIO re-initialisations plus merges of the world being flown.
    pub expected_reset_steps: u64,
    /// Output jumps above [`JUMP_M`] without a `reset_counter` step.
    pub unflagged_jumps: u64,
    pub bytes_per_keyframe: f64,
    pub timing: TimingFigures,
}

fn err(message: String) -> SitlError {
    SitlError::Setup(message)
}

fn positions(poses: &[Isometry3<f64>]) -> Vec<Vector3<f64>> {
    poses.iter().map(|p| p.translation.vector).collect()
}

/// RMSE of residuals after one alignment of `est` onto `truth`; 0 for fewer than 3 poses.
fn ate(
    est: &[Isometry3<f64>],
    truth: &[Isometry3<f64>],
) -> Result<(f64, Isometry3<f64>), SitlError> {
    if est.len() < 3 {
        return Ok((0.0, Isometry3::identity()));
    }
    let (e, t) = (positions(est), positions(truth));
    let align = trajectory::align_rigid(&e, &t)?;
    Ok((trajectory::ate_rmse_m(&e, &t)?, align))
}

/// Squared translation errors of relative poses `span` samples apart, within runs of one group.
fn rpe_squares(
    est: &[Isometry3<f64>],
    truth: &[Isometry3<f64>],
    group: &[u32],
    t_ns: &[i64],
) -> Vec<f64> {
    let span_ns = (RPE_SPAN_S * 1e9) as i64;
    let mut out = Vec::new();
    let mut j = 0;
    for i in 0..est.len() {
        j = j.max(i);
        while j < est.len() && t_ns[j] - t_ns[i] < span_ns {
            j += 1;
        }
        if j >= est.len() || group[j] != group[i] || (t_ns[j] - t_ns[i]) > 2 * span_ns {
            continue;
        }
        let d_est = est[i].inverse() * est[j];
        let d_true = truth[i].inverse() * truth[j];
        out.push((d_est.translation.vector - d_true.translation.vector).norm_squared());
    }
    out
}

fn rms(squares: &[f64]) -> f64 {
    if squares.is_empty() {
        0.0
    } else {
        (squares.iter().sum::<f64>() / squares.len() as f64).sqrt()
    }
}

/// A pose the stand-in received.
struct OutputPose {
    t_us: u64,
    /// ENU/FLU as relocd meant it (converted back from NED/FRD).
    ref_T_body: Isometry3<f64>,
    reset_counter: u8,
}

/// NED/FRD back to ENU/FLU: both frame swaps are their own inverses, so the daemon's forward
/// conversion applied again undoes it.
fn ned_frd_to_enu_flu(x: f64, y: f64, z: f64, q_ned_frd: UnitQuaternion<f64>) -> Isometry3<f64> {
    use crate::fc_link::frames;
    let position = frames::enu_to_ned(&Vector3::new(x, y, z));
    let attitude = frames::attitude_enu_flu_to_ned_frd(&q_ned_frd);
    Isometry3::from_parts(Translation3::from(position), attitude)
}

fn output_poses(records: &[TlogRecord]) -> Vec<OutputPose> {
    records
        .iter()
        .filter(|r| r.component == RELOCD_COMPONENT)
        .filter_map(|r| match &r.message {
            MavMessage::VISION_POSITION_ESTIMATE(v) => {
                let q = UnitQuaternion::from_euler_angles(
                    f64::from(v.roll),
                    f64::from(v.pitch),
                    f64::from(v.yaw),
                );
                Some(OutputPose {
                    t_us: r.t_us,
                    ref_T_body: ned_frd_to_enu_flu(
                        f64::from(v.x),
                        f64::from(v.y),
                        f64::from(v.z),
                        q,
                    ),
                    reset_counter: v.reset_counter,
                })
            }
            MavMessage::ODOMETRY(o) => {
                let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    f64::from(o.q[0]),
                    f64::from(o.q[1]),
                    f64::from(o.q[2]),
                    f64::from(o.q[3]),
                ));
                Some(OutputPose {
                    t_us: r.t_us,
                    ref_T_body: ned_frd_to_enu_flu(
                        f64::from(o.x),
                        f64::from(o.y),
                        f64::from(o.z),
                        q,
                    ),
                    reset_counter: o.reset_counter,
                })
            }
            _ => None,
        })
        .collect()
}

/// Builds the report and writes its files (`report.json`, TUM trajectories, plots) into `out`.
pub fn build_report(
    mission: &Mission,
    seq: &Sequence,
    record: &ReplayRecord,
    realtime: bool,
    out: &Path,
) -> Result<SitlReport, SitlError> {
    let samples = &record.samples;
    let t0 = samples
        .first()
        .map(|s| s.t_ns)
        .ok_or_else(|| err("the replay published nothing".to_string()))?;
    let flight_s = (samples[samples.len() - 1].t_ns - t0) as f64 * 1e-9;
    let secs = |t_ns: i64| (t_ns - t0) as f64 * 1e-9;
    let stages = record.summary.stages.clone().unwrap_or_default();
    let by_time: HashMap<i64, &PublishedSample> = samples.iter().map(|s| (s.t_ns, s)).collect();
    // World k is the VIO's session k + 1: the daemon starts a world at each re-initialisation
    // (a collapse world is adopted by the re-initialisation that follows it).
    let world_of_session = |session: u32| session.saturating_sub(1);

    // Raw VIO: each session aligned on its own.
    let mut raw_sq = Vec::new();
    let mut raw_rpe = Vec::new();
    let sessions: Vec<u32> = {
        let mut s: Vec<u32> = samples.iter().map(|s| s.vio.session).collect();
        s.dedup();
        s
    };
    for &session in &sessions {
        let part: Vec<&PublishedSample> = samples
            .iter()
            .filter(|s| s.vio.session == session && !s.vio.kidnapped)
            .collect();
        let est: Vec<Isometry3<f64>> = part.iter().map(|s| s.vio.world_T_body).collect();
        let truth: Vec<Isometry3<f64>> = part.iter().map(|s| s.truth_T_body).collect();
        let (rmse, _) = ate(&est, &truth)?;
        raw_sq.push((rmse * rmse, est.len()));
        let t: Vec<i64> = part.iter().map(|s| s.t_ns).collect();
        raw_rpe.extend(rpe_squares(&est, &truth, &vec![0; est.len()], &t));
    }
    let worlds_started = record.summary.input.worlds_started;
    if worlds_started != sessions.len() as u64 {
        tracing::warn!(
            worlds = worlds_started,
            sessions = sessions.len(),
            "the daemon started a different number of worlds than the VIO had sessions; per-kidnap figures assume world k is session k + 1"
        );
    }
    let raw_n: usize = raw_sq.iter().map(|x| x.1).sum();
    let ate_raw_m =
        (raw_sq.iter().map(|(s, n)| s * *n as f64).sum::<f64>() / raw_n.max(1) as f64).sqrt();

    // The daemon's final keyframe trajectory, one alignment for the whole flight.
    let rows = trajectory::read_keyframes_csv(&record.trajectory_csv)?;
    let reference0 = rows
        .iter()
        .find(|r| r.world == 0)
        .map_or(0, |r| r.reference);
    let merged_rows: Vec<&KeyframeRow> = rows
        .iter()
        .filter(|r| r.reference == reference0 && by_time.contains_key(&r.t_ns))
        .collect();
    let est: Vec<Isometry3<f64>> = merged_rows.iter().map(|r| r.ref_T_body).collect();
    let truth: Vec<Isometry3<f64>> = merged_rows
        .iter()
        .map(|r| by_time[&r.t_ns].truth_T_body)
        .collect();
    let (ate_corrected_m, corrected_align) = ate(&est, &truth)?;
    let t_rows: Vec<i64> = merged_rows.iter().map(|r| r.t_ns).collect();
    let rpe_corrected_m = rms(&rpe_squares(&est, &truth, &vec![0; est.len()], &t_rows));
    let mut worlds_with_keyframes: Vec<u32> = rows.iter().map(|r| r.world).collect();
    worlds_with_keyframes.sort_unstable();
    worlds_with_keyframes.dedup();
    let worlds_unmerged = worlds_with_keyframes
        .iter()
        .filter(|w| {
            rows.iter()
                .any(|r| r.world == **w && r.reference != reference0)
        })
        .count() as u64;

    // Kidnaps: first revisit by ground truth, and the merge into the first world's set.
    let cam0 = CameraCalibration::from_euroc_file(&AslReader::open(&seq.root)?.sensor_yaml(0))
        .map_err(|e| err(e.to_string()))?;
    let camera =
        |s: &PublishedSample| s.truth_T_body * super::flight::flu_t_imu() * cam0.body_t_sensor;
    let same = SamePlace::default();
    let keyframes: Vec<&PublishedSample> = samples
        .iter()
        .filter(|s| s.keyframe && !s.vio.kidnapped)
        .collect();
    let first_merge = |world: u32| {
        stages
            .merges
            .iter()
            .find(|m| m.world == world && m.reference == reference0)
    };
    let mut kidnaps = Vec::new();
    for (i, k) in mission.kidnaps.iter().enumerate() {
        let world = i as u32 + 1;
        let session = world + 1;
        let first_revisit = keyframes.iter().find(|q| {
            q.vio.session == session
                && keyframes
                    .iter()
                    .any(|m| m.vio.session < session && same.cameras(&camera(q), &camera(m)))
        });
        let merge = first_merge(world);
        let first_revisit_s = first_revisit.map(|q| secs(q.t_ns));
        let merged_s = merge.map(|m| secs(m.t_ns));
        kidnaps.push(KidnapOutcome {
            start_s: k.start_s,
            end_s: k.end_s,
            world,
            first_revisit_s,
            merged_s,
            merge_delay_from_end_s: merged_s.map(|m| m - k.end_s),
            merge_delay_from_revisit_s: merged_s.zip(first_revisit_s).map(|(m, r)| m - r),
            merge_link: merge.map(|m| m.link.clone()),
        });
    }
    let max_merge_delay_s = kidnaps
        .iter()
        .filter_map(|k| k.merge_delay_from_revisit_s)
        .reduce(f64::max);

    // The online output as the autopilot received it.
    let records = read_tlog(&record.tlog).map_err(|e| err(e.to_string()))?;
    let outputs = output_poses(&records);
    let matched = match_outputs(samples, &outputs, realtime);
    // A world's output is in the first world's frame from the `reset_counter` step that
    // follows its merging keyframe: the VIO sample stamped like that keyframe is published
    // before it, and in real time the correction also takes the stages' latency to arrive.
    let merged_at = |world: u32| -> Option<i64> {
        if world == 0 {
            return Some(i64::MIN);
        }
        let merge_t = first_merge(world)?.t_ns;
        let step = matched.windows(2).find(|p| {
            p[1].0.t_ns > merge_t
                && world_of_session(p[1].0.vio.session) == world
                && p[1].1.reset_counter != p[0].1.reset_counter
        });
        Some(step.map_or(merge_t + 1, |p| p[1].0.t_ns))
    };
    let online: Vec<(&PublishedSample, &OutputPose)> = matched
        .iter()
        .filter(|(s, _)| merged_at(world_of_session(s.vio.session)).is_some_and(|t| s.t_ns >= t))
        .copied()
        .collect();
    let est: Vec<Isometry3<f64>> = online.iter().map(|(_, o)| o.ref_T_body).collect();
    let truth: Vec<Isometry3<f64>> = online.iter().map(|(s, _)| s.truth_T_body).collect();
    let (ate_output_m, rpe_output_m) = if est.len() >= 3 {
        let t: Vec<i64> = online.iter().map(|(s, _)| s.t_ns).collect();
        let group: Vec<u32> = online
            .iter()
            .map(|(_, o)| u32::from(o.reset_counter))
            .collect();
        (
            Some(ate(&est, &truth)?.0),
            Some(rms(&rpe_squares(&est, &truth, &group, &t))),
        )
    } else {
        (None, None)
    };
    let mut reset_steps = 0;
    let mut unflagged_jumps = 0;
    for pair in matched.windows(2) {
        let ((sa, a), (sb, b)) = (pair[0], pair[1]);
        let stepped = a.reset_counter != b.reset_counter;
        if stepped {
            reset_steps += 1;
        }
        let moved = (b.ref_T_body.translation.vector - a.ref_T_body.translation.vector).norm();
        let truly =
            (sb.truth_T_body.translation.vector - sa.truth_T_body.translation.vector).norm();
        if !stepped && moved - truly > JUMP_M {
            unflagged_jumps += 1;
        }
    }
    // Merges of the world being flown at the time move the sent pose; merges of older worlds
    // into another set do not.
    let flown_merges = stages
        .merges
        .iter()
        .filter(|m| {
            stages
                .loops
                .iter()
                .any(|l| l.query_id == m.query_id && l.query_world == m.world)
        })
        .count() as u64;
    let expected_reset_steps = (sessions.len() as u64).saturating_sub(1) + flown_merges;

    write_files(out, samples, &by_time, &merged_rows, &online)?;
    plot_trajectory(
        &out.join("trajectory.png"),
        samples,
        &rows,
        &corrected_align,
        &stages.loops,
        &by_time,
    )?;
    plot_errors(&out.join("error.png"), &matched, mission, t0, &online)?;

    let summary = &record.summary;
    let mut latency = stages.latency.clone();
    latency.insert(
        "keyframe_total".to_string(),
        summary.input.keyframe_latency.clone(),
    );
    Ok(SitlReport {
        mission: mission.name.clone(),
        mode: if realtime {
            "realtime"
        } else {
            "deterministic"
        }
        .to_string(),
        flight_s,
        vio_samples: samples.len(),
        keyframes: record.keyframes,
        keyframes_in_graph: stages.keyframes_in_graph,
        keyframes_dropped: stages.keyframes_dropped,
        loop_candidates: stages.candidates,
        loops_accepted: stages.loops_accepted,
        loops_rejected: stages.loops_rejected.values().sum(),
        loops_rejected_by_reason: stages.loops_rejected.clone(),
        worlds_created: summary.input.worlds_started,
        worlds_unmerged,
        kidnaps,
        max_merge_delay_s,
        ate_raw_m,
        ate_corrected_m,
        ate_output_m,
        rpe_raw_m: rms(&raw_rpe),
        rpe_corrected_m,
        rpe_output_m,
        output_poses_merged: online.len(),
        output_poses: matched.len(),
        reset_steps,
        expected_reset_steps,
        unflagged_jumps,
        bytes_per_keyframe: stages.bytes_per_keyframe,
        timing: TimingFigures {
            replay_s: record.replay_s,
            realtime_factor: flight_s / record.replay_s.max(1e-9),
            daemon_cpu_cores: summary.process.cpu_cores,
            peak_rss_mb: summary.process.peak_rss_mb,
            latency,
        },
    })
}

/// Pairs each received pose with the sample it came from: by the daemon's pose count in
/// deterministic mode (exact), by wall-clock time in real-time mode (the newest sample
/// published before the pose arrived).
fn match_outputs<'a>(
    samples: &'a [PublishedSample],
    outputs: &'a [OutputPose],
    realtime: bool,
) -> Vec<(&'a PublishedSample, &'a OutputPose)> {
    if !realtime {
        return samples
            .iter()
            .filter_map(|s| {
                let i = s.pose_index? as usize;
                outputs.get(i.checked_sub(1)?).map(|o| (s, o))
            })
            .collect();
    }
    let mut out = Vec::new();
    let mut j = 0;
    for o in outputs {
        let at_ns = o.t_us as i64 * 1000;
        while j + 1 < samples.len() && samples[j + 1].wall_ns <= at_ns {
            j += 1;
        }
        if samples[j].wall_ns <= at_ns {
            out.push((&samples[j], o));
        }
    }
    out
}

fn tum(path: &Path, poses: impl Iterator<Item = (i64, Isometry3<f64>)>) -> Result<(), SitlError> {
    let poses: Vec<StampedPose> = poses
        .map(|(t_ns, world_T_body)| StampedPose { t_ns, world_T_body })
        .collect();
    Ok(trajectory::write_tum(path, &poses)?)
}

/// TUM files: `gt.tum`/`out.tum` (online output over merged samples, same stamps),
/// `gt_keyframes.tum`/`corrected.tum` (final keyframe trajectory), `vio.tum` (raw VIO, every
/// session in its own frame).
fn write_files(
    out: &Path,
    samples: &[PublishedSample],
    by_time: &HashMap<i64, &PublishedSample>,
    rows: &[&KeyframeRow],
    online: &[(&PublishedSample, &OutputPose)],
) -> Result<(), SitlError> {
    tum(
        &out.join("gt.tum"),
        online.iter().map(|(s, _)| (s.t_ns, s.truth_T_body)),
    )?;
    tum(
        &out.join("out.tum"),
        online.iter().map(|(s, o)| (s.t_ns, o.ref_T_body)),
    )?;
    tum(
        &out.join("gt_keyframes.tum"),
        rows.iter().map(|r| (r.t_ns, by_time[&r.t_ns].truth_T_body)),
    )?;
    tum(
        &out.join("corrected.tum"),
        rows.iter().map(|r| (r.t_ns, r.ref_T_body)),
    )?;
    tum(
        &out.join("vio.tum"),
        samples.iter().map(|s| (s.t_ns, s.vio.world_T_body)),
    )
}

/// Distinct colours (BGR) for worlds.
const WORLD_COLOURS: [(f64, f64, f64); 6] = [
    (200.0, 80.0, 30.0),
    (40.0, 160.0, 40.0),
    (30.0, 60.0, 220.0),
    (180.0, 40.0, 180.0),
    (20.0, 170.0, 200.0),
    (120.0, 120.0, 20.0),
];

fn colour(world: u32) -> Scalar {
    let (b, g, r) = WORLD_COLOURS[world as usize % WORLD_COLOURS.len()];
    Scalar::new(b, g, r, 0.0)
}

fn cv(what: &'static str) -> impl Fn(opencv::Error) -> SitlError {
    move |e| err(format!("plot: {what}: {e}"))
}

struct Canvas {
    img: Mat,
    w: i32,
    h: i32,
    margin: i32,
}

impl Canvas {
    fn new(w: i32, h: i32) -> Result<Self, SitlError> {
        Ok(Canvas {
            img: Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(255.0))
                .map_err(cv("canvas"))?,
            w,
            h,
            margin: 50,
        })
    }

    fn text(&mut self, s: &str, at: Point, size: f64) -> Result<(), SitlError> {
        imgproc::put_text(
            &mut self.img,
            s,
            at,
            imgproc::FONT_HERSHEY_SIMPLEX,
            size,
            Scalar::all(0.0),
            1,
            imgproc::LINE_AA,
            false,
        )
        .map_err(cv("text"))
    }

    fn line(&mut self, a: Point, b: Point, c: Scalar, t: i32) -> Result<(), SitlError> {
        imgproc::line(&mut self.img, a, b, c, t, imgproc::LINE_AA, 0).map_err(cv("line"))
    }

    fn save(&self, path: &Path) -> Result<(), SitlError> {
        let ok = opencv::imgcodecs::imwrite(
            &*path.to_string_lossy(),
            &self.img,
            &opencv::core::Vector::new(),
        )
        .map_err(cv("writing"))?;
        if ok {
            Ok(())
        } else {
            Err(err(format!("plot: cannot write {}", path.display())))
        }
    }
}

/// Top-down view: ground truth in grey, the final keyframe trajectory coloured by world,
/// verified loops as thin lines between their keyframes.
fn plot_trajectory(
    path: &Path,
    samples: &[PublishedSample],
    rows: &[KeyframeRow],
    align: &Isometry3<f64>,
    loops: &[crate::keyframe_stages::LoopRecord],
    by_time: &HashMap<i64, &PublishedSample>,
) -> Result<(), SitlError> {
    let mut c = Canvas::new(720, 640)?;
    let truth: Vec<Vector3<f64>> = samples
        .iter()
        .map(|s| s.truth_T_body.translation.vector)
        .collect();
    let est: HashMap<i64, (u32, Vector3<f64>)> = rows
        .iter()
        .map(|r| {
            (
                r.t_ns,
                (
                    r.world,
                    (align * Point3::from(r.ref_T_body.translation.vector)).coords,
                ),
            )
        })
        .collect();
    let all: Vec<&Vector3<f64>> = truth.iter().chain(est.values().map(|(_, p)| p)).collect();
    let (mut lo, mut hi) = (Vector3::repeat(f64::MAX), Vector3::repeat(f64::MIN));
    for p in &all {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    let span = (hi.x - lo.x).max(hi.y - lo.y).max(1e-3);
    let scale = f64::from((c.w - 2 * c.margin).min(c.h - 2 * c.margin)) / span;
    let (m, h) = (c.margin, c.h);
    let px = |p: &Vector3<f64>| {
        Point::new(
            m + ((p.x - lo.x) * scale) as i32,
            h - m - ((p.y - lo.y) * scale) as i32,
        )
    };
    for w in truth.windows(2) {
        c.line(px(&w[0]), px(&w[1]), Scalar::all(170.0), 1)?;
    }
    let mut ordered: Vec<&KeyframeRow> = rows.iter().collect();
    ordered.sort_by_key(|r| r.t_ns);
    for w in ordered.windows(2) {
        if w[0].world == w[1].world {
            c.line(
                px(&est[&w[0].t_ns].1),
                px(&est[&w[1].t_ns].1),
                colour(w[0].world),
                2,
            )?;
        }
    }
    for l in loops {
        if let (Some(a), Some(b)) = (est.get(&l.query_t_ns), est.get(&l.matched_t_ns)) {
            c.line(px(&a.1), px(&b.1), Scalar::new(0.0, 0.0, 0.0, 0.0), 1)?;
        } else if let (Some(a), Some(b)) =
            (by_time.get(&l.query_t_ns), by_time.get(&l.matched_t_ns))
        {
            c.line(
                px(&a.truth_T_body.translation.vector),
                px(&b.truth_T_body.translation.vector),
                Scalar::new(0.0, 0.0, 0.0, 0.0),
                1,
            )?;
        }
    }
    c.text(
        &format!("top-down (x east, y north), {span:.1} m across: truth grey, keyframes by world, loops black"),
        Point::new(10, 25),
        0.45,
    )?;
    c.save(path)
}

/// Position error of the online output over flight time (after the output's alignment),
/// with the kidnap windows shaded.
fn plot_errors(
    path: &Path,
    matched: &[(&PublishedSample, &OutputPose)],
    mission: &Mission,
    t0: i64,
    online: &[(&PublishedSample, &OutputPose)],
) -> Result<(), SitlError> {
    let mut c = Canvas::new(800, 400)?;
    let est: Vec<Isometry3<f64>> = online.iter().map(|(_, o)| o.ref_T_body).collect();
    let truth: Vec<Isometry3<f64>> = online.iter().map(|(s, _)| s.truth_T_body).collect();
    let align = ate(&est, &truth)?.1;
    let errors: Vec<(f64, f64, bool)> = matched
        .iter()
        .map(|(s, o)| {
            let e = (align * Point3::from(o.ref_T_body.translation.vector)).coords
                - s.truth_T_body.translation.vector;
            let merged = online.iter().any(|(x, _)| x.t_ns == s.t_ns);
            ((s.t_ns - t0) as f64 * 1e-9, e.norm(), merged)
        })
        .collect();
    let t_max = errors.iter().map(|e| e.0).fold(1.0, f64::max);
    // Scaled to the merged output; unmerged samples (another frame) run off the top.
    let e_max = errors
        .iter()
        .filter(|e| e.2)
        .map(|e| e.1 * 1.2)
        .fold(0.05, f64::max);
    let (m, w, h) = (c.margin, c.w, c.h);
    let px = |t: f64, e: f64| {
        Point::new(
            m + (t / t_max * f64::from(w - 2 * m)) as i32,
            h - m - (e.min(e_max) / e_max * f64::from(h - 2 * m)) as i32,
        )
    };
    for k in &mission.kidnaps {
        imgproc::rectangle_points(
            &mut c.img,
            px(k.start_s, e_max),
            px(k.end_s, 0.0),
            Scalar::all(225.0),
            -1,
            imgproc::LINE_8,
            0,
        )
        .map_err(cv("rectangle"))?;
    }
    c.line(px(0.0, 0.0), px(t_max, 0.0), Scalar::all(0.0), 1)?;
    c.line(px(0.0, 0.0), px(0.0, e_max), Scalar::all(0.0), 1)?;
    for p in errors.windows(2) {
        let col = if p[1].2 {
            Scalar::new(40.0, 160.0, 40.0, 0.0)
        } else {
            Scalar::new(30.0, 60.0, 220.0, 0.0)
        };
        c.line(px(p[0].0, p[0].1), px(p[1].0, p[1].1), col, 1)?;
    }
    c.text(
        &format!("output position error (m, up to {e_max:.2}) over {t_max:.0} s: green merged, red not yet; grey kidnaps"),
        Point::new(10, 25),
        0.45,
    )?;
    c.save(path)
}

/// Human-readable lines of the report.
pub fn summary_lines(r: &SitlReport) -> Vec<String> {
    let opt = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.3}"));
    let mut lines = vec![
        format!(
            "sitl {} ({}): {:.1} s flown, {} VIO samples, {} keyframes ({} in the graph, {} dropped)",
            r.mission,
            r.mode,
            r.flight_s,
            r.vio_samples,
            r.keyframes,
            r.keyframes_in_graph,
            r.keyframes_dropped
        ),
        format!(
            "loops: {} candidates, {} accepted, {} rejected {:?}",
            r.loop_candidates, r.loops_accepted, r.loops_rejected, r.loops_rejected_by_reason
        ),
        format!(
            "worlds: {} created, {} unmerged",
            r.worlds_created, r.worlds_unmerged
        ),
    ];
    for k in &r.kidnaps {
        lines.push(format!(
            "kidnap {:.1}-{:.1} s -> world {}: first revisit {} s, merged {} s ({}), delay from end {} s, from revisit {} s",
            k.start_s,
            k.end_s,
            k.world,
            opt(k.first_revisit_s),
            opt(k.merged_s),
            k.merge_link.as_deref().unwrap_or("not merged"),
            opt(k.merge_delay_from_end_s),
            opt(k.merge_delay_from_revisit_s)
        ));
    }
    lines.push(format!(
        "ATE raw {:.3} m, corrected {:.3} m, output {} m ({} of {} output poses merged); RPE({RPE_SPAN_S} s) raw {:.3}, corrected {:.3}, output {} m",
        r.ate_raw_m, r.ate_corrected_m, opt(r.ate_output_m), r.output_poses_merged, r.output_poses,
        r.rpe_raw_m, r.rpe_corrected_m, opt(r.rpe_output_m)
    ));
    lines.push(format!(
        "reset_counter steps {} (expected {}), unflagged jumps {}",
        r.reset_steps, r.expected_reset_steps, r.unflagged_jumps
    ));
    lines.push(format!(
        "timing: replay {:.1} s, {:.1}x real time, daemon {:.2} cores, peak RSS {:.0} MB, {:.0} bytes per keyframe",
        r.timing.replay_s, r.timing.realtime_factor, r.timing.daemon_cpu_cores, r.timing.peak_rss_mb, r.bytes_per_keyframe
    ));
    lines
}
