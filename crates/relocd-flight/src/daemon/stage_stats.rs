//! The image stages' figures, in the shutdown summary: filled by the `verify` stage, completed
//! by the stage group when it stops ([`super::image_stages::ImageStages::finish`]).

use std::collections::BTreeMap;

use super::map::MapStats;
use super::metrics::{GrowthSample, LatencySummary};
use relocd_core::recorded::{LoopRecord, MergeRecord};

/// Figures of the image stages, in the shutdown summary.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct StageStats {
    pub keyframes_queued: u64,
    pub keyframes_dropped: u64,
    pub keyframes_failed: u64,
    pub keyframes_in_graph: u64,
    /// Live keyframes the map stored (`map.admission`); the others were queries only.
    #[serde(default)]
    pub keyframes_stored: u64,
    /// The fleet link's figures (`fleet.enabled`).
    #[serde(default)]
    pub fleet: Option<crate::fleet::FleetCounts>,
    /// This flight's worlds that came to output in a fleet peer's frame.
    #[serde(default)]
    pub fleet_joins: Vec<FleetJoin>,
    /// Candidates of unstored keyframes left unchecked (`map.unstored_check_s`).
    #[serde(default)]
    pub candidates_skipped: u64,
    pub queue_max_depth: usize,
    pub candidates: u64,
    pub loops_accepted: u64,
    pub loops_rejected: BTreeMap<String, u64>,
    /// Verified loops the graph refused (duplicates, too close in one world).
    pub loops_refused_by_graph: u64,
    /// Verified loops between unjoined worlds that waited for another to agree
    /// (`pose_graph.merge_min_loops`).
    pub loops_held: u64,
    pub loops_switched_off: u64,
    pub worlds: u32,
    pub loops: Vec<LoopRecord>,
    pub merges: Vec<MergeRecord>,
    /// What the stored keyframes keep (features, descriptors, records), bytes per keyframe.
    pub bytes_per_keyframe: f64,
    /// The map file, when `map.path` is set.
    pub map: Option<MapStats>,
    pub latency: BTreeMap<String, LatencySummary>,
    /// CPU time of the image stages by stage, seconds (the threads that did the work).
    #[serde(default)]
    pub stage_cpu_s: BTreeMap<String, f64>,
    /// The map's growth and the CPU spent, every 10 s of VIO time.
    #[serde(default)]
    pub growth: Vec<GrowthSample>,
}

/// A world of this flight that joined a fleet peer's frame.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FleetJoin {
    pub world: u32,
    pub frame_vehicle: u16,
    pub frame_world: u32,
    /// VIO time of the keyframe whose loop joined it.
    pub t_ns: i64,
}
