//! The autopilot's view of a replay: PX4's EKF2 run over what the model received, judged
//! against the truth and against relocd's own output.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point3, Vector3};

use super::EvArrival;
use super::ekf::{self, EkfSettings, EkfTrace};
use super::imu::{self, ImuNoise, SmoothTruth};
use crate::sitl::error::SitlError;
use crate::sitl::flight::flu_from_imu;
use crate::sitl::harness::PublishedSample;
use crate::sitl::replay::AutopilotRecord;
use crate::sitl::sequence::Sequence;
use relocd_core::fc_protocol::frames;
use relocd_core::mission::Mission;

/// The EKF agrees with relocd's output when closer than this (m).
pub const AGREE_M: f64 = 0.05;
/// A reset this long after a `reset_counter` step still belongs to it (s).
const RESET_MATCH_S: f64 = 1.0;
/// `EKF2_EV_CTRL` as `docs/autopilot.md` sets it: horizontal and vertical position, velocity,
/// yaw.
pub const EV_CTRL: i32 = 15;
/// The IMU's noise seed (the same flight gives the same IMU).
const IMU_SEED: u64 = 7;

/// `report.json`'s `autopilot`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AutopilotFigures {
    /// What ran: PX4's EKF2 through the `ekf2` crate.
    pub estimator: String,
    /// `EKF2_EV_DELAY` as set (ms): the VIO's measured latency (`docs/autopilot.md`).
    pub ev_delay_ms: f64,
    /// Flight time at which PX4's timesync converged (s; before it PX4 stamps on arrival), and
    /// its offset then (s, PX4 − relocd).
    pub timesync_converged_s: Option<f64>,
    pub timesync_offset_s: f64,
    /// RMSE of the EKF's position against the truth over the samples the output ATE covers,
    /// from the EKF's reset that took each `reset_counter` step on, with the output's
    /// alignment (m).
    pub ate_m: Option<f64>,
    /// External-vision position samples fused and rejected by the innovation gate.
    pub ev_fused: u64,
    pub ev_rejected: u64,
    pub ev_rejected_outside_kidnaps: u64,
    /// The EKF's horizontal position resets after its first alignment to vision.
    pub position_resets: u64,
    /// Of those, resets that neither a `reset_counter` step nor vision returning after a gap
    /// explains: fusion failing.
    pub forced_resets: u64,
    /// `reset_counter` steps in the stream, and the longest from a step to its reset (s).
    pub reset_steps: u64,
    pub max_step_to_reset_s: Option<f64>,
    /// The largest time, over the merges, from relocd's step to the EKF agreeing with its
    /// output within [`AGREE_M`] (s).
    pub merge_to_agree_s: Option<f64>,
    /// The EKF's largest position error while kidnapped: what the vehicle would fly on (m).
    pub max_error_in_kidnap_m: Option<f64>,
    /// Pose messages that never reached the EKF, by reason.
    pub not_for_ekf: BTreeMap<String, u64>,
    /// The same stream with every `reset_counter` step withheld.
    pub steps_withheld: WithheldFigures,
}

/// What EKF2 does with the stream when relocd does not step `reset_counter`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WithheldFigures {
    pub ev_rejected_outside_kidnaps: u64,
    pub position_resets: u64,
    pub forced_resets: u64,
}

/// The EKF's position error against the truth over flight time, for the error plot.
pub type ErrorSeries = Vec<(f64, f64)>;

/// What [`evaluate`] needs of the report.
pub struct OutputView<'a> {
    /// Output samples the output ATE covers, with the `reset_counter` of the pose sent for
    /// each.
    pub online: &'a [(&'a PublishedSample, u8)],
    /// truth ← relocd's reference frame (ENU), from the output ATE's alignment.
    pub truth_from_reference: Option<Isometry3<f64>>,
    /// Flight times of the merges of the flown world (s).
    pub merges_s: Vec<f64>,
}

fn enu_from_ned(p: [f32; 3]) -> Vector3<f64> {
    // NED←ENU is its own inverse.
    frames::vector_ned_from_enu(&Vector3::new(
        f64::from(p[0]),
        f64::from(p[1]),
        f64::from(p[2]),
    ))
}

/// Runs the EKF over the flight and measures it; also over the same stream with every
/// `reset_counter` held at its first value, to show what the steps are for.
pub fn evaluate(
    mission: &Mission,
    seq: &Sequence,
    record: &AutopilotRecord,
    view: &OutputView,
) -> Result<(AutopilotFigures, ErrorSeries), SitlError> {
    let t_first = seq
        .frames
        .first()
        .map(|f| f.t_ns)
        .ok_or_else(|| SitlError::Setup("the sequence has no frames".into()))?;
    let imu_from_flu = flu_from_imu().inverse();
    let knots: Vec<(f64, Isometry3<f64>)> = seq
        .frames
        .iter()
        .map(|f| ((f.t_ns - t_first) as f64 * 1e-9, f.truth_imu * imu_from_flu))
        .collect();
    let truth = SmoothTruth::new(&knots);
    let origin = record.flight_origin_us;
    let flight_s = |t_us: i64| (t_us - origin) as f64 * 1e-6;
    // The autopilot was up before the flight: 10 s on the ground first.
    let start_us = (record.start_us - 10_000_000).max(0) as u64;
    let imu = imu::synthesise(
        &truth,
        origin,
        start_us,
        record.end_us.max(0) as u64,
        &ImuNoise::default(),
        IMU_SEED,
    );
    let settings = EkfSettings {
        ev_ctrl: EV_CTRL,
        ev_delay_ms: record.vio_latency_ms.round() as f32,
    };
    let ev = &record.link.ev;
    let trace = ekf::run(&imu, ev, &settings, origin)?;
    let in_kidnap = |t_s: f64| {
        mission
            .kidnaps
            .iter()
            .any(|k| t_s >= k.start_s && t_s <= k.end_s)
    };
    let rejected_outside = |t: &EkfTrace| {
        t.checks
            .iter()
            .filter(|c| c.rejected && !in_kidnap(flight_s(c.t_us)))
            .count() as u64
    };

    let steps = reset_steps(ev);
    let resets = classify_resets(&trace, ev, &steps);
    let merge_to_agree_s = view
        .merges_s
        .iter()
        .filter_map(|&m| {
            let step = steps
                .iter()
                .copied()
                .find(|&s| flight_s(ev[s].arrival_us) >= m)?;
            agree_after(&trace, ev, step)
        })
        .reduce(f64::max);

    let align = view.truth_from_reference;
    let error_at = |t_us: i64| -> Option<f64> {
        let p = (align? * Point3::from(enu_from_ned(trace.at(t_us)?))).coords;
        Some((p - truth.pose(flight_s(t_us)).translation.vector).norm())
    };
    let ate_m = align.map(|a| {
        let sq: Vec<f64> = view
            .online
            .iter()
            .filter_map(|&(s, counter)| {
                let t_us = origin + (s.t_ns - t_first) / 1000;
                if !in_outputs_frame(&trace, ev, counter, t_us) {
                    return None;
                }
                let p = (a * Point3::from(enu_from_ned(trace.at(t_us)?))).coords;
                Some((p - s.truth_from_body.translation.vector).norm_squared())
            })
            .collect();
        (sq.iter().sum::<f64>() / sq.len().max(1) as f64).sqrt()
    });
    let series: ErrorSeries = trace
        .estimates
        .iter()
        .step_by(5)
        .filter(|e| e.t_us >= origin)
        .filter_map(|e| Some((flight_s(e.t_us), error_at(e.t_us)?)))
        .collect();
    let max_error_in_kidnap_m = series
        .iter()
        .filter(|(t, _)| in_kidnap(*t))
        .map(|(_, e)| *e)
        .reduce(f64::max);

    // The same stream without its steps.
    let held: Vec<EvArrival> = ev
        .iter()
        .map(|a| {
            let mut a = *a;
            a.sample.reset_counter = ev[0].sample.reset_counter;
            a
        })
        .collect();
    let withheld = ekf::run(&imu, &held, &settings, origin)?;
    let withheld_resets = classify_resets(&withheld, &held, &[]);

    Ok((
        AutopilotFigures {
            estimator: "PX4 EKF2 (crate ekf2 0.1.0, PX4-Autopilot 3aa499d)".to_string(),
            ev_delay_ms: f64::from(settings.ev_delay_ms),
            timesync_converged_s: record.link.converged_at_us.map(flight_s),
            timesync_offset_s: record.link.offset_us as f64 * 1e-6,
            ate_m,
            ev_fused: trace.checks.iter().filter(|c| c.fused).count() as u64,
            ev_rejected: trace.checks.iter().filter(|c| c.rejected).count() as u64,
            ev_rejected_outside_kidnaps: rejected_outside(&trace),
            position_resets: resets.all,
            forced_resets: resets.forced,
            reset_steps: steps.len() as u64,
            max_step_to_reset_s: resets.worst_step_to_reset_s,
            merge_to_agree_s,
            max_error_in_kidnap_m,
            not_for_ekf: record.link.not_for_ekf.clone(),
            steps_withheld: WithheldFigures {
                ev_rejected_outside_kidnaps: rejected_outside(&withheld),
                position_resets: withheld_resets.all,
                forced_resets: withheld_resets.forced,
            },
        },
        series,
    ))
}

/// Indices of the arrivals whose `reset_counter` differs from the one before.
fn reset_steps(ev: &[EvArrival]) -> Vec<usize> {
    (1..ev.len())
        .filter(|&i| ev[i].sample.reset_counter != ev[i - 1].sample.reset_counter)
        .collect()
}

/// The EKF's horizontal position resets after its first alignment to vision.
struct Resets {
    all: u64,
    /// Neither at a `reset_counter` step nor at vision coming back after a gap (EKF2 starts
    /// vision fusion afresh then): fusion failing.
    forced: u64,
    worst_step_to_reset_s: Option<f64>,
}

/// A gap in the stream this long stops EKF2's vision fusion (`2 * EV_MAX_INTERVAL` in
/// `ev_control.cpp`): the next samples start it again, with a reset.
const GAP_US: i64 = 400_000;

fn classify_resets(trace: &EkfTrace, ev: &[EvArrival], steps: &[usize]) -> Resets {
    let first_ev_us = ev.first().map_or(i64::MAX, |a| a.arrival_us);
    // The EKF's own start and its first alignment to vision are not resets of the flight.
    let resets: Vec<i64> = trace
        .resets_us
        .iter()
        .copied()
        .filter(|&r| r > first_ev_us)
        .skip(1)
        .collect();
    let step_us: Vec<i64> = steps.iter().map(|&i| ev[i].arrival_us).collect();
    let restart_us: Vec<i64> = (1..ev.len())
        .filter(|&i| ev[i].arrival_us - ev[i - 1].arrival_us >= GAP_US)
        .map(|i| ev[i].arrival_us)
        .collect();
    let near = |r: i64, events: &[i64]| {
        events
            .iter()
            .any(|&s| r >= s && ((r - s) as f64) * 1e-6 <= RESET_MATCH_S)
    };
    Resets {
        all: resets.len() as u64,
        forced: resets
            .iter()
            .filter(|&&r| !near(r, &step_us) && !near(r, &restart_us))
            .count() as u64,
        worst_step_to_reset_s: step_us
            .iter()
            .filter_map(|&s| {
                resets
                    .iter()
                    .find(|&&r| r >= s)
                    .map(|&r| (r - s) as f64 * 1e-6)
            })
            .reduce(f64::max),
    }
}

/// Whether at `t_us` the EKF has taken relocd's step to `counter` (its reset came after the
/// first sample with that counter), so that it is in the frame of the output sent with it.
fn in_outputs_frame(trace: &EkfTrace, ev: &[EvArrival], counter: u8, t_us: i64) -> bool {
    let Some(since) = ev
        .iter()
        .take_while(|a| a.arrival_us <= t_us + 1_000_000)
        .enumerate()
        .filter(|(i, a)| {
            a.sample.reset_counter == counter
                && (*i == 0 || ev[i - 1].sample.reset_counter != counter)
        })
        .map(|(_, a)| a.arrival_us)
        .last()
    else {
        return false;
    };
    trace.resets_us.iter().any(|&r| r >= since && r <= t_us)
}

/// From the step at arrival `step` to the first sample after it that the EKF's estimate
/// matches within [`AGREE_M`] (s); none when it never does before the next step.
fn agree_after(trace: &EkfTrace, ev: &[EvArrival], step: usize) -> Option<f64> {
    let t0 = ev[step].arrival_us;
    ev[step..]
        .iter()
        .take_while(|a| a.sample.reset_counter == ev[step].sample.reset_counter)
        .find(|a| {
            trace.at(a.arrival_us).is_some_and(|p| {
                let d =
                    Vector3::from(p).map(f64::from) - Vector3::from(a.sample.pos).map(f64::from);
                d.norm() < AGREE_M
            })
        })
        .map(|a| (a.arrival_us - t0) as f64 * 1e-6)
}
