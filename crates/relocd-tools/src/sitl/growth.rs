//! The report's map-growth figures (#39): keyframes stored against keyframes seen, the area
//! flown and the map's size per square metre of it, and the CPU a second of flight costs,
//! over the whole flight and in its already-mapped part, split by stage.

use std::collections::{BTreeMap, HashSet};

use super::harness::PublishedSample;
use relocd_flight::daemon::metrics::GrowthSample;
use relocd_flight::daemon::stage_stats::StageStats;

/// Ground-plane cells of this size (m) make up the area flown.
pub const AREA_CELL_M: f64 = 0.5;
/// From this flight time on (s), a circling flight is in places it has mapped already.
pub const MAPPED_FROM_S: f64 = 120.0;
/// The growth figure compares the map at these flight times (s): minute 2 and minute 10.
const GROWTH_SPAN_S: (f64, f64) = (120.0, 600.0);

#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapGrowthFigures {
    pub keyframes_seen: u64,
    pub keyframes_stored: u64,
    /// Candidates of unstored keyframes left unchecked (`map.unstored_check_s`).
    pub candidates_skipped: u64,
    /// Keyframes stored at minute 2 and at minute 10 (`None` for a shorter flight).
    pub stored_at_2_min: Option<u64>,
    pub stored_at_10_min: Option<u64>,
    /// Ground-plane area the keyframes were taken over (true positions, 0.5 m cells), m².
    pub area_m2: f64,
    /// What the stored keyframes hold (features, descriptors), bytes per m² of that area.
    pub stored_bytes_per_m2: f64,
    /// The daemon's CPU time per second of flight, whole flight (s/s).
    pub cpu_per_flight_s: f64,
    /// The same from minute 2 on, where a circling flight has mapped what it sees (s/s).
    pub mapped_cpu_per_flight_s: Option<f64>,
    /// The image stages' CPU per second of flight by stage, whole flight, and from minute 2.
    pub stage_cpu_per_flight_s: BTreeMap<String, f64>,
    pub mapped_stage_cpu_per_flight_s: BTreeMap<String, f64>,
}

/// Keyframes stored at flight time `t_s`: the sample taken there, or the final count at the
/// flight's end; `None` when the flight did not last that long.
fn stored_at(growth: &[GrowthSample], final_stored: u64, flight_s: f64, t_s: f64) -> Option<u64> {
    if let Some(g) = growth.iter().find(|g| g.t_s >= t_s - 1e-6) {
        return Some(g.keyframes_stored);
    }
    (flight_s >= t_s - 1e-6).then_some(final_stored)
}

/// `map_growth_2_to_10_min`: stored at minute 10 over stored at minute 2, minus one.
pub fn growth_2_to_10(f: &MapGrowthFigures) -> Option<f64> {
    match (f.stored_at_2_min, f.stored_at_10_min) {
        (Some(a), Some(b)) if a > 0 => Some(b as f64 / a as f64 - 1.0),
        _ => None,
    }
}

pub fn figures(
    samples: &[PublishedSample],
    stages: &StageStats,
    daemon_cpu_s: f64,
    flight_s: f64,
) -> MapGrowthFigures {
    let cells: HashSet<(i64, i64)> = samples
        .iter()
        .filter(|s| s.keyframe)
        .map(|s| {
            let p = s.truth_from_body.translation.vector / AREA_CELL_M;
            (p.x.floor() as i64, p.y.floor() as i64)
        })
        .collect();
    let area_m2 = cells.len() as f64 * AREA_CELL_M * AREA_CELL_M;
    let stored = stages.keyframes_stored;
    let per_s = |x: f64, span: f64| if span > 0.0 { x / span } else { 0.0 };
    let mapped = stages.growth.iter().find(|g| g.t_s >= MAPPED_FROM_S - 1e-6);
    let last = stages.growth.last();
    let (mapped_cpu, mapped_stages) = match (mapped, last) {
        (Some(a), Some(b)) if b.t_s > a.t_s => {
            let span = b.t_s - a.t_s;
            let stages_per_s = b
                .stage_cpu_s
                .iter()
                .map(|(k, v)| {
                    let before = a.stage_cpu_s.get(k).copied().unwrap_or(0.0);
                    (k.clone(), per_s(v - before, span))
                })
                .collect();
            (
                Some(per_s(b.process_cpu_s - a.process_cpu_s, span)),
                stages_per_s,
            )
        }
        _ => (None, BTreeMap::new()),
    };
    MapGrowthFigures {
        keyframes_seen: stages.keyframes_in_graph,
        keyframes_stored: stored,
        candidates_skipped: stages.candidates_skipped,
        stored_at_2_min: stored_at(&stages.growth, stored, flight_s, GROWTH_SPAN_S.0),
        stored_at_10_min: stored_at(&stages.growth, stored, flight_s, GROWTH_SPAN_S.1),
        area_m2,
        stored_bytes_per_m2: per_s(stages.bytes_per_keyframe * stored as f64, area_m2),
        cpu_per_flight_s: per_s(daemon_cpu_s, flight_s),
        mapped_cpu_per_flight_s: mapped_cpu,
        stage_cpu_per_flight_s: stages
            .stage_cpu_s
            .iter()
            .map(|(k, v)| (k.clone(), per_s(*v, flight_s)))
            .collect(),
        mapped_stage_cpu_per_flight_s: mapped_stages,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t_s: f64, stored: u64) -> GrowthSample {
        GrowthSample {
            t_s,
            keyframes_seen: (t_s * 10.0) as u64,
            keyframes_stored: stored,
            ..GrowthSample::default()
        }
    }

    #[test]
    fn growth_compares_minute_two_with_the_flights_end_at_minute_ten() {
        let growth: Vec<_> = (0..60).map(|i| sample(i as f64 * 10.0, 100 + i)).collect();
        let f = MapGrowthFigures {
            stored_at_2_min: stored_at(&growth, 170, 600.0, 120.0),
            stored_at_10_min: stored_at(&growth, 170, 600.0, 600.0),
            ..MapGrowthFigures::default()
        };
        assert_eq!(f.stored_at_2_min, Some(112));
        assert_eq!(f.stored_at_10_min, Some(170));
        assert!((growth_2_to_10(&f).unwrap() - (170.0 / 112.0 - 1.0)).abs() < 1e-12);
        // A one-minute flight has neither.
        assert_eq!(stored_at(&growth[..6], 50, 60.0, 120.0), None);
    }
}
