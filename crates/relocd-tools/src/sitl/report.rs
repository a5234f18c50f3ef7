//! The SITL report: what the daemon did with the replay, measured against ground truth from
//! three sources that do not share code with the daemon's output path: the poses the
//! flight-controller stand-in recorded (`.tlog`), the daemon's final keyframe trajectory, and
//! the replay's own record of what it published.
//!
//! ATE is the RMSE of positions after one rigid alignment (Horn/Umeyama, no scale), as
//! `evo_ape tum gt.tum out.tum -a` computes it; RPE is the RMSE of the translation error of
//! relative poses [`RPE_SPAN_S`] apart within one world.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use mavlink::dialects::ardupilotmega::MavMessage;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use super::autopilot::ardupilot::{self, ArduPilotFigures};
use super::autopilot::evaluate::{self, AutopilotFigures, ErrorSeries, OutputView};
use super::error::SitlError;
use super::harness::PublishedSample;
use super::replay::ReplayRecord;
use super::sequence::Sequence;
use super::tlog::{TlogRecord, read_tlog};
use crate::dataset::AslReader;
use crate::eval::place::SamePlace;
use crate::plot;
use relocd_core::mission::Mission;
use relocd_core::recorded::{LoopRecord, MergeRecord};
use relocd_core::trajectory::{self, KeyframeRow, StampedPose};
use relocd_flight::daemon::RunSummary;
use relocd_flight::daemon::metrics::LatencySummary;
use relocd_flight::daemon::stage_stats::StageStats;
use relocd_flight::geometry::calibration::CameraCalibration;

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
    /// Keyframes stored at minute 10 over those at minute 2, minus one (#39); `None` for a
    /// flight shorter than 10 minutes.
    pub map_growth_2_to_10_min: Option<f64>,
    pub growth: super::growth::MapGrowthFigures,
    /// Missions with a `restart` kidnap and a map file: whether the flight after the last
    /// restart relocalized into the map the earlier daemons saved.
    pub map_relocalized: Option<bool>,
    /// From that flight's first revisit of a mapped place to its relocalization (s).
    pub map_relocalization_delay_s: Option<f64>,
    /// Output ATE of that flight after relocalization, in the map frame: its poses put into
    /// the truth frame by the alignment of the earlier flights' keyframes alone (not
    /// re-aligned), so an offset between the flights' frames counts in full (m).
    pub ate_output_map_m: Option<f64>,
    /// The last daemon's map figures (load time, keyframes loaded and written).
    pub map: Option<relocd_flight::daemon::map::MapStats>,
    /// The fleet link's figures (`fleet.enabled`): records announced and taken, bytes, feature
    /// requests, records dropped by reason.
    pub fleet: Option<relocd_flight::fleet::FleetCounts>,
    /// PX4's EKF2 fed by relocd's stream (the PX4 model was the autopilot); null with the
    /// stand-in.
    pub autopilot: Option<AutopilotFigures>,
    /// What ArduPilot's MAVLink side would take of the same stream (read from its source).
    pub ardupilot: ArduPilotFigures,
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
    ref_from_body: Isometry3<f64>,
    reset_counter: u8,
}

/// NED/FRD back to ENU/FLU: both frame swaps are their own inverses, so the daemon's forward
/// conversion applied again undoes it.
fn enu_flu_from_ned_frd(x: f64, y: f64, z: f64, q_ned_frd: UnitQuaternion<f64>) -> Isometry3<f64> {
    use relocd_core::fc_protocol::frames;
    let position = frames::vector_ned_from_enu(&Vector3::new(x, y, z));
    let attitude = frames::attitude_ned_frd_from_enu_flu(&q_ned_frd);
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
                    ref_from_body: enu_flu_from_ned_frd(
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
                    ref_from_body: enu_flu_from_ned_frd(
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
    let summary = combined_summary(record);
    let stages = summary.stages.clone().unwrap_or_default();
    let by_time: HashMap<i64, &PublishedSample> = samples.iter().map(|s| (s.t_ns, s)).collect();

    let raw = raw_vio_figures(samples)?;
    let worlds_started = summary.input.worlds_started;
    if worlds_started != raw.sessions as u64 {
        tracing::warn!(
            worlds = worlds_started,
            sessions = raw.sessions,
            "the daemon started a different number of worlds than the VIO had sessions; per-kidnap figures assume world k is session k + 1"
        );
    }
    let rows = trajectory::read_keyframes_csv(&record.trajectory_csv)?;
    let corrected = corrected_figures(&rows, &by_time)?;
    let kidnaps = kidnap_outcomes(mission, seq, samples, &stages, &corrected, t0)?;
    let max_merge_delay_s = kidnaps
        .iter()
        .filter_map(|k| k.merge_delay_from_revisit_s)
        .reduce(f64::max);

    // The online output as the autopilot received it.
    let records = read_tlog(&record.tlog)?;
    let outputs = output_poses(&records);
    let ardupilot = ardupilot::check(
        records
            .iter()
            .filter(|r| r.component == RELOCD_COMPONENT)
            .map(|r| (r.t_us as i64, &r.message)),
    );
    let matched = match_outputs(samples, &outputs, realtime);
    let online = merged_outputs(&matched, &stages, &corrected);
    let output = output_figures(&matched, &online)?;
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
    let expected_reset_steps = (raw.sessions as u64).saturating_sub(1) + flown_merges;

    write_files(out, samples, &by_time, &corrected.merged, &online)?;
    plot_trajectory(
        &out.join("trajectory.png"),
        samples,
        &rows,
        &corrected.align,
        &stages.loops,
        &by_time,
    )?;
    let (autopilot, ekf_errors) = match &record.autopilot {
        Some(a) => {
            let online_samples: Vec<(&PublishedSample, u8)> =
                online.iter().map(|(s, o)| (*s, o.reset_counter)).collect();
            let view = OutputView {
                online: &online_samples,
                truth_from_reference: output.align,
                merges_s: kidnaps.iter().filter_map(|k| k.merged_s).collect(),
            };
            let (f, series) = evaluate::evaluate(mission, seq, a, &view)?;
            (Some(f), series)
        }
        None => (None, Vec::new()),
    };
    plot_errors(
        &out.join("error.png"),
        &matched,
        mission,
        t0,
        &online,
        &ekf_errors,
    )?;

    let map = map_figures(mission, &kidnaps, &rows, &online, &by_time, &stages, t0)?;
    let growth = super::growth::figures(samples, &stages, summary.process.cpu_s, flight_s);
    let summary = &summary;
    let mut latency = stages.latency.clone();
    latency.insert(
        "keyframe_total".to_string(),
        summary.input.keyframe_latency.clone(),
    );
    Ok(SitlReport {
        mission: mission.name.clone(),
        // Paced: the PX4 model's run, each VIO sample waiting for the daemon and for its time.
        mode: match (realtime, record.autopilot.is_some()) {
            (true, _) => "realtime",
            (false, true) => "paced",
            (false, false) => "deterministic",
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
        worlds_unmerged: corrected.worlds_unmerged,
        kidnaps,
        max_merge_delay_s,
        ate_raw_m: raw.ate_m,
        ate_corrected_m: corrected.ate_m,
        ate_output_m: output.ate_m,
        rpe_raw_m: raw.rpe_m,
        rpe_corrected_m: corrected.rpe_m,
        rpe_output_m: output.rpe_m,
        output_poses_merged: online.len(),
        output_poses: matched.len(),
        reset_steps: output.reset_steps,
        expected_reset_steps,
        unflagged_jumps: output.unflagged_jumps,
        bytes_per_keyframe: stages.bytes_per_keyframe,
        map_growth_2_to_10_min: super::growth::growth_2_to_10(&growth),
        growth,
        map_relocalized: map.relocalized,
        map_relocalization_delay_s: map.delay_s,
        ate_output_map_m: map.ate_output_m,
        map: stages.map.clone(),
        fleet: stages.fleet.clone(),
        autopilot,
        ardupilot,
        timing: TimingFigures {
            replay_s: record.replay_s,
            realtime_factor: flight_s / record.replay_s.max(1e-9),
            daemon_cpu_cores: summary.process.cpu_cores,
            peak_rss_mb: summary.process.peak_rss_mb,
            latency,
        },
    })
}

/// The last daemon's summary with the counts, loops and merges of the daemons stopped before
/// it (`restart` kidnaps) added: world ids continue from one daemon to the next.
fn combined_summary(record: &ReplayRecord) -> RunSummary {
    let mut all = record.summary.clone();
    let mut stages = all.stages.take().unwrap_or_default();
    let (mut loops, mut merges) = (Vec::new(), Vec::new());
    for e in &record.earlier {
        all.input.worlds_started += e.input.worlds_started;
        if let Some(s) = &e.stages {
            stages.keyframes_in_graph += s.keyframes_in_graph;
            stages.keyframes_dropped += s.keyframes_dropped;
            stages.candidates += s.candidates;
            stages.loops_accepted += s.loops_accepted;
            for (k, v) in &s.loops_rejected {
                *stages.loops_rejected.entry(k.clone()).or_default() += v;
            }
            loops.extend(s.loops.iter().cloned());
            merges.extend(s.merges.iter().cloned());
        }
    }
    loops.append(&mut stages.loops);
    merges.append(&mut stages.merges);
    stages.loops = loops;
    stages.merges = merges;
    all.stages = record.summary.stages.as_ref().map(|_| stages);
    all
}

/// The map figures of a mission with a `restart` kidnap.
struct MapFigures {
    relocalized: Option<bool>,
    delay_s: Option<f64>,
    ate_output_m: Option<f64>,
}

fn map_figures(
    mission: &Mission,
    kidnaps: &[KidnapOutcome],
    rows: &[KeyframeRow],
    online: &[(&PublishedSample, &OutputPose)],
    by_time: &HashMap<i64, &PublishedSample>,
    stages: &StageStats,
    t0: i64,
) -> Result<MapFigures, SitlError> {
    let none = MapFigures {
        relocalized: None,
        delay_s: None,
        ate_output_m: None,
    };
    let (Some(restart), Some(map)) = (mission.kidnaps.iter().rposition(|k| k.restart), &stages.map)
    else {
        return Ok(none);
    };
    let (start_ns, end_ns) = (
        t0 + (mission.kidnaps[restart].start_s * 1e9) as i64,
        t0 + (mission.kidnaps[restart].end_s * 1e9) as i64,
    );
    let secs = |t_ns: i64| (t_ns - t0) as f64 * 1e-9;
    let relocalized_s = map.relocalized_t_ns.map(secs);
    let delay_s = relocalized_s
        .zip(kidnaps.get(restart).and_then(|k| k.first_revisit_s))
        .map(|(r, v)| r - v);
    // The map frame in the truth frame, from the earlier flights' keyframes only.
    let before: Vec<&KeyframeRow> = rows
        .iter()
        .filter(|r| r.reference == 0 && r.t_ns < start_ns && by_time.contains_key(&r.t_ns))
        .collect();
    let est: Vec<Isometry3<f64>> = before.iter().map(|r| r.ref_from_body).collect();
    let truth: Vec<Isometry3<f64>> = before
        .iter()
        .map(|r| by_time[&r.t_ns].truth_from_body)
        .collect();
    let ate_output_m = if est.len() >= 3 && relocalized_s.is_some() {
        let (_, truth_from_map) = ate(&est, &truth)?;
        let squares: Vec<f64> = online
            .iter()
            .filter(|(s, _)| s.t_ns >= end_ns)
            .map(|(s, o)| {
                let p = truth_from_map * o.ref_from_body;
                (p.translation.vector - s.truth_from_body.translation.vector).norm_squared()
            })
            .collect();
        (!squares.is_empty()).then(|| rms(&squares))
    } else {
        None
    };
    Ok(MapFigures {
        relocalized: Some(relocalized_s.is_some()),
        delay_s,
        ate_output_m,
    })
}

/// World k is the VIO's session k + 1: the daemon starts a world at each re-initialisation (a
/// collapse world is adopted by the re-initialisation that follows it).
fn world_of_session(session: u32) -> u32 {
    session.saturating_sub(1)
}

/// Accuracy of the raw VIO, each session aligned on its own.
struct RawFigures {
    sessions: usize,
    ate_m: f64,
    rpe_m: f64,
}

fn raw_vio_figures(samples: &[PublishedSample]) -> Result<RawFigures, SitlError> {
    let mut sessions: Vec<u32> = samples.iter().map(|s| s.vio.session).collect();
    sessions.dedup();
    let (mut sq, mut n, mut rpe) = (0.0, 0usize, Vec::new());
    for &session in &sessions {
        let part: Vec<&PublishedSample> = samples
            .iter()
            .filter(|s| s.vio.session == session && !s.vio.kidnapped)
            .collect();
        let est: Vec<Isometry3<f64>> = part.iter().map(|s| s.vio.world_from_body).collect();
        let truth: Vec<Isometry3<f64>> = part.iter().map(|s| s.truth_from_body).collect();
        let (rmse, _) = ate(&est, &truth)?;
        sq += rmse * rmse * est.len() as f64;
        n += est.len();
        let t: Vec<i64> = part.iter().map(|s| s.t_ns).collect();
        rpe.extend(rpe_squares(&est, &truth, &vec![0; est.len()], &t));
    }
    Ok(RawFigures {
        sessions: sessions.len(),
        ate_m: (sq / n.max(1) as f64).sqrt(),
        rpe_m: rms(&rpe),
    })
}

/// Accuracy of the daemon's final keyframe trajectory, one alignment for the whole flight.
struct CorrectedFigures<'a> {
    /// The flight's first world (after a prior map's and a fleet's worlds).
    first_world: u32,
    /// The reference world of the first world's set: the frame of the merged keyframes.
    reference0: u32,
    /// Keyframes in that frame.
    merged: Vec<&'a KeyframeRow>,
    ate_m: f64,
    rpe_m: f64,
    /// `truth_from_reference`, the alignment of the merged keyframes.
    align: Isometry3<f64>,
    worlds_unmerged: u64,
}

fn corrected_figures<'a>(
    rows: &'a [KeyframeRow],
    by_time: &HashMap<i64, &PublishedSample>,
) -> Result<CorrectedFigures<'a>, SitlError> {
    let (reference0, worlds_unmerged) = trajectory::first_set(rows);
    let first_world = rows.iter().map(|r| r.world).min().unwrap_or(0);
    let merged: Vec<&KeyframeRow> = rows
        .iter()
        .filter(|r| r.reference == reference0 && by_time.contains_key(&r.t_ns))
        .collect();
    let est: Vec<Isometry3<f64>> = merged.iter().map(|r| r.ref_from_body).collect();
    let truth: Vec<Isometry3<f64>> = merged
        .iter()
        .map(|r| by_time[&r.t_ns].truth_from_body)
        .collect();
    let (ate_m, align) = ate(&est, &truth)?;
    let t: Vec<i64> = merged.iter().map(|r| r.t_ns).collect();
    let rpe_m = rms(&rpe_squares(&est, &truth, &vec![0; est.len()], &t));
    Ok(CorrectedFigures {
        first_world,
        reference0,
        merged,
        ate_m,
        rpe_m,
        align,
        worlds_unmerged,
    })
}

/// The first merge of `world` into the set of world 0 (reference `reference0`).
fn first_merge(stages: &StageStats, world: u32, reference0: u32) -> Option<&MergeRecord> {
    stages
        .merges
        .iter()
        .find(|m| m.world == world && m.reference == reference0)
}

/// Per kidnap: the first revisit by ground truth, and the merge into the first world's set.
fn kidnap_outcomes(
    mission: &Mission,
    seq: &Sequence,
    samples: &[PublishedSample],
    stages: &StageStats,
    corrected: &CorrectedFigures,
    t0: i64,
) -> Result<Vec<KidnapOutcome>, SitlError> {
    let reference0 = corrected.reference0;
    let secs = |t_ns: i64| (t_ns - t0) as f64 * 1e-9;
    let camera = camera_of_samples(seq)?;
    let same = SamePlace::default();
    let keyframes: Vec<&PublishedSample> = samples
        .iter()
        .filter(|s| s.keyframe && !s.vio.kidnapped)
        .collect();
    let mut kidnaps = Vec::new();
    for (i, k) in mission.kidnaps.iter().enumerate() {
        let world = corrected.first_world + i as u32 + 1;
        let session = i as u32 + 2;
        let first_revisit = keyframes.iter().find(|q| {
            q.vio.session == session
                && keyframes
                    .iter()
                    .any(|m| m.vio.session < session && same.cameras(&camera(q), &camera(m)))
        });
        let merge = first_merge(stages, world, reference0);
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
    Ok(kidnaps)
}

/// The received poses of worlds already in world 0's set. A world's output is in the first
/// world's frame from the `reset_counter` step that follows its merging keyframe: the VIO
/// sample stamped like that keyframe is published before it, and in real time the correction
/// also takes the stages' latency to arrive.
fn merged_outputs<'a>(
    matched: &[(&'a PublishedSample, &'a OutputPose)],
    stages: &StageStats,
    corrected: &CorrectedFigures,
) -> Vec<(&'a PublishedSample, &'a OutputPose)> {
    let (first, reference0) = (corrected.first_world, corrected.reference0);
    let world_of = |session: u32| first + world_of_session(session);
    let merged_at = |world: u32| -> Option<i64> {
        // The first world is the set's frame, unless it joined another (a fleet peer's).
        if world == reference0 {
            return Some(i64::MIN);
        }
        let merge_t = first_merge(stages, world, reference0)?.t_ns;
        let step = matched.windows(2).find(|p| {
            p[1].0.t_ns > merge_t
                && world_of(p[1].0.vio.session) == world
                && p[1].1.reset_counter != p[0].1.reset_counter
        });
        Some(step.map_or(merge_t + 1, |p| p[1].0.t_ns))
    };
    matched
        .iter()
        .filter(|(s, _)| merged_at(world_of(s.vio.session)).is_some_and(|t| s.t_ns >= t))
        .copied()
        .collect()
}

/// Accuracy and `reset_counter` behaviour of the output the autopilot received.
struct OutputFigures {
    ate_m: Option<f64>,
    /// truth ← reference, the alignment behind `ate_m`.
    align: Option<Isometry3<f64>>,
    rpe_m: Option<f64>,
    reset_steps: u64,
    /// Jumps of the sent pose beyond [`JUMP_M`] with no `reset_counter` step.
    unflagged_jumps: u64,
}

fn output_figures(
    matched: &[(&PublishedSample, &OutputPose)],
    online: &[(&PublishedSample, &OutputPose)],
) -> Result<OutputFigures, SitlError> {
    let est: Vec<Isometry3<f64>> = online.iter().map(|(_, o)| o.ref_from_body).collect();
    let truth: Vec<Isometry3<f64>> = online.iter().map(|(s, _)| s.truth_from_body).collect();
    let (ate_m, align, rpe_m) = if est.len() >= 3 {
        let t: Vec<i64> = online.iter().map(|(s, _)| s.t_ns).collect();
        let group: Vec<u32> = online
            .iter()
            .map(|(_, o)| u32::from(o.reset_counter))
            .collect();
        let (ate_m, align) = ate(&est, &truth)?;
        (
            Some(ate_m),
            Some(align),
            Some(rms(&rpe_squares(&est, &truth, &group, &t))),
        )
    } else {
        (None, None, None)
    };
    let (mut reset_steps, mut unflagged_jumps) = (0, 0);
    for pair in matched.windows(2) {
        let ((sa, a), (sb, b)) = (pair[0], pair[1]);
        let stepped = a.reset_counter != b.reset_counter;
        if stepped {
            reset_steps += 1;
        }
        let moved =
            (b.ref_from_body.translation.vector - a.ref_from_body.translation.vector).norm();
        let truly =
            (sb.truth_from_body.translation.vector - sa.truth_from_body.translation.vector).norm();
        if !stepped && moved - truly > JUMP_M {
            unflagged_jumps += 1;
        }
    }
    Ok(OutputFigures {
        ate_m,
        align,
        rpe_m,
        reset_steps,
        unflagged_jumps,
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
        .map(|(t_ns, world_from_body)| StampedPose {
            t_ns,
            world_from_body,
        })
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
        online.iter().map(|(s, _)| (s.t_ns, s.truth_from_body)),
    )?;
    tum(
        &out.join("out.tum"),
        online.iter().map(|(s, o)| (s.t_ns, o.ref_from_body)),
    )?;
    tum(
        &out.join("gt_keyframes.tum"),
        rows.iter()
            .map(|r| (r.t_ns, by_time[&r.t_ns].truth_from_body)),
    )?;
    tum(
        &out.join("corrected.tum"),
        rows.iter().map(|r| (r.t_ns, r.ref_from_body)),
    )?;
    tum(
        &out.join("vio.tum"),
        samples.iter().map(|s| (s.t_ns, s.vio.world_from_body)),
    )
}

/// Top-down view: ground truth, the final keyframe trajectory by world (aligned to the truth),
/// and verified loops as thin lines between their keyframes.
fn plot_trajectory(
    path: &Path,
    samples: &[PublishedSample],
    rows: &[KeyframeRow],
    align: &Isometry3<f64>,
    loops: &[LoopRecord],
    by_time: &HashMap<i64, &PublishedSample>,
) -> Result<(), SitlError> {
    let xy = |p: &Vector3<f64>| (p.x, p.y);
    let truth: Vec<(f64, f64)> = samples
        .iter()
        .map(|s| xy(&s.truth_from_body.translation.vector))
        .collect();
    let est: HashMap<i64, (u32, (f64, f64))> = rows
        .iter()
        .map(|r| {
            let p = (align * Point3::from(r.ref_from_body.translation.vector)).coords;
            (r.t_ns, (r.world, xy(&p)))
        })
        .collect();
    let mut ordered: Vec<&KeyframeRow> = rows.iter().collect();
    ordered.sort_by_key(|r| r.t_ns);
    let mut by_world: BTreeMap<u32, Vec<(f64, f64)>> = BTreeMap::new();
    for r in ordered {
        by_world.entry(r.world).or_default().push(est[&r.t_ns].1);
    }
    let worlds = by_world.into_iter().map(|(world, line)| plot::Series {
        label: format!("keyframes, world {world}"),
        colour: plot::colour(world as usize),
        width_px: 2,
        lines: vec![line],
    });
    let loop_lines: Vec<Vec<(f64, f64)>> = loops
        .iter()
        .filter_map(
            |l| match (est.get(&l.query_t_ns), est.get(&l.matched_t_ns)) {
                (Some(a), Some(b)) => Some(vec![a.1, b.1]),
                _ => match (by_time.get(&l.query_t_ns), by_time.get(&l.matched_t_ns)) {
                    (Some(a), Some(b)) => Some(vec![
                        xy(&a.truth_from_body.translation.vector),
                        xy(&b.truth_from_body.translation.vector),
                    ]),
                    _ => None,
                },
            },
        )
        .collect();
    let all = truth.iter().chain(est.values().map(|(_, p)| p));
    let (mut lo, mut hi) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
    for p in all {
        lo = (lo.0.min(p.0), lo.1.min(p.1));
        hi = (hi.0.max(p.0), hi.1.max(p.1));
    }
    // Equal metres on both axes: a square span around the centre on a square plot area.
    let span = (hi.0 - lo.0).max(hi.1 - lo.1).max(1e-3) * 1.1;
    let centre = ((lo.0 + hi.0) / 2.0, (lo.1 + hi.1) / 2.0);
    let mut series = vec![plot::Series {
        label: "ground truth".to_string(),
        colour: plot::RGBColor(160, 160, 160),
        width_px: 1,
        lines: vec![truth],
    }];
    series.extend(worlds);
    series.push(plot::Series {
        label: format!("verified loops ({})", loop_lines.len()),
        colour: plot::RGBColor(0, 0, 0),
        width_px: 1,
        lines: loop_lines,
    });
    let chart = plot::Chart {
        title: "Top-down trajectory (keyframes aligned to ground truth)",
        x_label: "x east (m)",
        y_label: "y north (m)",
        x_range: (centre.0 - span / 2.0)..(centre.0 + span / 2.0),
        y_range: (centre.1 - span / 2.0)..(centre.1 + span / 2.0),
        size_px: (760, 720),
    };
    Ok(plot::draw(path, &chart, &[], &series)?)
}

/// Position error of the online output over flight time (after the output's alignment),
/// beside the autopilot's EKF estimate (same alignment) when the PX4 model ran, with the
/// kidnap windows shaded.
fn plot_errors(
    path: &Path,
    matched: &[(&PublishedSample, &OutputPose)],
    mission: &Mission,
    t0: i64,
    online: &[(&PublishedSample, &OutputPose)],
    ekf_errors: &ErrorSeries,
) -> Result<(), SitlError> {
    let est: Vec<Isometry3<f64>> = online.iter().map(|(_, o)| o.ref_from_body).collect();
    let truth: Vec<Isometry3<f64>> = online.iter().map(|(s, _)| s.truth_from_body).collect();
    let align = ate(&est, &truth)?.1;
    let merged_stamps: std::collections::HashSet<i64> =
        online.iter().map(|(s, _)| s.t_ns).collect();
    let errors: Vec<(f64, f64, bool)> = matched
        .iter()
        .map(|(s, o)| {
            let e = (align * Point3::from(o.ref_from_body.translation.vector)).coords
                - s.truth_from_body.translation.vector;
            (
                (s.t_ns - t0) as f64 * 1e-9,
                e.norm(),
                merged_stamps.contains(&s.t_ns),
            )
        })
        .collect();
    let t_max = errors.iter().map(|e| e.0).fold(1.0, f64::max);
    // Scaled to the merged output; unmerged samples (another frame) are clipped at the top.
    let e_max = errors
        .iter()
        .filter(|e| e.2)
        .map(|e| e.1 * 1.2)
        .fold(0.05, f64::max);
    // Runs of merged and unmerged samples, each its own line.
    let mut merged: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut unmerged: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut last: Option<bool> = None;
    for &(t, e, m) in &errors {
        let runs = if m { &mut merged } else { &mut unmerged };
        if last != Some(m) {
            runs.push(Vec::new());
        }
        if let Some(run) = runs.last_mut() {
            run.push((t, e.min(e_max)));
        }
        last = Some(m);
    }
    let mut series = vec![
        plot::Series {
            label: "relocd's output, merged into the first world".to_string(),
            colour: plot::colour(1),
            width_px: 2,
            lines: merged,
        },
        plot::Series {
            label: "relocd's output, not merged yet (own frame, clipped)".to_string(),
            colour: plot::colour(2),
            width_px: 2,
            lines: unmerged,
        },
    ];
    if !ekf_errors.is_empty() {
        series.push(plot::Series {
            label: "PX4 EKF2's estimate (clipped)".to_string(),
            colour: plot::colour(3),
            width_px: 1,
            lines: vec![ekf_errors.iter().map(|&(t, e)| (t, e.min(e_max))).collect()],
        });
    }
    let bands = [plot::Band {
        label: "kidnap (camera blocked)".to_string(),
        x: mission.kidnaps.iter().map(|k| k.start_s..k.end_s).collect(),
    }];
    let chart = plot::Chart {
        title: "Position error of the pose sent to the autopilot",
        x_label: "flight time (s)",
        y_label: "position error (m)",
        x_range: 0.0..t_max,
        y_range: 0.0..e_max,
        size_px: (900, 420),
    };
    Ok(plot::draw(path, &chart, &bands, &series)?)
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
    let g = &r.growth;
    lines.push(format!(
        "map growth: {} of {} keyframes stored ({} candidates of unstored ones unchecked), {} at minute 2, {} at minute 10 (growth {}); {:.1} m² flown, {:.0} bytes stored per m²",
        g.keyframes_stored, g.keyframes_seen, g.candidates_skipped,
        g.stored_at_2_min.map_or("-".to_string(), |n| n.to_string()),
        g.stored_at_10_min.map_or("-".to_string(), |n| n.to_string()),
        opt(r.map_growth_2_to_10_min), g.area_m2, g.stored_bytes_per_m2
    ));
    let stage_list = |m: &BTreeMap<String, f64>| {
        m.iter()
            .map(|(k, v)| format!("{k} {v:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    lines.push(format!(
        "cpu per second of flight: {:.3} s ({}); from minute 2: {} s ({})",
        g.cpu_per_flight_s,
        stage_list(&g.stage_cpu_per_flight_s),
        opt(g.mapped_cpu_per_flight_s),
        stage_list(&g.mapped_stage_cpu_per_flight_s)
    ));
    if let Some(relocalized) = r.map_relocalized {
        lines.push(format!(
            "map: {} after the last restart, {} s after the first revisit, output ATE in the map frame {} m; loaded {} keyframes in {} s",
            if relocalized { "relocalized" } else { "NOT relocalized" },
            opt(r.map_relocalization_delay_s),
            opt(r.ate_output_map_m),
            r.map.as_ref().map_or(0, |m| m.loaded_keyframes),
            opt(r.map.as_ref().map(|m| m.load_s)),
        ));
    }
    if let Some(a) = &r.autopilot {
        lines.push(format!(
            "autopilot ({}): ATE {} m, EV fused {}, rejected {} ({} outside kidnaps), position resets {} ({} forced) for {} reset_counter steps, step to reset {} s, merge to agree {} s, max error while kidnapped {} m; timesync converged at {} s",
            a.estimator, opt(a.ate_m), a.ev_fused, a.ev_rejected, a.ev_rejected_outside_kidnaps,
            a.position_resets, a.forced_resets, a.reset_steps, opt(a.max_step_to_reset_s),
            opt(a.merge_to_agree_s), opt(a.max_error_in_kidnap_m), opt(a.timesync_converged_s)
        ));
    }
    let ap = &r.ardupilot;
    lines.push(format!(
        "ArduPilot (read from its source): {} poses taken, {} ODOMETRY dropped for their frames, {} dropped for rate, {} resets",
        ap.accepted, ap.dropped_for_frame, ap.dropped_for_rate, ap.resets
    ));
    lines.push(format!(
        "timing: replay {:.1} s, {:.1}x real time, daemon {:.2} cores, peak RSS {:.0} MB, {:.0} bytes per keyframe",
        r.timing.replay_s, r.timing.realtime_factor, r.timing.daemon_cpu_cores, r.timing.peak_rss_mb, r.bytes_per_keyframe
    ));
    lines
}

/// The true pose of the left camera at a published sample of the sequence `seq`: what
/// [`SamePlace`] compares to say two keyframes see the same place.
pub(super) fn camera_of_samples(
    seq: &Sequence,
) -> Result<impl Fn(&PublishedSample) -> Isometry3<f64>, SitlError> {
    let cam0 = CameraCalibration::from_euroc_file(&AslReader::open(&seq.root)?.sensor_yaml(0))?;
    let flu_from_imu = super::flight::flu_from_imu();
    Ok(move |s: &PublishedSample| s.truth_from_body * flu_from_imu * cam0.body_from_sensor)
}

/// truth ← the frame of a replay's first set: the alignment of its corrected keyframes.
pub(super) fn truth_from_first_set(record: &ReplayRecord) -> Result<Isometry3<f64>, SitlError> {
    let by_time: HashMap<i64, &PublishedSample> =
        record.samples.iter().map(|s| (s.t_ns, s)).collect();
    let rows = trajectory::read_keyframes_csv(&record.trajectory_csv)?;
    Ok(corrected_figures(&rows, &by_time)?.align)
}

/// Position errors (time, m) of the output a replay's autopilot received from the first
/// `reset_counter` step after `t_ns` on, put into the truth by `truth_from_frame`.
pub(super) fn output_errors_after(
    record: &ReplayRecord,
    t_ns: i64,
    truth_from_frame: &Isometry3<f64>,
    realtime: bool,
) -> Result<Vec<(i64, f64)>, SitlError> {
    let records = read_tlog(&record.tlog)?;
    let outputs = output_poses(&records);
    let matched = match_outputs(&record.samples, &outputs, realtime);
    let step = matched
        .windows(2)
        .find(|p| p[1].0.t_ns > t_ns && p[1].1.reset_counter != p[0].1.reset_counter)
        .map_or(t_ns + 1, |p| p[1].0.t_ns);
    Ok(matched
        .iter()
        .filter(|(s, _)| s.t_ns >= step)
        .map(|(s, o)| {
            let p = truth_from_frame * o.ref_from_body;
            let e = (p.translation.vector - s.truth_from_body.translation.vector).norm();
            (s.t_ns, e)
        })
        .collect())
}
