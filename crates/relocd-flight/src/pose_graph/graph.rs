//! [`PoseGraph`]: keyframes, worlds and loops, reduced to the nodes that matter, solved by
//! Levenberg–Marquardt from the previous solution.

use std::collections::{HashMap, HashSet};

use factrs::{
    containers::{FactorBuilder, Graph, Values},
    linalg::Vector,
    noise::GaussianNoise,
    optimizers::{LevenMarquardt, OptError, Optimizer},
    residuals::PriorResidual,
    variables::{VectorVar1, VectorVar4},
};
use nalgebra::{Isometry3, Point3, Translation3};

use super::factors::*;
use super::worlds::{NewWorldCause, WorldId, WorldPoses, Worlds};
use super::*;
use relocd_core::params::{GraphDof, PoseGraphParams};
use relocd_core::trajectory::is_finite_pose;
use relocd_core::util::pose::yaw_rotation;
use relocd_core::util::stats::PointSpread;

#[derive(Clone, Debug)]
struct KeyframeRecord {
    id: KeyframeId,
    t_ns: i64,
    world: WorldId,
    /// Position in the world's keyframe sequence.
    seq: u32,
    /// VIO path length from the world's first keyframe (m).
    path_m: f64,
    world_from_body: Isometry3<f64>,
}

/// A verified loop between two worlds not yet joined, waiting for a second opinion.
#[derive(Clone, Debug)]
struct HeldLoop {
    query: usize,
    matched: usize,
    /// `T_wq←wm` of the loop: the matched keyframe's world in the query keyframe's world.
    wq_from_wm: Isometry3<f64>,
    query_from_matched: Isometry3<f64>,
    /// The loop's inlier points in the query keyframe's world (m).
    support_wq: PointSpread,
}

/// Held loops kept at most; the oldest goes first (a world that never merges must not grow
/// the list without bound).
const MAX_HELD_LOOPS: usize = 64;

#[derive(Clone, Debug)]
struct LoopRecord {
    query: usize,
    matched: usize,
    query_from_matched: Isometry3<f64>,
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
    /// Loops between worlds of different sets, held until `merge_min_loops` of them agree.
    held: Vec<HeldLoop>,
    /// Optimised `ref_from_body` of the last solve's nodes, by keyframe index.
    solved: HashMap<usize, Isometry3<f64>>,
    /// Nodes of the last solve per world, as (seq, keyframe index), sorted.
    solved_nodes: Vec<Vec<(u32, usize)>>,
    /// Reference world each world's solved values are expressed in.
    solved_reference: Vec<Option<WorldId>>,
    version: u64,
    dirty: bool,
    /// With a fleet: this vehicle's id and how peers' frames rank.
    fleet: Option<FleetAnchors>,
    /// The peer frame each fleet world holds, once named.
    peer_frames: HashMap<WorldId, relocd_core::fleet::WorldIdentity>,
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
            held: Vec::new(),
            solved: HashMap::new(),
            solved_nodes: Vec::new(),
            solved_reference: Vec::new(),
            version: 0,
            dirty: false,
            fleet: None,
            peer_frames: HashMap::new(),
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
    /// Keyframes taken while [`crate::daemon::kidnap::TrackingState::Kidnapped`] should not be added:
    /// the VIO pose is not trustworthy until its features recover.
    pub fn start_world(&mut self, t_ns: i64, cause: NewWorldCause) -> Vec<Event> {
        let mut events = Vec::new();
        if matches!(cause, NewWorldCause::FeatureCollapse { .. }) {
            events.push(Event::KidnapDetected { t_ns });
        }
        let world = self.worlds.create(t_ns, cause);
        if let Err(e) = self.set_own_key(world) {
            tracing::error!(%world, error = %e, "world without its fleet anchor key");
        }
        self.world_session.push(None);
        self.world_keyframes.push(Vec::new());
        self.solved_nodes.push(Vec::new());
        self.solved_reference.push(None);
        self.dirty = true;
        tracing::info!(%world, ?cause, "world created");
        events.push(Event::WorldCreated { world, t_ns, cause });
        events
    }

    /// Loads a map saved by earlier flights, before anything else: `worlds` worlds are created
    /// (the live flight's worlds are numbered after them), and `keyframes`, whose poses are
    /// already in the map frame, all go into world 0, the map's reference. Their times come
    /// from several flights' clocks, so they need not increase. With a fleet, `fleet.frames`
    /// empty worlds follow for the peers' frames, and every world gets its fleet anchor key.
    pub fn load_prior(
        &mut self,
        worlds: u32,
        keyframes: Vec<Keyframe>,
        fleet: Option<FleetAnchors>,
    ) -> Result<Vec<Event>, PoseGraphError> {
        if !self.worlds.is_empty() {
            return Err(PoseGraphError::PriorAfterStart);
        }
        if worlds == 0 && !keyframes.is_empty() {
            return Err(PoseGraphError::PriorWithoutWorld);
        }
        let mut events = Vec::new();
        for w in 0..worlds {
            let t_ns = if w == 0 {
                keyframes.first().map_or(0, |k| k.t_ns)
            } else {
                0
            };
            events.extend(self.start_world(t_ns, NewWorldCause::PriorMap));
        }
        for _ in 0..fleet.map_or(0, |f| f.frames) {
            events.extend(self.start_world(0, NewWorldCause::FleetFrame));
        }
        self.fleet = fleet;
        for w in 0..self.worlds.len() as u32 {
            self.set_own_key(WorldId(w))?;
        }
        for kf in keyframes {
            self.check_new(&kf)?;
            self.world_session[0] = Some(kf.vio_session);
            self.append(WorldId(0), kf);
        }
        Ok(events)
    }

    /// A world of this vehicle ranks by its number after the vehicle's id (docs/fleet.md).
    fn set_own_key(&mut self, w: WorldId) -> Result<(), PoseGraphError> {
        if let Some(f) = self.fleet
            && self.worlds.cause(w) != Some(NewWorldCause::FleetFrame)
        {
            self.worlds.set_anchor_key(
                w,
                f.key(relocd_core::fleet::WorldIdentity {
                    vehicle: f.vehicle,
                    world: w.0,
                }),
            )?;
        }
        Ok(())
    }

    /// Adds a fleet peer's keyframe to `world`, a place made for peers' frames; its pose is in
    /// `frame`, which names the world (and its anchor key) at its first keyframe. A frame's
    /// keyframes are one rigid set: consecutive ones are tied as odometry is.
    pub fn add_peer_keyframe(
        &mut self,
        world: WorldId,
        frame: relocd_core::fleet::WorldIdentity,
        kf: Keyframe,
    ) -> Result<Vec<Event>, PoseGraphError> {
        let (Some(f), Some(NewWorldCause::FleetFrame)) = (self.fleet, self.worlds.cause(world))
        else {
            return Err(PoseGraphError::NotAFleetFrame { world });
        };
        self.check_new(&kf)?;
        let wi = world.0 as usize;
        match self.peer_frames.get(&world) {
            Some(named) if *named != frame => {
                return Err(PoseGraphError::FleetFrameTaken {
                    world,
                    frame,
                    named: *named,
                });
            }
            Some(_) => {}
            None => {
                self.worlds.set_anchor_key(world, f.peer_key(frame))?;
                self.peer_frames.insert(world, frame);
            }
        }
        self.world_session[wi] = Some(kf.vio_session);
        self.append(world, kf);
        Ok(Vec::new())
    }

    /// A keyframe the graph can take: a finite pose and an id not seen yet.
    fn check_new(&self, kf: &Keyframe) -> Result<(), PoseGraphError> {
        if !is_finite_pose(&kf.world_from_body) {
            return Err(PoseGraphError::NonFiniteKeyframe { id: kf.id });
        }
        if self.index.contains_key(&kf.id) {
            return Err(PoseGraphError::DuplicateKeyframe { id: kf.id });
        }
        Ok(())
    }

    /// Appends a checked keyframe to `world`, with the path length the world has flown.
    fn append(&mut self, world: WorldId, kf: Keyframe) {
        let wi = world.0 as usize;
        let path_m = self.world_keyframes[wi].last().map_or(0.0, |&last| {
            let prev = &self.keyframes[last];
            prev.path_m
                + (kf.world_from_body.translation.vector - prev.world_from_body.translation.vector)
                    .norm()
        });
        let idx = self.keyframes.len();
        self.keyframes.push(KeyframeRecord {
            id: kf.id,
            t_ns: kf.t_ns,
            world,
            seq: self.world_keyframes[wi].len() as u32,
            path_m,
            world_from_body: kf.world_from_body,
        });
        self.world_keyframes[wi].push(idx);
        self.index.insert(kf.id, idx);
    }

    /// Adds a keyframe to the current world; a first keyframe or a new VIO session starts a
    /// world first.
    pub fn add_keyframe(&mut self, kf: Keyframe) -> Result<Vec<Event>, PoseGraphError> {
        self.check_new(&kf)?;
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
        self.append(world, kf);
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
        if !is_finite_pose(&l.query_from_matched) {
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
        let (qw, mw) = (q.world, m.world);
        let wq_from_wm = q.world_from_body * l.query_from_matched * m.world_from_body.inverse();
        self.loop_pairs.insert(pair);
        let mut events = Vec::new();
        if qw != mw && !self.worlds.same_set(qw, mw)? {
            let held = HeldLoop {
                query: qi,
                matched: mi,
                wq_from_wm,
                query_from_matched: l.query_from_matched,
                support_wq: l.support.transformed(&q.world_from_body),
            };
            let agreeing = self.agreeing_held(&held)?;
            let support_m = self.joint_support(&held, &agreeing)?.main_axis_std();
            if agreeing.len() + 1 < self.params.merge_min_loops as usize
                || support_m < self.params.merge_min_support_m
            {
                tracing::info!(
                    query,
                    matched,
                    agreeing = agreeing.len(),
                    support_m,
                    "loop between unjoined worlds held until enough others agree"
                );
                events.push(Event::LoopHeld {
                    query,
                    matched,
                    agreeing: agreeing.len() as u32,
                    support_m,
                });
                if self.held.len() == MAX_HELD_LOOPS {
                    self.held.remove(0);
                }
                self.held.push(held);
                return Ok(events);
            }
            for merge in self.worlds.link(qw, mw, wq_from_wm, (query, matched))? {
                tracing::info!(world = %merge.world, reference = %merge.reference,
                    link = ?merge.link, query, matched, "worlds merged");
                events.push(Event::WorldsMerged(merge));
            }
            self.release_held(&agreeing)?;
        } else if qw != mw {
            self.worlds.link(qw, mw, wq_from_wm, (query, matched))?;
        }
        self.push_loop(qi, mi, l.query_from_matched);
        Ok(events)
    }

    fn push_loop(&mut self, query: usize, matched: usize, query_from_matched: Isometry3<f64>) {
        self.loops.push(LoopRecord {
            query,
            matched,
            query_from_matched,
            switch: 1.0,
            off: false,
        });
        self.dirty = true;
    }

    /// `T_refq←refm` of a loop between worlds: its world-to-world transform between the
    /// reference worlds of the two sets (breadth-first poses), oriented from the set of
    /// `towards_set` (a world) to the other set.
    fn set_transform(
        &mut self,
        h: &HeldLoop,
        towards_set: WorldId,
    ) -> Result<Isometry3<f64>, PoseGraphError> {
        let (qw, mw) = (
            self.keyframes[h.query].world,
            self.keyframes[h.matched].world,
        );
        let (_, ref_from_q) = self.world_pose_bfs(qw)?;
        let (_, ref_from_m) = self.world_pose_bfs(mw)?;
        let t = ref_from_q * h.wq_from_wm * ref_from_m.inverse();
        Ok(if self.worlds.same_set(qw, towards_set)? {
            t
        } else {
            t.inverse()
        })
    }

    /// The held loops that join the same two sets as `new`, come from other query keyframes
    /// (other images of the new world: a revisit often finds one old keyframe again and again),
    /// and agree with its transform within `merge_agree_m` / `merge_agree_deg` at the new loop's
    /// matched keyframe; at most one per query keyframe.
    fn agreeing_held(&mut self, new: &HeldLoop) -> Result<Vec<usize>, PoseGraphError> {
        let (qw, mw) = (
            self.keyframes[new.query].world,
            self.keyframes[new.matched].world,
        );
        let t_new = self.set_transform(new, qw)?;
        let (_, ref_from_m) = self.world_pose_bfs(mw)?;
        let at = Point3::from(
            (ref_from_m * self.keyframes[new.matched].world_from_body)
                .translation
                .vector,
        );
        let (max_m, max_rad) = (
            self.params.merge_agree_m,
            self.params.merge_agree_deg.to_radians(),
        );
        let mut used_q = HashSet::from([new.query]);
        let mut out = Vec::new();
        for i in 0..self.held.len() {
            let h = self.held[i].clone();
            let (hq, hm) = (
                self.keyframes[h.query].world,
                self.keyframes[h.matched].world,
            );
            let joins_same = (self.worlds.same_set(hq, qw)? && self.worlds.same_set(hm, mw)?)
                || (self.worlds.same_set(hq, mw)? && self.worlds.same_set(hm, qw)?);
            if !joins_same || used_q.contains(&h.query) {
                continue;
            }
            let t_held = self.set_transform(&h, qw)?;
            let apart_m = (t_new * at - t_held * at).norm();
            let apart_rad = t_new.rotation.angle_to(&t_held.rotation);
            if apart_m <= max_m && apart_rad <= max_rad {
                used_q.insert(h.query);
                out.push(i);
            }
        }
        Ok(out)
    }

    /// The inlier points of `new` and of the held loops `agreeing` with it, together, in the
    /// reference frame of `new`'s query set. Loops that agree because they rest on the same
    /// small object (consecutive views of one poster) reach no further together than one of
    /// them; loops from different parts of the place do.
    fn joint_support(
        &mut self,
        new: &HeldLoop,
        agreeing: &[usize],
    ) -> Result<PointSpread, PoseGraphError> {
        let qw = self.keyframes[new.query].world;
        let (_, ref_from_qw) = self.world_pose_bfs(qw)?;
        let mut joint = new.support_wq.transformed(&ref_from_qw);
        for &i in agreeing {
            let h = self.held[i].clone();
            let hw = self.keyframes[h.query].world;
            let (_, ref_from_hw) = self.world_pose_bfs(hw)?;
            let mut to_ref = ref_from_hw;
            if !self.worlds.same_set(hw, qw)? {
                // Its query lies in the other set: through its own world-to-world transform.
                to_ref = self.set_transform(&h, qw)? * to_ref;
            }
            joint = joint.joined(&h.support_wq.transformed(&to_ref));
        }
        Ok(joint)
    }

    /// After a join: the held loops that agreed become loops of the graph; the others held
    /// between sets now joined are dropped (they contradict the join).
    fn release_held(&mut self, agreeing: &[usize]) -> Result<(), PoseGraphError> {
        let held = std::mem::take(&mut self.held);
        for (i, h) in held.into_iter().enumerate() {
            let (hq, hm) = (
                self.keyframes[h.query].world,
                self.keyframes[h.matched].world,
            );
            if agreeing.contains(&i) {
                let via = (self.keyframes[h.query].id, self.keyframes[h.matched].id);
                self.worlds.link(hq, hm, h.wq_from_wm, via)?;
                self.push_loop(h.query, h.matched, h.query_from_matched);
            } else if self.worlds.same_set(hq, hm)? {
                tracing::info!(
                    query = self.keyframes[h.query].id,
                    matched = self.keyframes[h.matched].id,
                    "held loop dropped: it disagrees with the join"
                );
            } else {
                self.held.push(h);
            }
        }
        Ok(())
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
            Some(self.solved.get(&k)? * self.keyframes[k].world_from_body.inverse())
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

    /// Every keyframe's corrected pose `ref_from_body` with its world and reference, in the order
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
                ref_from_body: corr * k.world_from_body,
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
                    (Some(reference), Some(ref_from_world)) => WorldCorrection {
                        world,
                        reference,
                        ref_from_world,
                    },
                    _ => WorldCorrection {
                        world,
                        reference: world,
                        ref_from_world: Isometry3::identity(),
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
                let vio = self.keyframes[k].world_from_body;
                let pose = match shift {
                    Some(ref_from_old) => match self.solved.get(&k) {
                        Some(p) => ref_from_old * p,
                        None => match self.correction_at(w, s) {
                            Some(c) => ref_from_old * c * vio,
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
        .map_err(|_| PoseGraphError::SolverGone("panicked in the factor-graph solver"))??;
        let (values, iterations, before, after) = outcome;
        report.iterations = iterations;
        report.error_before = before;
        report.error_after = after;
        // Read back the nodes and switches.
        self.solved.clear();
        for (n, &k) in nodes.iter().enumerate() {
            let vio = &self.keyframes[k].world_from_body;
            let pose = match self.params.dof {
                GraphDof::Six => values.get(X(n as u32)).map(from_se3),
                GraphDof::Four => values.get(P(n as u32)).map(|v: &VectorVar4| {
                    Isometry3::from_parts(
                        Translation3::new(v.0[0], v.0[1], v.0[2]),
                        yaw_rotation(v.0[3]) * vio.rotation,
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
        let vio = |k: usize| &self.keyframes[k].world_from_body;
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
                let a_from_b = vio(a).inverse() * vio(b);
                match p.dof {
                    GraphDof::Six => graph.add_factor(
                        FactorBuilder::<6>::new2(
                            Between6 {
                                i_from_j: to_se3(&a_from_b),
                            },
                            X(na),
                            X(nb),
                        )
                        .noise(GaussianNoise::<6>::from_split_sigma(rad, m))
                        .build(),
                    ),
                    GraphDof::Four => graph.add_factor(
                        FactorBuilder::<4>::new2(
                            Relative4::new(vio(a), vio(b), &a_from_b),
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
            let nq_from_q = vio(kq).inverse() * vio(l.query);
            let nm_from_m = vio(km).inverse() * vio(l.matched);
            let z = nq_from_q * l.query_from_matched * nm_from_m.inverse();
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
                            query_from_matched: to_se3(&z),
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
            Err(OptError::InvalidSystem) => {
                return Err(PoseGraphError::Optimiser("the linear system is invalid"));
            }
            Err(OptError::MaxIterations(_)) => {
                return Err(PoseGraphError::Optimiser("it ran out of iterations"));
            }
        }
    }
    if !error.is_finite() {
        return Err(PoseGraphError::NotFinite(error));
    }
    Ok((values, iterations, before, error))
}
