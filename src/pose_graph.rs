//! Multi-world pose graph with switchable loop constraints.
//!
//! Keyframes are SE(3) nodes (or x, y, z and a yaw correction in the 4-DoF variant), joined by
//! VIO odometry inside their world and by verified loops within and across worlds. Every loop
//! carries a switch variable `s` (Sünderhauf & Protzel, *Switchable Constraints for Robust Pose
//! Graph SLAM*, IROS 2012): a prior `(1 − s)/Ξ` and the loop residual scaled by `s`, so a loop
//! that contradicts the rest of the graph is switched off instead of bending the map. The first
//! node of each set's reference world is held by a tight prior; the other worlds start from
//! their breadth-first world poses (see [`crate::worlds`]).
//!
//! To stay fast on long runs the graph is reduced: only the first and last keyframe of every
//! world and the keyframes that carry loops are nodes, and the VIO odometry between consecutive
//! nodes of a world is condensed into one edge (the VIO poses compose exactly; the noise grows
//! with the square root of the keyframe steps). Keyframes between nodes get their correction by
//! interpolating the corrections of the neighbouring nodes. Each update is warm-started from the
//! previous solution and runs a few Levenberg–Marquardt iterations ([`factrs`]).
//!
//! [`GraphSolver`] runs this in its own thread and publishes the newest per-world corrections on
//! a `tokio::sync::watch` channel, which the output stage reads without waiting on the solver.

// Frames are spelled as in the maths: `a_T_b` is the pose of frame b in frame a.
#![allow(non_snake_case)]

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::sync::mpsc;
use std::thread::JoinHandle;

use factrs::{
    assign_symbols,
    containers::{FactorBuilder, Graph, Key, Values},
    linalg::{DiffResult, ForwardProp, MatrixX, Numeric, Vector, VectorX},
    noise::GaussianNoise,
    optimizers::{LevenMarquardt, OptError, Optimizer},
    residuals::{PriorResidual, Residual2, Residual3},
    variables::{MatrixLieGroup, SE3, SO3, Variable, VectorVar1, VectorVar4},
};
use nalgebra::{
    Const, Isometry3, Matrix3, Matrix6, Quaternion, Translation3, UnitQuaternion, Vector3,
};
use tokio::sync::watch;

use crate::params::{GraphDof, PoseGraphParams};
use crate::trajectory::is_finite_pose;
use crate::worlds::{Merge, NewWorldCause, WorldId, WorldPoses, Worlds, WorldsError};

/// Keyframe ids as the keyframe stream numbers them.
pub type KeyframeId = u64;

assign_symbols!(X: SE3; P: VectorVar4; S: VectorVar1);

/// One keyframe as the pose graph needs it.
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    pub id: KeyframeId,
    pub t_ns: i64,
    /// VIO session id; a change means the VIO re-initialised in a new frame (a new world).
    pub vio_session: u64,
    /// VIO pose of the body in the VIO's world frame (ENU/FLU from the VIO).
    pub world_T_body: Isometry3<f64>,
}

/// A verified loop between two keyframes.
///
/// `query_T_matched` is the pose of the matched keyframe's body in the query keyframe's body
/// frame: a point `p` in matched-body coordinates is `query_T_matched · p` in query-body
/// coordinates. (This is `T_ij` of the issue, with `i` the query and `j` the matched keyframe.)
#[derive(Clone, Debug, PartialEq)]
pub struct LoopMeasurement {
    pub query: KeyframeId,
    pub matched: KeyframeId,
    pub query_T_matched: Isometry3<f64>,
    /// Geometric-check inliers (informational; the graph weights loops by `loop_sigma_*`).
    pub inliers: u32,
}

/// Why the graph refused an input or could not be solved.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PoseGraphError {
    #[error("keyframe {id}: world_T_body is not finite")]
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
    #[error("loop {query}→{matched}: query_T_matched is not finite")]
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
    #[error("pose graph solver failed: {0}")]
    Solver(String),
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
    pub ref_T_world: Isometry3<f64>,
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
    pub ref_T_body: Isometry3<f64>,
}

#[derive(Clone, Debug)]
struct KeyframeRecord {
    id: KeyframeId,
    t_ns: i64,
    world: WorldId,
    /// Position in the world's keyframe sequence.
    seq: u32,
    /// VIO path length from the world's first keyframe (m).
    path_m: f64,
    world_T_body: Isometry3<f64>,
}

#[derive(Clone, Debug)]
struct LoopRecord {
    query: usize,
    matched: usize,
    query_T_matched: Isometry3<f64>,
    switch: f64,
    off: bool,
}

/// The graph's state: keyframes, worlds, loops and the last solution.
#[derive(Debug)]
pub struct PoseGraph {
    params: PoseGraphParams,
    worlds: Worlds,
    world_session: Vec<Option<u64>>,
    keyframes: Vec<KeyframeRecord>,
    index: HashMap<KeyframeId, usize>,
    world_keyframes: Vec<Vec<usize>>,
    loops: Vec<LoopRecord>,
    loop_pairs: HashSet<(usize, usize)>,
    /// Optimised `ref_T_body` of the last solve's nodes, by keyframe index.
    solved: HashMap<usize, Isometry3<f64>>,
    /// Nodes of the last solve per world, as (seq, keyframe index), sorted.
    solved_nodes: Vec<Vec<(u32, usize)>>,
    /// Reference world each world's solved values are expressed in.
    solved_reference: Vec<Option<WorldId>>,
    version: u64,
    dirty: bool,
}

fn to_se3(p: &Isometry3<f64>) -> SE3 {
    let q = p.rotation;
    SE3::from_rot_trans(SO3::from_xyzw(q.i, q.j, q.k, q.w), p.translation.vector)
}

fn from_se3(x: &SE3) -> Isometry3<f64> {
    let v = x.rot().xyzw;
    Isometry3::from_parts(
        Translation3::from(x.xyz().into_owned()),
        UnitQuaternion::new_normalize(Quaternion::new(v[3], v[0], v[1], v[2])),
    )
}

/// Yaw of a rotation that is (close to) a rotation about z.
fn yaw_of(r: &Matrix3<f64>) -> f64 {
    r[(1, 0)].atan2(r[(0, 0)])
}

fn rot_z(yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
}

/// `r = (T_i · Z) ⊖ T_j = log(T_j⁻¹ · T_i · Z)` (factrs' right convention, rotation first) with
/// its Jacobians for right perturbations `T ← T · exp(δ)`:
/// `∂r/∂δ_i = J_r⁻¹(r) · Ad(Z⁻¹)` and `∂r/∂δ_j = −J_r⁻¹(r) · Ad(E⁻¹)`, `E = T_j⁻¹ T_i Z`, with
/// `J_r⁻¹(r) ≈ I + ½ ad(r)` (Solà et al., *A micro Lie theory*, 2018). Written out because
/// forward-mode dual numbers over SE(3) made each update several times slower.
fn between6(ti: &SE3, tj: &SE3, z: &SE3) -> (VectorX, Matrix6<f64>, Matrix6<f64>) {
    let e = tj.inverse().compose(ti).compose(z);
    let r = e.log();
    let mut ad = Matrix6::zeros();
    let w = Vector3::new(r[0], r[1], r[2]);
    let v = Vector3::new(r[3], r[4], r[5]);
    let (wx, vx) = (w.cross_matrix(), v.cross_matrix());
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&wx);
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&wx);
    ad.fixed_view_mut::<3, 3>(3, 0).copy_from(&vx);
    let jr_inv = Matrix6::identity() + ad * 0.5;
    let ji = jr_inv * z.inverse().adjoint();
    let jj = -(jr_inv * e.inverse().adjoint());
    (r, ji, jj)
}

/// SE(3) odometry between two nodes: `(T_i · Z) ⊖ T_j`.
#[derive(Clone, Debug)]
struct Between6 {
    i_T_j: SE3,
}

#[factrs::mark]
impl Residual2 for Between6 {
    type Differ = ForwardProp<Const<12>>;
    type V1 = SE3;
    type V2 = SE3;
    type DimIn = Const<12>;
    type DimOut = Const<6>;

    fn residual2<T: Numeric>(&self, i: SE3<T>, j: SE3<T>) -> VectorX<T> {
        i.compose(&self.i_T_j.cast::<T>()).ominus(&j)
    }

    fn residual2_jacobian(&self, values: &Values, keys: &[Key]) -> DiffResult<VectorX, MatrixX> {
        let (Some(i), Some(j)) = (
            values.get_unchecked::<_, SE3>(keys[0]),
            values.get_unchecked::<_, SE3>(keys[1]),
        ) else {
            // The graph is built with every key present; nothing to linearise otherwise.
            return DiffResult {
                value: VectorX::zeros(6),
                diff: MatrixX::zeros(6, 12),
            };
        };
        let (r, ji, jj) = between6(i, j, &self.i_T_j);
        let mut diff = MatrixX::zeros(6, 12);
        diff.view_mut((0, 0), (6, 6)).copy_from(&ji);
        diff.view_mut((0, 6), (6, 6)).copy_from(&jj);
        DiffResult { value: r, diff }
    }
}

/// Appends the switch prior's residual `1 − s` (whitened by Ξ through the factor's noise) to a
/// loop residual scaled by `s`: Sünderhauf & Protzel's switched loop and switch prior in one
/// factor, which halves the factors the solver handles per loop.
fn switched<T: Numeric>(r: VectorX<T>, s: T) -> VectorX<T> {
    let n = r.len();
    VectorX::from_iterator(
        n + 1,
        r.iter()
            .map(|x| *x * s)
            .chain(std::iter::once(T::from(1.0) - s)),
    )
}

/// Switched SE(3) loop with its switch prior: `[s · ((T_q · Z) ⊖ T_m); 1 − s]`.
#[derive(Clone, Debug)]
struct SwitchedBetween6 {
    query_T_matched: SE3,
}

#[factrs::mark]
impl Residual3 for SwitchedBetween6 {
    type Differ = ForwardProp<Const<13>>;
    type V1 = SE3;
    type V2 = SE3;
    type V3 = VectorVar1;
    type DimIn = Const<13>;
    type DimOut = Const<7>;

    fn residual3<T: Numeric>(&self, q: SE3<T>, m: SE3<T>, s: VectorVar1<T>) -> VectorX<T> {
        switched(
            q.compose(&self.query_T_matched.cast::<T>()).ominus(&m),
            s.0[0],
        )
    }

    fn residual3_jacobian(&self, values: &Values, keys: &[Key]) -> DiffResult<VectorX, MatrixX> {
        let (Some(q), Some(m), Some(s)) = (
            values.get_unchecked::<_, SE3>(keys[0]),
            values.get_unchecked::<_, SE3>(keys[1]),
            values.get_unchecked::<_, VectorVar1>(keys[2]),
        ) else {
            return DiffResult {
                value: VectorX::zeros(7),
                diff: MatrixX::zeros(7, 13),
            };
        };
        let s = s.0[0];
        let (r, jq, jm) = between6(q, m, &self.query_T_matched);
        let mut diff = MatrixX::zeros(7, 13);
        diff.view_mut((0, 0), (6, 6)).copy_from(&(jq * s));
        diff.view_mut((0, 6), (6, 6)).copy_from(&(jm * s));
        diff.view_mut((0, 12), (6, 1)).copy_from(&r);
        diff[(6, 12)] = -1.0;
        DiffResult {
            value: switched(r, s),
            diff,
        }
    }
}

/// Relative 4-DoF constraint between nodes `i` and `j` whose attitude is `Rz(a) · R_vio`
/// (roll and pitch stay the VIO's, observable from gravity): the translation of `j` in `i`'s
/// body frame and the difference of the yaw corrections (after Qin et al., VINS-Mono, 4-DoF
/// pose graph).
#[derive(Clone, Debug)]
struct Relative4 {
    r_vio_i: Matrix3<f64>,
    i_t_j: Vector3<f64>,
    yaw_ij: f64,
}

impl Relative4 {
    fn new(vio_i: &Isometry3<f64>, vio_j: &Isometry3<f64>, i_T_j: &Isometry3<f64>) -> Self {
        let r_i = vio_i.rotation.to_rotation_matrix().into_inner();
        let r_j = vio_j.rotation.to_rotation_matrix().into_inner();
        let r_ij = i_T_j.rotation.to_rotation_matrix().into_inner();
        Self {
            r_vio_i: r_i,
            i_t_j: i_T_j.translation.vector,
            yaw_ij: yaw_of(&(r_i * r_ij * r_j.transpose())),
        }
    }

    fn error<T: Numeric>(&self, i: &VectorVar4<T>, j: &VectorVar4<T>) -> VectorX<T> {
        let (c, s) = (i.0[3].cos(), i.0[3].sin());
        let d = Vector3::new(j.0[0] - i.0[0], j.0[1] - i.0[1], j.0[2] - i.0[2]);
        let rz_t_d = Vector3::new(c * d.x + s * d.y, c * d.y - s * d.x, d.z);
        let t = self.r_vio_i.cast::<T>().transpose() * rz_t_d - self.i_t_j.cast::<T>();
        let dyaw = j.0[3] - i.0[3] - T::from(self.yaw_ij);
        let dyaw = dyaw.sin().atan2(dyaw.cos());
        VectorX::from_vec(vec![t.x, t.y, t.z, dyaw])
    }
}

#[factrs::mark]
impl Residual2 for Relative4 {
    type Differ = ForwardProp<Const<8>>;
    type V1 = VectorVar4;
    type V2 = VectorVar4;
    type DimIn = Const<8>;
    type DimOut = Const<4>;

    fn residual2<T: Numeric>(&self, i: VectorVar4<T>, j: VectorVar4<T>) -> VectorX<T> {
        self.error(&i, &j)
    }
}

/// Switched 4-DoF loop with its switch prior: `[s · Relative4; 1 − s]`.
#[derive(Clone, Debug)]
struct SwitchedRelative4(Relative4);

#[factrs::mark]
impl Residual3 for SwitchedRelative4 {
    type Differ = ForwardProp<Const<9>>;
    type V1 = VectorVar4;
    type V2 = VectorVar4;
    type V3 = VectorVar1;
    type DimIn = Const<9>;
    type DimOut = Const<5>;

    fn residual3<T: Numeric>(
        &self,
        i: VectorVar4<T>,
        j: VectorVar4<T>,
        s: VectorVar1<T>,
    ) -> VectorX<T> {
        switched(self.0.error(&i, &j), s.0[0])
    }
}

/// Std of the prior holding a set's first reference node (m and rad): "fixed" for the solver.
const FIXED_SIGMA: f64 = 1e-5;
/// Std of the weak prior on the first node of every other world (m and rad); it only keeps a
/// world whose every loop is switched off from leaving the solver's system singular.
const LOOSE_SIGMA_M: f64 = 1e3;
const LOOSE_SIGMA_RAD: f64 = 3.0;

impl PoseGraph {
    pub fn new(params: PoseGraphParams) -> Self {
        Self {
            params,
            worlds: Worlds::new(),
            world_session: Vec::new(),
            keyframes: Vec::new(),
            index: HashMap::new(),
            world_keyframes: Vec::new(),
            loops: Vec::new(),
            loop_pairs: HashSet::new(),
            solved: HashMap::new(),
            solved_nodes: Vec::new(),
            solved_reference: Vec::new(),
            version: 0,
            dirty: false,
        }
    }

    pub fn params(&self) -> &PoseGraphParams {
        &self.params
    }

    pub fn worlds(&self) -> &Worlds {
        &self.worlds
    }

    pub fn keyframe_count(&self) -> usize {
        self.keyframes.len()
    }

    pub fn loop_count(&self) -> usize {
        self.loops.len()
    }

    /// Whether inputs arrived since the last solve.
    pub fn dirty(&self) -> bool {
        self.dirty
    }

    /// Starts a new world for the keyframes that follow (a kidnap or a VIO re-initialisation).
    /// Keyframes taken while [`crate::worlds::TrackingState::Kidnapped`] should not be added:
    /// the VIO pose is not trustworthy until its features recover.
    pub fn start_world(&mut self, t_ns: i64, cause: NewWorldCause) -> Vec<Event> {
        let mut events = Vec::new();
        if matches!(cause, NewWorldCause::FeatureCollapse { .. }) {
            events.push(Event::KidnapDetected { t_ns });
        }
        let world = self.worlds.create(t_ns, cause);
        self.world_session.push(None);
        self.world_keyframes.push(Vec::new());
        self.solved_nodes.push(Vec::new());
        self.solved_reference.push(None);
        self.dirty = true;
        tracing::info!(%world, ?cause, "world created");
        events.push(Event::WorldCreated { world, t_ns, cause });
        events
    }

    /// Adds a keyframe to the current world; a first keyframe or a new VIO session starts a
    /// world first.
    pub fn add_keyframe(&mut self, kf: Keyframe) -> Result<Vec<Event>, PoseGraphError> {
        if !is_finite_pose(&kf.world_T_body) {
            return Err(PoseGraphError::NonFiniteKeyframe { id: kf.id });
        }
        if self.index.contains_key(&kf.id) {
            return Err(PoseGraphError::DuplicateKeyframe { id: kf.id });
        }
        let mut events = Vec::new();
        match self.worlds.current() {
            None => events.extend(self.start_world(kf.t_ns, NewWorldCause::Start)),
            Some(w) => {
                if let Some(from) = self.world_session[w.0 as usize]
                    && from != kf.vio_session
                {
                    events.extend(self.start_world(
                        kf.t_ns,
                        NewWorldCause::SessionChange {
                            from,
                            to: kf.vio_session,
                        },
                    ));
                }
            }
        }
        let Some(world) = self.worlds.current() else {
            return Err(PoseGraphError::Worlds(WorldsError::UnknownWorld(WorldId(
                0,
            ))));
        };
        let wi = world.0 as usize;
        if let Some(&last) = self.world_keyframes[wi].last() {
            let last_ns = self.keyframes[last].t_ns;
            if kf.t_ns < last_ns {
                return Err(PoseGraphError::KeyframeTimeBackwards {
                    id: kf.id,
                    t_ns: kf.t_ns,
                    last_ns,
                });
            }
        }
        self.world_session[wi] = Some(kf.vio_session);
        let path_m = self.world_keyframes[wi].last().map_or(0.0, |&last| {
            let prev = &self.keyframes[last];
            prev.path_m
                + (kf.world_T_body.translation.vector - prev.world_T_body.translation.vector).norm()
        });
        let idx = self.keyframes.len();
        self.keyframes.push(KeyframeRecord {
            id: kf.id,
            t_ns: kf.t_ns,
            world,
            seq: self.world_keyframes[wi].len() as u32,
            path_m,
            world_T_body: kf.world_T_body,
        });
        self.world_keyframes[wi].push(idx);
        self.index.insert(kf.id, idx);
        Ok(events)
    }

    /// Adds a verified loop. Degenerate loops are refused with the reason; an inter-world loop
    /// links the two worlds and may merge their sets.
    pub fn add_loop(&mut self, l: &LoopMeasurement) -> Result<Vec<Event>, PoseGraphError> {
        let (query, matched) = (l.query, l.matched);
        if query == matched {
            return Err(PoseGraphError::SelfLoop { id: query });
        }
        let find = |role: &'static str, id: KeyframeId| {
            self.index
                .get(&id)
                .copied()
                .ok_or(PoseGraphError::UnknownKeyframe {
                    query,
                    matched,
                    role,
                    id,
                })
        };
        let qi = find("query", query)?;
        let mi = find("matched", matched)?;
        if !is_finite_pose(&l.query_T_matched) {
            return Err(PoseGraphError::NonFiniteLoop { query, matched });
        }
        let (q, m) = (&self.keyframes[qi], &self.keyframes[mi]);
        if q.world == m.world {
            let gap = q.seq.abs_diff(m.seq);
            if gap < self.params.min_loop_gap {
                return Err(PoseGraphError::TooClose {
                    query,
                    matched,
                    world: q.world,
                    gap,
                    min: self.params.min_loop_gap,
                });
            }
        }
        let pair = (qi.min(mi), qi.max(mi));
        if self.loop_pairs.contains(&pair) {
            return Err(PoseGraphError::DuplicateLoop { query, matched });
        }
        let mut events = Vec::new();
        if q.world != m.world {
            let a_T_b = q.world_T_body * l.query_T_matched * m.world_T_body.inverse();
            for merge in self
                .worlds
                .link(q.world, m.world, a_T_b, (query, matched))?
            {
                tracing::info!(world = %merge.world, reference = %merge.reference,
                    link = ?merge.link, query, matched, "worlds merged");
                events.push(Event::WorldsMerged(merge));
            }
        }
        self.loop_pairs.insert(pair);
        self.loops.push(LoopRecord {
            query: qi,
            matched: mi,
            query_T_matched: l.query_T_matched,
            switch: 1.0,
            off: false,
        });
        self.dirty = true;
        Ok(events)
    }

    /// `T_ref←world` of world `w` from the breadth-first chaining of direct world links alone
    /// (no optimisation), with its reference world.
    pub fn world_pose_bfs(
        &mut self,
        w: WorldId,
    ) -> Result<(WorldId, Isometry3<f64>), PoseGraphError> {
        let (reference, pose, _) = self.worlds.pose_in_reference(w)?;
        Ok((reference, pose))
    }

    pub fn reference_of(&mut self, w: WorldId) -> Result<WorldId, PoseGraphError> {
        Ok(self.worlds.reference(w)?)
    }

    /// Switch value of every loop, in the order the loops were added.
    pub fn loop_switches(&self) -> Vec<(KeyframeId, KeyframeId, f64)> {
        self.loops
            .iter()
            .map(|l| {
                (
                    self.keyframes[l.query].id,
                    self.keyframes[l.matched].id,
                    l.switch,
                )
            })
            .collect()
    }

    /// Correction `T_ref←world` at position `seq` of world `w`, interpolated between the last
    /// solve's nodes (linear in translation, slerp in rotation); `None` before any solve of `w`.
    fn correction_at(&self, w: usize, seq: u32) -> Option<Isometry3<f64>> {
        let nodes = self.solved_nodes.get(w)?;
        let corr = |k: usize| -> Option<Isometry3<f64>> {
            Some(self.solved.get(&k)? * self.keyframes[k].world_T_body.inverse())
        };
        let pos = nodes.partition_point(|&(s, _)| s <= seq);
        if pos == 0 {
            return corr(nodes.first()?.1);
        }
        let (sa, ka) = nodes[pos - 1];
        if pos == nodes.len() || sa == seq {
            return corr(ka);
        }
        let (sb, kb) = nodes[pos];
        let alpha = f64::from(seq - sa) / f64::from(sb - sa);
        let (ca, cb) = (corr(ka)?, corr(kb)?);
        Some(Isometry3::from_parts(
            Translation3::from(ca.translation.vector.lerp(&cb.translation.vector, alpha)),
            ca.rotation.slerp(&cb.rotation, alpha),
        ))
    }

    /// Every keyframe's corrected pose `ref_T_body` with its world and reference, in the order
    /// added (keyframes of worlds never solved keep their VIO pose in their own frame).
    pub fn corrected_keyframes(&self) -> Vec<CorrectedKeyframe> {
        let mut out = Vec::with_capacity(self.keyframes.len());
        for k in &self.keyframes {
            let wi = k.world.0 as usize;
            let (reference, corr) = match (self.solved_reference[wi], self.correction_at(wi, k.seq))
            {
                (Some(r), Some(c)) => (r, c),
                _ => (k.world, Isometry3::identity()),
            };
            out.push(CorrectedKeyframe {
                id: k.id,
                t_ns: k.t_ns,
                world: k.world,
                reference,
                ref_T_body: corr * k.world_T_body,
            });
        }
        out
    }

    /// The newest correction of every world.
    pub fn corrections(&self) -> Corrections {
        let worlds = (0..self.world_keyframes.len())
            .map(|wi| {
                let world = WorldId(wi as u32);
                let last_seq = self.world_keyframes[wi].len().saturating_sub(1) as u32;
                match (self.solved_reference[wi], self.correction_at(wi, last_seq)) {
                    (Some(reference), Some(ref_T_world)) => WorldCorrection {
                        world,
                        reference,
                        ref_T_world,
                    },
                    _ => WorldCorrection {
                        world,
                        reference: world,
                        ref_T_world: Isometry3::identity(),
                    },
                }
            })
            .collect();
        Corrections {
            version: self.version,
            keyframes: self.keyframes.len(),
            loops: self.loops.len(),
            inputs: 0,
            worlds,
        }
    }

    /// Optimises the reduced graph, warm-started from the previous solution.
    pub fn solve(&mut self) -> Result<SolveReport, PoseGraphError> {
        self.dirty = false;
        self.version += 1;
        let nw = self.world_keyframes.len();
        let mut refs = Vec::with_capacity(nw);
        for w in 0..nw {
            refs.push(self.worlds.reference(WorldId(w as u32))?);
        }
        // Nodes: loop keyframes (those within `node_merge_kf` of the previous node share it),
        // plus the first and last keyframe of every world whose set has a loop (a set without
        // loops has nothing to correct).
        let mut seqs: Vec<Vec<u32>> = vec![Vec::new(); nw];
        let mut set_has_loop = vec![false; nw];
        for l in &self.loops {
            for k in [l.query, l.matched] {
                let r = &self.keyframes[k];
                seqs[r.world.0 as usize].push(r.seq);
                set_has_loop[refs[r.world.0 as usize].0 as usize] = true;
            }
        }
        let mut in_graph = vec![false; nw];
        for w in 0..nw {
            let n = self.world_keyframes[w].len() as u32;
            if n == 0 || !set_has_loop[refs[w].0 as usize] {
                seqs[w].clear();
                continue;
            }
            in_graph[w] = true;
            seqs[w].sort_unstable();
            let mut merged = vec![0];
            for &q in &seqs[w] {
                if merged
                    .last()
                    .is_some_and(|&last| q > last + self.params.node_merge_kf)
                {
                    merged.push(q);
                }
            }
            if merged.last() != Some(&(n - 1)) {
                merged.push(n - 1);
            }
            seqs[w] = merged;
        }
        // Initial values in each world's current reference frame.
        let mut bfs: HashMap<WorldId, WorldPoses> = HashMap::new();
        let mut nodes: Vec<usize> = Vec::new();
        let mut node_of: HashMap<usize, u32> = HashMap::new();
        let mut init: Vec<Isometry3<f64>> = Vec::new();
        for w in 0..nw {
            if !in_graph[w] {
                continue;
            }
            let reference = refs[w];
            let poses = bfs
                .entry(reference)
                .or_insert_with(|| self.worlds.poses_in(reference));
            let from_bfs = poses
                .get(&WorldId(w as u32))
                .map(|(p, _)| *p)
                .unwrap_or_else(Isometry3::identity);
            let shift = self.solved_reference[w].and_then(|old| poses.get(&old).map(|(p, _)| *p));
            for &s in &seqs[w] {
                let k = self.world_keyframes[w][s as usize];
                let vio = self.keyframes[k].world_T_body;
                let pose = match shift {
                    Some(ref_T_old) => match self.solved.get(&k) {
                        Some(p) => ref_T_old * p,
                        None => match self.correction_at(w, s) {
                            Some(c) => ref_T_old * c * vio,
                            None => from_bfs * vio,
                        },
                    },
                    None => from_bfs * vio,
                };
                node_of.insert(k, nodes.len() as u32);
                nodes.push(k);
                init.push(pose);
            }
        }
        let mut report = SolveReport {
            nodes: nodes.len(),
            loops: self.loops.len(),
            ..SolveReport::default()
        };
        if nodes.is_empty() {
            return Ok(report);
        }
        let (graph, values) = self.build(&refs, &seqs, &in_graph, &nodes, &node_of, &init);
        report.factors = graph.len();
        let max_iterations = self.params.max_iterations as usize;
        let stop = self.params.stop_rel_decrease;
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            optimise(graph, values, max_iterations, stop)
        }))
        .map_err(|_| PoseGraphError::Solver("the factor graph solver panicked".to_string()))??;
        let (values, iterations, before, after) = outcome;
        report.iterations = iterations;
        report.error_before = before;
        report.error_after = after;
        // Read back the nodes and switches.
        self.solved.clear();
        for (n, &k) in nodes.iter().enumerate() {
            let vio = &self.keyframes[k].world_T_body;
            let pose = match self.params.dof {
                GraphDof::Six => values.get(X(n as u32)).map(from_se3),
                GraphDof::Four => values.get(P(n as u32)).map(|v: &VectorVar4| {
                    Isometry3::from_parts(
                        Translation3::new(v.0[0], v.0[1], v.0[2]),
                        rot_z(v.0[3]) * vio.rotation,
                    )
                }),
            };
            if let Some(p) = pose {
                self.solved.insert(k, p);
            }
        }
        for w in 0..nw {
            if in_graph[w] {
                self.solved_nodes[w] = seqs[w]
                    .iter()
                    .map(|&s| (s, self.world_keyframes[w][s as usize]))
                    .collect();
                self.solved_reference[w] = Some(refs[w]);
            } else {
                self.solved_nodes[w].clear();
                self.solved_reference[w] = None;
            }
        }
        let off_below = self.params.switch_off_below;
        for (i, l) in self.loops.iter_mut().enumerate() {
            if let Some(s) = values.get(S(i as u32)) {
                l.switch = s.0[0];
            }
            if l.switch < off_below && !l.off {
                l.off = true;
                let (query, matched) = (self.keyframes[l.query].id, self.keyframes[l.matched].id);
                tracing::info!(query, matched, switch = l.switch, "loop switched off");
                report.events.push(Event::LoopSwitchedOff {
                    query,
                    matched,
                    switch: l.switch,
                });
            } else if l.switch >= 0.5 * (1.0 + off_below) {
                // Re-armed only once well back on, so a switch hovering at the threshold does
                // not report again at every update.
                l.off = false;
            }
        }
        Ok(report)
    }

    /// The graph node keyframe `k` is attached to: the last node at or before it in its world.
    fn node_at(&self, seqs: &[Vec<u32>], k: usize) -> usize {
        let r = &self.keyframes[k];
        let w = r.world.0 as usize;
        let nodes = &seqs[w];
        match nodes.partition_point(|&s| s <= r.seq).checked_sub(1) {
            Some(i) => self.world_keyframes[w][nodes[i] as usize],
            None => k,
        }
    }

    /// Std (rad, m) of a condensed odometry edge over `steps` keyframe steps from keyframe `a`
    /// to `b`: a random walk per step plus a drift proportional to the distance travelled.
    fn odometry_sigmas(&self, a: usize, b: usize, steps: f64) -> (f64, f64) {
        let p = &self.params;
        let dist = (self.keyframes[b].path_m - self.keyframes[a].path_m).abs();
        let walk_rad = p.odom_sigma_deg.to_radians() * steps.sqrt();
        let walk_m = p.odom_sigma_m * steps.sqrt();
        let drift_rad = p.odom_yaw_drift_deg_per_m.to_radians() * dist;
        let drift_m = p.odom_drift_pct * 0.01 * dist;
        (walk_rad.hypot(drift_rad), walk_m.hypot(drift_m))
    }

    /// The factrs graph and initial values of the reduced problem.
    fn build(
        &self,
        refs: &[WorldId],
        seqs: &[Vec<u32>],
        in_graph: &[bool],
        nodes: &[usize],
        node_of: &HashMap<usize, u32>,
        init: &[Isometry3<f64>],
    ) -> (Graph, Values) {
        let p = &self.params;
        let loop_rad = p.loop_sigma_deg.to_radians();
        let mut graph = Graph::new();
        let mut values = Values::new();
        let vio = |k: usize| &self.keyframes[k].world_T_body;
        for (n, pose) in init.iter().enumerate() {
            match p.dof {
                GraphDof::Six => {
                    values.insert(X(n as u32), to_se3(pose));
                }
                GraphDof::Four => {
                    let k = nodes[n];
                    let r = pose.rotation * vio(k).rotation.inverse();
                    let t = pose.translation.vector;
                    let yaw = yaw_of(r.to_rotation_matrix().matrix());
                    values.insert(P(n as u32), VectorVar4::new(t.x, t.y, t.z, yaw));
                }
            }
        }
        for w in 0..seqs.len() {
            if !in_graph[w] {
                continue;
            }
            let kfs = &self.world_keyframes[w];
            let first = kfs[seqs[w][0] as usize];
            let n0 = node_of[&first];
            let is_reference = refs[w].0 as usize == w;
            let (prior_pose, rad, m) = if is_reference {
                (*vio(first), FIXED_SIGMA, FIXED_SIGMA)
            } else {
                (init[n0 as usize], LOOSE_SIGMA_RAD, LOOSE_SIGMA_M)
            };
            match p.dof {
                GraphDof::Six => graph.add_factor(
                    FactorBuilder::<6>::new1(PriorResidual::new(to_se3(&prior_pose)), X(n0))
                        .noise(GaussianNoise::<6>::from_split_sigma(rad, m))
                        .build(),
                ),
                GraphDof::Four => {
                    let r = prior_pose.rotation * vio(first).rotation.inverse();
                    let t = prior_pose.translation.vector;
                    let yaw = yaw_of(r.to_rotation_matrix().matrix());
                    graph.add_factor(
                        FactorBuilder::<4>::new1(
                            PriorResidual::new(VectorVar4::new(t.x, t.y, t.z, yaw)),
                            P(n0),
                        )
                        .noise(GaussianNoise::<4>::from_diag_sigmas(m, m, m, rad))
                        .build(),
                    )
                }
            }
            for pair in seqs[w].windows(2) {
                let (a, b) = (kfs[pair[0] as usize], kfs[pair[1] as usize]);
                let (na, nb) = (node_of[&a], node_of[&b]);
                let (rad, m) = self.odometry_sigmas(a, b, f64::from(pair[1] - pair[0]));
                let a_T_b = vio(a).inverse() * vio(b);
                match p.dof {
                    GraphDof::Six => graph.add_factor(
                        FactorBuilder::<6>::new2(
                            Between6 {
                                i_T_j: to_se3(&a_T_b),
                            },
                            X(na),
                            X(nb),
                        )
                        .noise(GaussianNoise::<6>::from_split_sigma(rad, m))
                        .build(),
                    ),
                    GraphDof::Four => graph.add_factor(
                        FactorBuilder::<4>::new2(
                            Relative4::new(vio(a), vio(b), &a_T_b),
                            P(na),
                            P(nb),
                        )
                        .noise(GaussianNoise::<4>::from_diag_sigmas(m, m, m, rad))
                        .build(),
                    ),
                }
            }
        }
        for (i, l) in self.loops.iter().enumerate() {
            let (kq, km) = (self.node_at(seqs, l.query), self.node_at(seqs, l.matched));
            let (Some(&nq), Some(&nm)) = (node_of.get(&kq), node_of.get(&km)) else {
                continue;
            };
            if nq == nm {
                continue;
            }
            // The loop moved onto the nodes: Z' = T_nq←q · Z · T_nm←m⁻¹ from the VIO, and the
            // odometry noise of those few steps added to the loop's.
            let nq_T_q = vio(kq).inverse() * vio(l.query);
            let nm_T_m = vio(km).inverse() * vio(l.matched);
            let z = nq_T_q * l.query_T_matched * nm_T_m.inverse();
            let steps = |a: usize, b: usize| {
                f64::from(self.keyframes[a].seq.abs_diff(self.keyframes[b].seq))
            };
            let (rq, mq) = self.odometry_sigmas(kq, l.query, steps(kq, l.query));
            let (rm, mm) = self.odometry_sigmas(km, l.matched, steps(km, l.matched));
            let sigma_rad = loop_rad.hypot(rq).hypot(rm);
            let sigma_m = p.loop_sigma_m.hypot(mq).hypot(mm);
            let s = S(i as u32);
            values.insert(s, VectorVar1::new(l.switch));
            let xi = p.switch_prior_sigma;
            match p.dof {
                GraphDof::Six => graph.add_factor(
                    FactorBuilder::<7>::new3(
                        SwitchedBetween6 {
                            query_T_matched: to_se3(&z),
                        },
                        X(nq),
                        X(nm),
                        s,
                    )
                    .noise(GaussianNoise::<7>::from_vec_sigma(
                        Vector::<7>::from_column_slice(&[
                            sigma_rad, sigma_rad, sigma_rad, sigma_m, sigma_m, sigma_m, xi,
                        ])
                        .as_view(),
                    ))
                    .build(),
                ),
                GraphDof::Four => graph.add_factor(
                    FactorBuilder::<5>::new3(
                        SwitchedRelative4(Relative4::new(vio(kq), vio(km), &z)),
                        P(nq),
                        P(nm),
                        s,
                    )
                    .noise(GaussianNoise::<5>::from_diag_sigmas(
                        sigma_m, sigma_m, sigma_m, sigma_rad, xi,
                    ))
                    .build(),
                ),
            }
        }
        (graph, values)
    }
}

/// Runs at most `max_iterations` Levenberg–Marquardt steps; returns the values, the steps
/// taken and the error before and after. A step LM cannot make (the damping ran out) ends the
/// iterations with the values reached so far.
fn optimise(
    graph: Graph,
    mut values: Values,
    max_iterations: usize,
    stop_rel_decrease: f64,
) -> Result<(Values, usize, f64, f64), PoseGraphError> {
    let mut opt: LevenMarquardt = LevenMarquardt::new_default(graph);
    opt.init(&values);
    let before = opt.error(&values);
    let mut error = before;
    let mut iterations = 0;
    for i in 1..=max_iterations {
        match opt.step(values.clone(), i) {
            Ok((next, _)) => {
                let e = opt.error(&next);
                values = next;
                iterations = i;
                let decrease = (error - e) / error.max(f64::MIN_POSITIVE);
                tracing::trace!(iteration = i, error = e, decrease, "pose graph step");
                error = e;
                if decrease.abs() < stop_rel_decrease {
                    break;
                }
            }
            Err(OptError::FailedToStep) => break,
            Err(other) => return Err(PoseGraphError::Solver(format!("{other:?}"))),
        }
    }
    if !error.is_finite() {
        return Err(PoseGraphError::Solver(format!(
            "the graph error became {error}"
        )));
    }
    Ok((values, iterations, before, error))
}

/// Inputs of the solver thread, applied in the order sent.
#[derive(Clone, Debug)]
pub enum GraphInput {
    /// From [`crate::worlds::KidnapDetector`]: start a new world.
    NewWorld {
        t_ns: i64,
        cause: NewWorldCause,
    },
    Keyframe(Keyframe),
    Loop(LoopMeasurement),
}

/// The pose graph in its own thread: inputs go in over a channel, and after each batch that
/// changed the graph the newest corrections are published on a watch channel.
pub struct GraphSolver {
    input: Option<mpsc::Sender<Vec<GraphInput>>>,
    corrections: watch::Receiver<Arc<Corrections>>,
    events: mpsc::Receiver<Event>,
    thread: Option<JoinHandle<PoseGraph>>,
}

impl GraphSolver {
    pub fn spawn(params: PoseGraphParams) -> Result<Self, PoseGraphError> {
        let (input, rx) = mpsc::channel::<Vec<GraphInput>>();
        let (events_tx, events) = mpsc::channel();
        let (publish, corrections) = watch::channel(Arc::new(Corrections::default()));
        let thread = std::thread::Builder::new()
            .name("pose-graph".to_string())
            .spawn(move || solver_loop(PoseGraph::new(params), rx, publish, events_tx))
            .map_err(|e| PoseGraphError::Solver(format!("cannot start the solver thread: {e}")))?;
        Ok(Self {
            input: Some(input),
            corrections,
            events,
            thread: Some(thread),
        })
    }

    /// Queues an input; fails only when the solver thread has ended.
    pub fn send(&self, input: GraphInput) -> Result<(), PoseGraphError> {
        self.send_batch(vec![input])
    }

    /// Queues inputs that are applied together before the next solve (so the solves, and
    /// hence the corrections, do not depend on how the solver thread was scheduled).
    pub fn send_batch(&self, inputs: Vec<GraphInput>) -> Result<(), PoseGraphError> {
        self.input
            .as_ref()
            .and_then(|tx| tx.send(inputs).ok())
            .ok_or_else(|| PoseGraphError::Solver("the solver thread has ended".to_string()))
    }

    /// A receiver of the newest corrections; `borrow()` never waits on a solve.
    pub fn corrections(&self) -> watch::Receiver<Arc<Corrections>> {
        self.corrections.clone()
    }

    /// Events produced since the last call.
    pub fn drain_events(&self) -> Vec<Event> {
        self.events.try_iter().collect()
    }

    /// Applies every queued input, stops the thread and hands back the graph (for the final
    /// trajectory) with the events not drained yet.
    pub fn finish(mut self) -> Result<(PoseGraph, Vec<Event>), PoseGraphError> {
        self.input.take();
        let thread = self.thread.take();
        let graph = thread
            .ok_or_else(|| PoseGraphError::Solver("the solver thread was already joined".into()))?
            .join()
            .map_err(|_| PoseGraphError::Solver("the solver thread panicked".to_string()))?;
        Ok((graph, self.drain_events()))
    }
}

impl Drop for GraphSolver {
    fn drop(&mut self) {
        self.input.take();
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            tracing::error!("pose graph thread panicked");
        }
    }
}

fn solver_loop(
    mut graph: PoseGraph,
    rx: mpsc::Receiver<Vec<GraphInput>>,
    publish: watch::Sender<Arc<Corrections>>,
    events: mpsc::Sender<Event>,
) -> PoseGraph {
    let emit = |list: Vec<Event>| {
        for e in list {
            let _ = events.send(e);
        }
    };
    let mut inputs: u64 = 0;
    let mut last = Arc::new(graph.corrections());
    while let Ok(first) = rx.recv() {
        for input in std::iter::once(first).chain(rx.try_iter()).flatten() {
            inputs += 1;
            let outcome = match input {
                GraphInput::NewWorld { t_ns, cause } => Ok(graph.start_world(t_ns, cause)),
                GraphInput::Keyframe(kf) => graph.add_keyframe(kf),
                GraphInput::Loop(l) => graph.add_loop(&l),
            };
            match outcome {
                Ok(list) => emit(list),
                Err(e) => {
                    tracing::warn!(error = %e, "pose graph input rejected");
                    emit(vec![Event::InputRejected {
                        reason: e.to_string(),
                    }]);
                }
            }
        }
        if !graph.dirty() {
            last = Arc::new(Corrections {
                inputs,
                ..(*last).clone()
            });
            publish.send_replace(last.clone());
            continue;
        }
        match graph.solve() {
            Ok(report) => {
                tracing::debug!(
                    nodes = report.nodes,
                    iterations = report.iterations,
                    error = report.error_after,
                    "pose graph solved"
                );
                emit(report.events);
            }
            Err(e) => {
                tracing::error!(error = %e, "pose graph update failed; keeping the last corrections")
            }
        }
        last = Arc::new(Corrections {
            inputs,
            ..graph.corrections()
        });
        publish.send_replace(last.clone());
    }
    graph
}

/// A VIO pose mapped into its set's reference frame.
#[derive(Clone, Debug, PartialEq)]
pub struct CorrectedPose {
    pub reference: WorldId,
    /// `T_ref←body = T_ref←world · T_world←body`.
    pub ref_T_body: Isometry3<f64>,
    /// The output frame changed (another world or reference) or the correction moved the pose
    /// by more than `pose_graph.reset_jump_m` / `reset_jump_deg`: the MAVLink stage steps
    /// `reset_counter`.
    pub reset: bool,
}

/// What the output stage does with a corrected pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputDecision {
    Send,
    /// Send with the worst quality (`ODOMETRY.quality` 0 / large covariance) and let the
    /// autopilot weigh it down.
    SendDegraded,
    Withhold,
}

/// The kidnap policy (`mavlink.kidnap_output`) while the VIO has lost track. A world that is
/// not merged yet is still sent: the VIO re-initialised into it, the MAVLink stage stepped
/// `reset_counter` for it, and both autopilots re-anchor their vision fusion on that step.
/// While the features are collapsed, `stop` sends nothing: both EKFs then time the vision
/// source out, and without another position source PX4 (EKF2) and ArduPilot (EKF3) lose their
/// position estimate and run their failsafe (ArduPilot's `FS_EKF_ACTION`, PX4's position-loss
/// failsafe), the safe outcome for a vehicle that does not know where it is; `dead_reckon`
/// keeps sending the VIO's pose, degraded, for setups that would rather drift than fail safe.
pub fn output_decision(
    state: crate::worlds::TrackingState,
    policy: crate::params::KidnapOutput,
) -> OutputDecision {
    use crate::params::KidnapOutput;
    use crate::worlds::TrackingState;
    match (state, policy) {
        (TrackingState::Tracking, _) => OutputDecision::Send,
        (TrackingState::Kidnapped, KidnapOutput::Stop) => OutputDecision::Withhold,
        (TrackingState::Kidnapped, KidnapOutput::DeadReckon) => OutputDecision::SendDegraded,
    }
}

/// Applies the newest correction to VIO samples and tells the output stage when it jumped.
#[derive(Clone, Debug)]
pub struct PoseCorrector {
    reset_jump_m: f64,
    reset_jump_deg: f64,
    last: Option<(WorldId, WorldId, Isometry3<f64>)>,
}

impl PoseCorrector {
    pub fn new(params: &PoseGraphParams) -> Self {
        Self {
            reset_jump_m: params.reset_jump_m,
            reset_jump_deg: params.reset_jump_deg,
            last: None,
        }
    }

    /// Corrects a VIO sample of `world`. A world the corrections do not cover yet (created
    /// after the last update) is not tied to any other: it is its own reference, uncorrected,
    /// exactly what the solver publishes for it later, so its arrival there is no jump.
    pub fn correct(
        &mut self,
        corrections: &Corrections,
        world: WorldId,
        world_T_body: &Isometry3<f64>,
    ) -> CorrectedPose {
        let own = WorldCorrection {
            world,
            reference: world,
            ref_T_world: Isometry3::identity(),
        };
        let c = corrections.get(world).unwrap_or(&own);
        let ref_T_body = c.ref_T_world * world_T_body;
        let reset = match &self.last {
            None => false,
            Some((w, r, _)) if *w != world || *r != c.reference => true,
            Some((_, _, old)) => {
                let before = old * world_T_body;
                let moved_m = (ref_T_body.translation.vector - before.translation.vector).norm();
                let turned_deg = ref_T_body.rotation.angle_to(&before.rotation).to_degrees();
                moved_m > self.reset_jump_m || turned_deg > self.reset_jump_deg
            }
        };
        self.last = Some((world, c.reference, c.ref_T_world));
        CorrectedPose {
            reference: c.reference,
            ref_T_body,
            reset,
        }
    }
}

/// Settings of `relocd bench graph`.
#[derive(Clone, Debug)]
pub struct GraphBenchConfig {
    pub worlds: usize,
    pub keyframes: usize,
    /// Loops in the graph before the timed updates (one per world links it to an older world).
    pub initial_loops: usize,
    /// Timed updates: each adds one loop from the newest world and re-solves.
    pub updates: usize,
    pub seed: u64,
}

/// Figures of `relocd bench graph`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct GraphBenchReport {
    pub dof: &'static str,
    pub worlds: usize,
    pub keyframes: usize,
    pub loops: usize,
    /// Nodes and factors of the reduced graph at the last update.
    pub graph_nodes: usize,
    pub graph_factors: usize,
    pub updates: usize,
    pub ms_first_solve: f64,
    pub ms_per_update_median: f64,
    pub ms_per_update_p90: f64,
    pub ms_per_update_max: f64,
    pub iterations_median: usize,
    pub worlds_in_reference_set: usize,
}

/// Ground truth of the benchmark: a smooth closed curve over a 20 m × 16 m area.
fn bench_truth(i: usize) -> Isometry3<f64> {
    let s = i as f64;
    let p = Vector3::new(
        10.0 * (0.0031 * s).sin(),
        8.0 * (0.0047 * s + 1.0).sin(),
        1.5 + 0.5 * (0.011 * s).sin(),
    );
    let v = Vector3::new(
        0.031 * (0.0031 * s).cos(),
        0.0376 * (0.0047 * s + 1.0).cos(),
        0.0,
    );
    Isometry3::from_parts(Translation3::from(p), rot_z(v.y.atan2(v.x)))
}

/// Times graph updates on a scripted multi-world run: `worlds` VIO frames with seeded drift,
/// loops with the true relative pose plus noise, the graph solved once, then `updates` times
/// "add a loop, solve" timed on their own.
pub fn bench_graph(
    params: PoseGraphParams,
    cfg: &GraphBenchConfig,
) -> Result<GraphBenchReport, PoseGraphError> {
    use crate::trajectory::SimRng;
    let mut rng = SimRng::new(cfg.seed);
    let worlds = cfg.worlds.max(1);
    let per_world = (cfg.keyframes / worlds).max(2);
    let dof = params.dof;
    let mut graph = PoseGraph::new(params);
    let mut truth: Vec<Isometry3<f64>> = Vec::with_capacity(per_world * worlds);
    for w in 0..worlds {
        let offset = Isometry3::from_parts(
            Translation3::new(5.0 * rng.normal(), 5.0 * rng.normal(), 0.0),
            rot_z(std::f64::consts::PI * (2.0 * rng.uniform() - 1.0)),
        );
        let start = w * per_world;
        let mut drifted = bench_truth(start);
        let mut yaw = 0.0;
        for i in start..start + per_world {
            let gt = bench_truth(i);
            if i > start {
                yaw += 0.0002 + 0.0005 * rng.normal();
                let step = gt.translation.vector - truth[i - 1].translation.vector;
                let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.003;
                drifted = Isometry3::from_parts(
                    Translation3::from(drifted.translation.vector + rot_z(yaw) * step + noise),
                    rot_z(yaw) * gt.rotation,
                );
            }
            truth.push(gt);
            if i == start && w > 0 {
                graph.start_world(
                    i as i64 * 200_000_000,
                    NewWorldCause::SessionChange {
                        from: w as u64,
                        to: w as u64 + 1,
                    },
                );
            }
            graph.add_keyframe(Keyframe {
                id: i as u64,
                t_ns: i as i64 * 200_000_000,
                vio_session: w as u64 + 1,
                world_T_body: offset * drifted,
            })?;
        }
    }
    let min_gap = graph.params.min_loop_gap as usize;
    let add = |graph: &mut PoseGraph, rng: &mut SimRng, q: usize, m: usize| {
        let noise = Isometry3::new(
            Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01,
            Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.003,
        );
        let l = LoopMeasurement {
            query: q as u64,
            matched: m as u64,
            query_T_matched: noise * truth[q].inverse() * truth[m],
            inliers: 100,
        };
        // Random pairs may repeat or fall too close; those are skipped like any rejected loop.
        graph.add_loop(&l).is_ok()
    };
    let mut loops = 0;
    let mut attempts = 0;
    for w in 1..worlds {
        let other = rng.below(w);
        let q = w * per_world + rng.below(per_world);
        let m = other * per_world + rng.below(per_world);
        loops += usize::from(add(&mut graph, &mut rng, q, m));
    }
    while loops < cfg.initial_loops && attempts < 100 * cfg.initial_loops {
        attempts += 1;
        let w = rng.below(worlds);
        let q = w * per_world + rng.below(per_world);
        let m = w * per_world + rng.below(per_world);
        if q.abs_diff(m) >= min_gap {
            loops += usize::from(add(&mut graph, &mut rng, q.max(m), q.min(m)));
        }
    }
    let t0 = std::time::Instant::now();
    graph.solve()?;
    let ms_first_solve = t0.elapsed().as_secs_f64() * 1e3;
    let newest = (worlds - 1) * per_world;
    let mut times = Vec::with_capacity(cfg.updates);
    let mut iterations = Vec::with_capacity(cfg.updates);
    let mut last = SolveReport::default();
    attempts = 0;
    while times.len() < cfg.updates && attempts < 100 * cfg.updates {
        attempts += 1;
        let q = newest + rng.below(per_world);
        let m = rng.below(truth.len());
        let t = std::time::Instant::now();
        if !add(&mut graph, &mut rng, q, m) {
            continue;
        }
        last = graph.solve()?;
        let _published = Arc::new(graph.corrections());
        times.push(t.elapsed().as_secs_f64() * 1e3);
        iterations.push(last.iterations);
    }
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    iterations.sort_unstable();
    let pick = |q: f64| {
        sorted
            .get(((sorted.len() as f64 - 1.0) * q).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    let in_reference = (0..worlds as u32)
        .filter(|&w| graph.reference_of(WorldId(w)) == Ok(WorldId(0)))
        .count();
    Ok(GraphBenchReport {
        dof: dof.word(),
        worlds,
        keyframes: graph.keyframe_count(),
        loops: graph.loop_count(),
        graph_nodes: last.nodes,
        graph_factors: last.factors,
        updates: times.len(),
        ms_first_solve,
        ms_per_update_median: pick(0.5),
        ms_per_update_p90: pick(0.9),
        ms_per_update_max: sorted.last().copied().unwrap_or(f64::NAN),
        iterations_median: iterations.get(iterations.len() / 2).copied().unwrap_or(0),
        worlds_in_reference_set: in_reference,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use factrs::residuals::BetweenResidual;

    #[test]
    fn analytic_between_jacobian_matches_autodiff() {
        let ti = Isometry3::new(Vector3::new(1.0, 2.0, 0.5), Vector3::new(0.2, -0.1, 0.7));
        let z = Isometry3::new(Vector3::new(0.3, -0.4, 0.1), Vector3::new(0.05, 0.1, -0.2));
        // T_j close to T_i · Z: a small residual, where J_r⁻¹ ≈ I + ½ ad(r) is accurate.
        let tj =
            ti * z * Isometry3::new(Vector3::new(0.01, 0.0, -0.02), Vector3::new(0.0, 0.01, 0.0));
        let mut values = Values::new();
        values.insert(X(0), to_se3(&ti));
        values.insert(X(1), to_se3(&tj));
        let keys = [Key::from(X(0)), Key::from(X(1))];
        let ours = Between6 { i_T_j: to_se3(&z) }.residual2_jacobian(&values, &keys);
        let auto = BetweenResidual::new(to_se3(&z)).residual2_jacobian(&values, &keys);
        assert!((ours.value - auto.value).norm() < 1e-12);
        let err = (ours.diff - auto.diff).abs().max();
        assert!(err < 1e-3, "Jacobians differ by {err}");

        values.insert(S(0), VectorVar1::new(0.7));
        let keys = [Key::from(X(0)), Key::from(X(1)), Key::from(S(0))];
        let res = SwitchedBetween6 {
            query_T_matched: to_se3(&z),
        };
        let ours = res.residual3_jacobian(&values, &keys);
        let (Some(q), Some(m), Some(sw)) = (values.get(X(0)), values.get(X(1)), values.get(S(0)))
        else {
            panic!("values missing");
        };
        let auto = <ForwardProp<Const<13>> as factrs::linalg::Diff>::jacobian_3(
            |a, b, c| res.residual3(a, b, c),
            q,
            m,
            sw,
        );
        assert!((ours.value - auto.value).norm() < 1e-12);
        let err = (ours.diff - auto.diff).abs().max();
        assert!(err < 1e-3, "switched Jacobians differ by {err}");
    }
}
