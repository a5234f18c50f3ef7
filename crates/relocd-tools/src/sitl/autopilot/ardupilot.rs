//! What ArduPilot's MAVLink side would do with relocd's stream, as far as its source can be
//! read (ArduPilot master, 2025; its EKF3 cannot run here). Applied to the poses the autopilot
//! model received, it counts what ArduPilot would take, drop or treat as a reset:
//!
//! - `GCS_MAVLINK::handle_odometry` (`libraries/GCS_MAVLink/GCS_Common.cpp`) returns without a
//!   word unless `frame_id` is `MAV_FRAME_LOCAL_FRD` and `child_frame_id` `MAV_FRAME_BODY_FRD`;
//!   `handle_vision_position_estimate` takes every message.
//! - `correct_offboard_timestamp_usec_to_ms` runs the sender's stamps through
//!   `JitterCorrection` (`libraries/AP_HAL/utility/`): the offset is the smallest
//!   arrival − stamp seen, re-learnt every 100 samples, and a result more than 500 ms before
//!   the arrival is pulled up to it. Any sender clock works; only its steadiness matters.
//! - Position and attitude errors are `sqrt(cov[0] + cov[6] + cov[11])` and
//!   `sqrt(cov[15] + cov[18] + cov[20])` (0 when `cov[0]` is NaN), constrained by
//!   `AP_VisualOdom_MAV` to [`VISO_POS_M_NSE`, 100] m and [`VISO_YAW_M_NSE`, 1.5] rad.
//! - `NavEKF3::writeExtNavData` drops a sample less than 20 ms after the last one it took
//!   (`extNavIntervalMin_ms`) and treats a changed reset time (a `reset_counter` change) as a
//!   position reset.

use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};

/// `JitterCorrection`'s constants.
const MAX_LAG_MS: i64 = 500;
const CONVERGENCE_LOOPS: u32 = 100;
/// `NavEKF3`'s `extNavIntervalMin_ms`.
const EXT_NAV_INTERVAL_MIN_MS: i64 = 20;
/// `VISO_POS_M_NSE` default (m).
const VISO_POS_M_NSE: f32 = 0.2;

/// `JitterCorrection::correct_offboard_timestamp_usec`, in µs.
#[derive(Default)]
struct JitterCorrection {
    offset_us: Option<i64>,
    min_sample_us: Option<i64>,
    count: u32,
}

impl JitterCorrection {
    fn correct(&mut self, offboard_us: i64, local_us: i64) -> i64 {
        let diff = local_us - offboard_us;
        if self.offset_us.is_none_or(|o| diff < o) {
            self.offset_us = Some(diff);
        }
        let mut estimate = offboard_us + self.offset_us.unwrap_or(diff);
        if estimate < local_us - MAX_LAG_MS * 1000 {
            estimate = local_us - MAX_LAG_MS * 1000;
            self.offset_us = Some(estimate - offboard_us);
        }
        self.min_sample_us = Some(self.min_sample_us.map_or(diff, |m| m.min(diff)));
        self.count += 1;
        if self.count == CONVERGENCE_LOOPS {
            self.offset_us = self.min_sample_us;
            self.min_sample_us = None;
            self.count = 0;
        }
        estimate
    }
}

/// The stream as ArduPilot would have taken it.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ArduPilotFigures {
    /// Pose messages that would reach EKF3's input.
    pub accepted: u64,
    /// ODOMETRY messages `handle_odometry` would drop for their frame ids.
    pub dropped_for_frame: u64,
    /// Samples `writeExtNavData` would drop as less than 20 ms after the previous one.
    pub dropped_for_rate: u64,
    /// `reset_counter` changes seen (EKF3 resets its position to the next sample after each).
    pub resets: u64,
    /// Median position error ArduPilot would use (m), after `VISO_POS_M_NSE`.
    pub position_error_m: Option<f64>,
    /// Largest lead of the corrected time before the arrival (ms): the latency the jitter
    /// correction would see on top of the fastest sample.
    pub max_correction_lag_ms: f64,
}

/// Runs the rules over the pose messages in arrival order (`arrival_us`, message).
pub fn check<'a>(messages: impl Iterator<Item = (i64, &'a MavMessage)>) -> ArduPilotFigures {
    let mut jitter = JitterCorrection::default();
    let mut f = ArduPilotFigures::default();
    let mut errors = Vec::new();
    let mut last_taken_ms: Option<i64> = None;
    let mut last_reset: Option<u8> = None;
    for (arrival_us, msg) in messages {
        let (usec, cov, reset_counter) = match msg {
            MavMessage::VISION_POSITION_ESTIMATE(m) => (m.usec, m.covariance, m.reset_counter),
            MavMessage::ODOMETRY(m) => {
                if m.frame_id != apm::MavFrame::MAV_FRAME_LOCAL_FRD
                    || m.child_frame_id != apm::MavFrame::MAV_FRAME_BODY_FRD
                {
                    f.dropped_for_frame += 1;
                    continue;
                }
                (m.time_usec, m.pose_covariance, m.reset_counter)
            }
            _ => continue,
        };
        let corrected_us = jitter.correct(usec as i64, arrival_us);
        f.max_correction_lag_ms = f
            .max_correction_lag_ms
            .max((arrival_us - corrected_us) as f64 * 1e-3);
        let t_ms = corrected_us / 1000;
        if last_taken_ms
            .is_some_and(|l| t_ms.wrapping_sub(l) < EXT_NAV_INTERVAL_MIN_MS && t_ms >= l)
        {
            f.dropped_for_rate += 1;
            continue;
        }
        last_taken_ms = Some(t_ms);
        f.accepted += 1;
        if last_reset.is_some_and(|r| r != reset_counter) {
            f.resets += 1;
        }
        last_reset = Some(reset_counter);
        let err = if cov[0].is_nan() {
            0.0
        } else {
            (cov[0] + cov[6] + cov[11]).sqrt()
        };
        errors.push(f64::from(err.clamp(VISO_POS_M_NSE, 100.0)));
    }
    errors.sort_by(f64::total_cmp);
    f.position_error_m = errors.get(errors.len() / 2).copied();
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jitter_correction_takes_the_fastest_sample_as_zero_lag() {
        let mut j = JitterCorrection::default();
        // A sender clock 1,000 s behind, latencies 5 then 2 then 9 ms.
        let off = 1_000_000_000;
        assert_eq!(
            j.correct(10_000, 10_000 + off + 5_000),
            10_000 + off + 5_000
        );
        assert_eq!(
            j.correct(20_000, 20_000 + off + 2_000),
            20_000 + off + 2_000
        );
        assert_eq!(
            j.correct(30_000, 30_000 + off + 9_000),
            30_000 + off + 2_000
        );
        // A stamp far in the past is pulled up to 500 ms before its arrival.
        assert_eq!(j.correct(-5_000_000, 40_000 + off), 40_000 + off - 500_000);
    }

    #[test]
    fn odometry_in_local_ned_is_dropped_and_local_frd_taken() {
        let odom = |frame| {
            MavMessage::ODOMETRY(apm::ODOMETRY_DATA {
                frame_id: frame,
                child_frame_id: apm::MavFrame::MAV_FRAME_BODY_FRD,
                ..Default::default()
            })
        };
        let (ned, frd) = (
            odom(apm::MavFrame::MAV_FRAME_LOCAL_NED),
            odom(apm::MavFrame::MAV_FRAME_LOCAL_FRD),
        );
        let f = check([(0, &ned), (100_000, &frd)].into_iter());
        assert_eq!((f.dropped_for_frame, f.accepted), (1, 1));
    }
}
