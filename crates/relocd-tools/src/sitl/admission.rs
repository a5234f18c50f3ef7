//! `relocd eval admission` (#39): a mission flown twice through the real daemon, one
//! deterministic replay after the other on this machine, with every keyframe stored
//! (`map.admission: all`, relocd before #39) and with coverage admission; the CPU a second of
//! flight costs in the already-mapped part, and the ratio.

use std::collections::BTreeMap;

use super::error::SitlError;
use super::harness::ReplayOptions;
use super::report::{self, SitlReport};
use super::{replay, sequence};
use relocd_core::mission::Mission;
use relocd_core::params::MapAdmission;

/// The mission with `map.admission` set in its parameters.
pub fn with_admission(mission: &Mission, admission: MapAdmission) -> Mission {
    use serde_norway::{Mapping, Value};
    let mut m = mission.clone();
    let mut params = match m.params.take() {
        Some(Value::Mapping(p)) => p,
        _ => Mapping::new(),
    };
    let mut map = match params.remove("map") {
        Some(Value::Mapping(p)) => p,
        _ => Mapping::new(),
    };
    map.insert("admission".into(), admission.word().into());
    params.insert("map".into(), Value::Mapping(map));
    m.params = Some(Value::Mapping(params));
    m
}

/// One admission mode's figures in `relocd eval admission`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdmissionRun {
    pub admission: String,
    pub keyframes_stored: u64,
    pub map_growth_2_to_10_min: Option<f64>,
    pub loops_accepted: u64,
    pub ate_output_m: Option<f64>,
    pub mapped_cpu_per_flight_s: Option<f64>,
    pub mapped_stage_cpu_per_flight_s: BTreeMap<String, f64>,
}

/// `relocd eval admission`: both runs, and the CPU ratio from minute 2 on.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdmissionComparison {
    pub mission: String,
    pub machine: String,
    pub before: AdmissionRun,
    pub after: AdmissionRun,
    /// After over before, CPU per second of flight from minute 2 on (whole daemon).
    pub mapped_cpu_ratio: Option<f64>,
}

/// Flies `mission` twice through the daemon, one run after the other on this machine:
/// every keyframe stored (`all`, relocd before #39), then `coverage` admission.
pub fn compare_admission(
    mission: &Mission,
    options: &ReplayOptions,
    (cache, textures): (&std::path::Path, &std::path::Path),
    machine: String,
    print: &mut dyn FnMut(&str),
) -> Result<AdmissionComparison, SitlError> {
    let seq = sequence::prepare_sequence(mission, cache, textures)?;
    let vio = sequence::vio_poses(mission, &seq)?;
    let mut fly = |admission: MapAdmission| -> Result<AdmissionRun, SitlError> {
        let m = with_admission(mission, admission);
        let mut o = options.clone();
        o.out = options.out.join(admission.word());
        print(&format!(
            "admission {}: flying {}",
            admission.word(),
            m.name
        ));
        let record = replay::run_replay(&m, &seq, &vio, &o, &mut *print)?;
        let r: SitlReport = report::build_report(&m, &seq, &record, o.realtime, &o.out)?;
        Ok(AdmissionRun {
            admission: admission.word().to_string(),
            keyframes_stored: r.growth.keyframes_stored,
            map_growth_2_to_10_min: r.map_growth_2_to_10_min,
            loops_accepted: r.loops_accepted,
            ate_output_m: r.ate_output_m,
            mapped_cpu_per_flight_s: r.growth.mapped_cpu_per_flight_s,
            mapped_stage_cpu_per_flight_s: r.growth.mapped_stage_cpu_per_flight_s,
        })
    };
    let before = fly(MapAdmission::All)?;
    let after = fly(MapAdmission::Coverage)?;
    let mapped_cpu_ratio = match (
        before.mapped_cpu_per_flight_s,
        after.mapped_cpu_per_flight_s,
    ) {
        (Some(b), Some(a)) if b > 0.0 => Some(a / b),
        _ => None,
    };
    Ok(AdmissionComparison {
        mission: mission.name.clone(),
        machine,
        before,
        after,
        mapped_cpu_ratio,
    })
}
