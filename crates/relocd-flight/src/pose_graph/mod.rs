//! Multi-world pose graph with switchable loop constraints.
//!
//! Keyframes are SE(3) nodes (or x, y, z and a yaw correction in the 4-DoF variant), joined by
//! VIO odometry inside their world and by verified loops within and across worlds. Every loop
//! carries a switch variable `s` (Sünderhauf & Protzel, *Switchable Constraints for Robust Pose
//! Graph SLAM*, IROS 2012): a prior `(1 − s)/Ξ` and the loop residual scaled by `s`, so a loop
//! that contradicts the rest of the graph is switched off instead of bending the map. The first
//! node of each set's reference world is held by a tight prior; the other worlds start from
//! their breadth-first world poses (see [`worlds`]).
//!
//! To stay fast on long runs the graph is reduced: only the first and last keyframe of every
//! world and the keyframes that carry loops are nodes, and the VIO odometry between consecutive
//! nodes of a world is condensed into one edge (the VIO poses compose exactly; the noise grows
//! with the square root of the keyframe steps). Keyframes between nodes get their correction by
//! interpolating the corrections of the neighbouring nodes. Each update is warm-started from the
//! previous solution and runs a few Levenberg–Marquardt iterations ([`factrs`]).
//!
//! A loop between worlds not yet joined is held until `merge_min_loops` loops from other query
//! keyframes agree on the world-to-world transform and their inlier points, together, reach
//! `merge_min_support_m` of the scene: a join is permanent, and loops that all rest on one
//! poster are not independent evidence.
//!
//! [`GraphSolver`] runs this in its own thread and publishes the newest per-world corrections on
//! a `tokio::sync::watch` channel, which the output stage reads without waiting on the solver.
//!
//! | file | what it holds |
//! |---|---|
//! | `worlds.rs` | world ids, the disjoint set of worlds and their breadth-first poses |
//! | `factors.rs` | the residuals: SE(3)/4-DoF odometry and switchable loops |
//! | `graph.rs` | [`PoseGraph`]: the reduced graph, its build and its solve |
//! | `solver.rs` | [`GraphSolver`]: the graph on its own thread, corrections on a watch channel |

mod factors;
mod graph;
mod solver;
pub mod worlds;

use nalgebra::Isometry3;

use relocd_core::util::stats::PointSpread;

pub use graph::PoseGraph;
pub use solver::{GraphInput, GraphSolver};

use worlds::{Merge, NewWorldCause, WorldId, WorldsError};

/// Keyframe ids as the keyframe stream numbers them.
pub type KeyframeId = u64;

/// One keyframe as the pose graph needs it.
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    pub id: KeyframeId,
    pub t_ns: i64,
    /// VIO session id; a change means the VIO re-initialised in a new frame (a new world).
    pub vio_session: u64,
    /// VIO pose of the body in the VIO's world frame (ENU/FLU from the VIO).
    pub world_from_body: Isometry3<f64>,
}

/// A verified loop between two keyframes.
///
/// `query_from_matched` is the pose of the matched keyframe's body in the query keyframe's body
/// frame: a point `p` in matched-body coordinates is `query_from_matched · p` in query-body
/// coordinates. (This is `T_ij` of the issue, with `i` the query and `j` the matched keyframe.)
#[derive(Clone, Debug, PartialEq)]
pub struct LoopMeasurement {
    pub query: KeyframeId,
    pub matched: KeyframeId,
    pub query_from_matched: Isometry3<f64>,
    /// Geometric-check inliers (informational; the graph weights loops by `loop_sigma_*`).
    pub inliers: u32,
    /// Where the check's inliers lie: their 3-D points in the query keyframe's body frame (m).
    /// A join needs the agreeing loops together to reach `merge_min_support_m`.
    pub support: PointSpread,
}

/// How worlds rank in a fleet (docs/fleet.md): the world of the lowest key anchors its set.
/// A world is named by its fleet identity `(vehicle, world)` and keyed by it, so that every
/// vehicle picks the same anchor; with `peers_last` (`fleet.output_frame: own`) every peer's
/// frame ranks after this vehicle's worlds, which then keep their own frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FleetAnchors {
    /// This vehicle's id (`fleet.vehicle_id`).
    pub vehicle: u16,
    /// Worlds kept for peers' frames (`fleet.max_peer_frames`).
    pub frames: u32,
    pub peers_last: bool,
}

impl FleetAnchors {
    /// The anchor key of one of this vehicle's own worlds, of fleet identity `id`.
    pub fn key(&self, id: relocd_core::fleet::WorldIdentity) -> u64 {
        (u64::from(id.vehicle) << 32) | u64::from(id.world)
    }

    /// The anchor key of a world kept for a peer's frame `id`. With `peers_last` every such
    /// frame ranks after this vehicle's worlds. A frame named after one of this vehicle's own
    /// worlds (a peer that joined it announces its keyframes there) ranks just after that
    /// world: it is the same frame, and must join it, not replace it as the anchor.
    pub fn peer_key(&self, id: relocd_core::fleet::WorldIdentity) -> u64 {
        let k = self.key(id);
        if self.peers_last && id.vehicle != self.vehicle {
            k | 1 << 63
        } else if id.vehicle == self.vehicle {
            k | 1 << 62
        } else {
            k
        }
    }
}

/// Why the graph refused an input or could not be solved.
#[derive(Debug, thiserror::Error)]
pub enum PoseGraphError {
    #[error("keyframe {id}: world_from_body is not finite")]
    NonFiniteKeyframe { id: KeyframeId },
    #[error("keyframe {id} was already added")]
    DuplicateKeyframe { id: KeyframeId },
    #[error("keyframe {id}: t_ns {t_ns} is before the previous keyframe's {last_ns}")]
    KeyframeTimeBackwards {
        id: KeyframeId,
        t_ns: i64,
        last_ns: i64,
    },
    #[error("loop {query}→{matched}: {role} keyframe {id} is unknown")]
    UnknownKeyframe {
        query: KeyframeId,
        matched: KeyframeId,
        role: &'static str,
        id: KeyframeId,
    },
    #[error("loop {query}→{matched}: query_from_matched is not finite")]
    NonFiniteLoop {
        query: KeyframeId,
        matched: KeyframeId,
    },
    #[error("loop {id}→{id}: a keyframe cannot close a loop with itself")]
    SelfLoop { id: KeyframeId },
    #[error(
        "loop {query}→{matched}: both in world {world} only {gap} keyframes apart (pose_graph.min_loop_gap = {min}); it repeats the odometry"
    )]
    TooClose {
        query: KeyframeId,
        matched: KeyframeId,
        world: WorldId,
        gap: u32,
        min: u32,
    },
    #[error("loop {query}→{matched} was already added")]
    DuplicateLoop {
        query: KeyframeId,
        matched: KeyframeId,
    },
    #[error("world {world} is not a place for a fleet peer's frame")]
    NotAFleetFrame { world: WorldId },
    #[error("world {world} holds peer frame {named:?}, not {frame:?}")]
    FleetFrameTaken {
        world: WorldId,
        frame: relocd_core::fleet::WorldIdentity,
        named: relocd_core::fleet::WorldIdentity,
    },
    #[error("a prior map can only be loaded into an empty pose graph")]
    PriorAfterStart,
    #[error("a prior map with keyframes needs at least one world")]
    PriorWithoutWorld,
    #[error("cannot start the pose-graph solver thread")]
    SolverSpawn(#[source] std::io::Error),
    #[error("the pose-graph solver thread {0}")]
    SolverGone(&'static str),
    #[error("Levenberg–Marquardt failed: {0}")]
    Optimiser(&'static str),
    #[error("the pose-graph error became {0}, not a finite number")]
    NotFinite(f64),
    #[error(transparent)]
    Worlds(#[from] WorldsError),
}

/// What the graph reports to the rest of the daemon.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// The VIO lost its features for the hold time: nothing from now on ties to earlier frames.
    KidnapDetected { t_ns: i64 },
    WorldCreated {
        world: WorldId,
        t_ns: i64,
        cause: NewWorldCause,
    },
    /// A world joined another set; `link` says whether its pose came direct or by BFS chaining.
    WorldsMerged(Merge),
    /// A verified loop between worlds not yet joined, held until another agrees with it
    /// (`pose_graph.merge_min_loops`) and they reach `merge_min_support_m` together; `agreeing`
    /// held loops already agree with it, and with them its support reaches `support_m`.
    LoopHeld {
        query: KeyframeId,
        matched: KeyframeId,
        agreeing: u32,
        support_m: f64,
    },
    /// The optimised switch of this loop fell below `pose_graph.switch_off_below`.
    LoopSwitchedOff {
        query: KeyframeId,
        matched: KeyframeId,
        switch: f64,
    },
    /// An input the graph refused (from [`GraphSolver`], which has nobody to return it to).
    InputRejected { reason: String },
}

/// The newest correction of one world.
#[derive(Clone, Debug, PartialEq)]
pub struct WorldCorrection {
    pub world: WorldId,
    /// The reference (oldest) world of the world's set: the frame the corrected pose is in.
    pub reference: WorldId,
    /// `T_ref←world`: maps the world's VIO poses into the reference frame, taken at the world's
    /// newest graph node.
    pub ref_from_world: Isometry3<f64>,
}

/// Corrections of every world after one graph update.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Corrections {
    /// Counts graph updates; 0 before the first.
    pub version: u64,
    /// Keyframes and loops the solution covers.
    pub keyframes: usize,
    pub loops: usize,
    /// Inputs the solver thread has taken (applied or refused) when this was published: a
    /// sender that counts what it sent knows when its inputs are reflected here.
    pub inputs: u64,
    /// Indexed by world id.
    pub worlds: Vec<WorldCorrection>,
}

impl Corrections {
    pub fn get(&self, world: WorldId) -> Option<&WorldCorrection> {
        self.worlds.get(world.0 as usize)
    }
}

/// Figures of one graph update.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SolveReport {
    pub nodes: usize,
    pub loops: usize,
    pub factors: usize,
    pub iterations: usize,
    pub error_before: f64,
    pub error_after: f64,
    pub events: Vec<Event>,
}

/// A keyframe's pose after correction.
#[derive(Clone, Debug, PartialEq)]
pub struct CorrectedKeyframe {
    pub id: KeyframeId,
    pub t_ns: i64,
    pub world: WorldId,
    pub reference: WorldId,
    pub ref_from_body: Isometry3<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use relocd_core::fleet::WorldIdentity;

    fn id(vehicle: u16, world: u32) -> WorldIdentity {
        WorldIdentity { vehicle, world }
    }

    #[test]
    fn fleet_keys_rank_by_identity_or_put_peers_last() {
        let fleet = FleetAnchors {
            vehicle: 2,
            frames: 4,
            peers_last: false,
        };
        // `fleet`: vehicle 1's frame anchors vehicle 2's worlds, vehicle 3's does not.
        assert!(fleet.peer_key(id(1, 9)) < fleet.key(id(2, 4)));
        assert!(fleet.peer_key(id(3, 0)) > fleet.key(id(2, 4)));
        // A peer's keyframes announced in one of this vehicle's own frames join that world.
        assert!(fleet.peer_key(id(2, 4)) > fleet.key(id(2, 4)));
        assert!(fleet.peer_key(id(2, 4)) > fleet.peer_key(id(3, 0)));
        // `own`: every peer's frame ranks after this vehicle's worlds.
        let own = FleetAnchors {
            peers_last: true,
            ..fleet
        };
        assert!(own.peer_key(id(1, 0)) > own.key(id(2, 100)));
        assert!(own.peer_key(id(1, 0)) < own.peer_key(id(3, 0)));
    }
}
