//! PX4's EKF2 over the flight: the synthesised IMU and relocd's samples, each given to the EKF
//! at the moment it arrived, with the parameters `docs/autopilot.md` tells PX4 users to set.

use ekf2::types::ImuSample;
use ekf2::{ControlStatus, Ekf, ExternalVisionControl, HeightReference};

use super::EvArrival;
use super::imu::ImuDelta;
use crate::sitl::error::SitlError;

/// EKF2's settings for relocd (`docs/autopilot.md`, "PX4").
#[derive(Clone, Copy, Debug)]
pub struct EkfSettings {
    /// `EKF2_EV_CTRL`: horizontal and vertical position, velocity, yaw (15).
    pub ev_ctrl: i32,
    /// `EKF2_EV_DELAY` (ms).
    pub ev_delay_ms: f32,
}

/// One EKF step's output (autopilot clock).
#[derive(Clone, Copy, Debug)]
pub struct Estimate {
    pub t_us: i64,
    pub position_ned_m: [f32; 3],
}

/// An external-vision position sample the EKF took up: fused, or rejected by its innovation
/// gate while it was fusing vision (a sample that resets the position, or arrives while vision
/// fusion is off, is neither).
#[derive(Clone, Copy, Debug)]
pub struct EvCheck {
    /// The sample's time on the EKF's horizon (µs).
    pub t_us: i64,
    pub fused: bool,
    pub rejected: bool,
}

/// What the EKF did over the flight.
#[derive(Clone, Debug, Default)]
pub struct EkfTrace {
    pub estimates: Vec<Estimate>,
    pub checks: Vec<EvCheck>,
    /// Times of the EKF's horizontal position resets (µs).
    pub resets_us: Vec<i64>,
}

/// Runs EKF2 over `imu` (time order) with `ev` given to it as it arrived; the vehicle is on
/// the ground until `in_air_from_us`.
pub fn run(
    imu: &[ImuDelta],
    ev: &[EvArrival],
    settings: &EkfSettings,
    in_air_from_us: i64,
) -> Result<EkfTrace, SitlError> {
    let mut ekf = Ekf::new().map_err(|e| SitlError::Setup(format!("EKF2: {e:?}")))?;
    {
        let mut p = ekf.params_mut();
        p.set_ev_ctrl(ExternalVisionControl::from_bits_truncate(settings.ev_ctrl));
        p.set_hgt_ref(HeightReference::ExternalVision);
        p.set_ev_delay_ms(settings.ev_delay_ms);
    }
    let mut trace = EkfTrace::default();
    let mut next_ev = 0;
    let mut resets = ekf.pos_ne_reset_count();
    let mut last_check: Option<u64> = None;
    let mut in_air = false;
    ekf.set_vehicle_at_rest(true);
    for s in imu {
        let t = s.time_us as i64;
        while next_ev < ev.len() && ev[next_ev].arrival_us <= t {
            ekf.set_ev_data(&ev[next_ev].sample);
            next_ev += 1;
        }
        if !in_air && t >= in_air_from_us {
            in_air = true;
            ekf.set_in_air_status(true);
            ekf.set_vehicle_at_rest(false);
        }
        ekf.set_imu_data(&ImuSample::new(
            s.time_us,
            s.delta_angle_frd_rad,
            s.delta_velocity_frd_mps,
            s.dt_s,
            s.dt_s,
        ));
        if !ekf.update() {
            continue;
        }
        trace.estimates.push(Estimate {
            t_us: t,
            position_ned_m: ekf.position_ned(),
        });
        let count = ekf.pos_ne_reset_count();
        let reset = count != resets;
        if reset {
            resets = count;
            trace.resets_us.push(t);
        }
        let src = ekf.aid_src_ev_pos();
        if src.timestamp_sample != 0 && last_check != Some(src.timestamp_sample) {
            last_check = Some(src.timestamp_sample);
            let fusing = ekf.control_status().contains(ControlStatus::EV_POS);
            trace.checks.push(EvCheck {
                t_us: src.timestamp_sample as i64,
                fused: src.fused != 0,
                rejected: src.innovation_rejected != 0 && fusing && !reset,
            });
        }
    }
    Ok(trace)
}

impl EkfTrace {
    /// The estimate at `t_us` (the newest at or before it).
    pub fn at(&self, t_us: i64) -> Option<[f32; 3]> {
        let i = self.estimates.partition_point(|e| e.t_us <= t_us);
        i.checked_sub(1).map(|i| self.estimates[i].position_ned_m)
    }
}
