//! Worlds: the separate coordinate frames the VIO runs in between kidnaps.
//!
//! Each kidnap (tracked features collapsing for a while) or VIO re-initialisation (a new VIO
//! session id) starts a new world `w_k`; keyframes after it belong to `w_k`. Loops between
//! keyframes of two worlds give their relative pose `T_{k,k'} = T_{k,i} · T_{ij} · T_{k',j}⁻¹`
//! and join them in a disjoint set (union-find with path compression and union by rank). Worlds
//! that never saw each other get their relative pose by chaining direct links along a
//! breadth-first path of the world graph (Kuse & Shen, sec. "Kidnap recovery"), which is what
//! lets a chain `w2 → w1 → w0` resolve although `w2` never met `w0`. The oldest world of a set is
//! its reference: the output frame of every world in the set.

// Frames are spelled as in the maths: `a_T_b` is the pose of frame b in frame a.
#![allow(non_snake_case)]

use std::collections::{HashMap, VecDeque};
use std::fmt;

use nalgebra::Isometry3;

use crate::params::VioParams;

/// Index of a world; worlds are numbered in creation order from 0, so a smaller id is older.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct WorldId(pub u32);

impl fmt::Display for WorldId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "w{}", self.0)
    }
}

/// Why a new world was started.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NewWorldCause {
    /// The first world of the run.
    Start,
    /// Tracked features stayed below `vio.kidnap_min_feat` for `vio.kidnap_hold_s`.
    FeatureCollapse { features: u32, below_for_s: f64 },
    /// The VIO reported a different session id: it re-initialised in a new frame.
    SessionChange { from: u64, to: u64 },
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WorldsError {
    #[error("VIO sample time went backwards: {t_ns} ns after {last_ns} ns")]
    TimeBackwards { t_ns: i64, last_ns: i64 },
    #[error("unknown world {0}")]
    UnknownWorld(WorldId),
    #[error("world-to-world pose {a}→{b} is not finite")]
    NonFiniteLink { a: WorldId, b: WorldId },
}

/// Whether the VIO can currently be trusted, as the heartbeat reports it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrackingState {
    Tracking,
    /// Features collapsed; no pose from now on can be tied to any earlier frame until the
    /// features come back (in a new world).
    Kidnapped,
}

/// What a VIO sample changed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum KidnapSignal {
    /// Start a new world for the keyframes that follow.
    NewWorld { t_ns: i64, cause: NewWorldCause },
    /// Tracked features are back above the threshold after a collapse.
    Recovered { t_ns: i64 },
}

/// Watches the tracked-feature count and session id of the VIO samples.
#[derive(Clone, Debug)]
pub struct KidnapDetector {
    min_features: u32,
    hold_ns: i64,
    session: Option<u64>,
    low_since_ns: Option<i64>,
    last_t_ns: Option<i64>,
    state: TrackingState,
}

impl KidnapDetector {
    /// Thresholds from `vio.kidnap_min_feat` (features) and `vio.kidnap_hold_s` (s).
    pub fn new(params: &VioParams) -> Self {
        Self {
            min_features: params.kidnap_min_feat,
            hold_ns: (params.kidnap_hold_s * 1e9).round() as i64,
            session: None,
            low_since_ns: None,
            last_t_ns: None,
            state: TrackingState::Tracking,
        }
    }

    pub fn state(&self) -> TrackingState {
        self.state
    }

    /// Feeds one VIO sample (time in ns, VIO session id, tracked-feature count).
    pub fn update(
        &mut self,
        t_ns: i64,
        session: u64,
        features: u32,
    ) -> Result<Option<KidnapSignal>, WorldsError> {
        // A re-initialised VIO may restart its clock: time only has to increase within a session.
        if let Some(last_ns) = self.last_t_ns
            && t_ns < last_ns
            && self.session == Some(session)
        {
            return Err(WorldsError::TimeBackwards { t_ns, last_ns });
        }
        self.last_t_ns = Some(t_ns);
        let previous = self.session.replace(session);
        if let Some(from) = previous
            && from != session
        {
            // A re-initialised VIO runs in a fresh frame: a new world, tracking as its features
            // say (a re-initialisation while still blind stays kidnapped until they recover,
            // without starting yet another world).
            self.low_since_ns = None;
            self.state = if features >= self.min_features {
                TrackingState::Tracking
            } else {
                TrackingState::Kidnapped
            };
            return Ok(Some(KidnapSignal::NewWorld {
                t_ns,
                cause: NewWorldCause::SessionChange { from, to: session },
            }));
        }
        if features >= self.min_features {
            self.low_since_ns = None;
            if self.state == TrackingState::Kidnapped {
                self.state = TrackingState::Tracking;
                return Ok(Some(KidnapSignal::Recovered { t_ns }));
            }
            return Ok(None);
        }
        let since = *self.low_since_ns.get_or_insert(t_ns);
        if self.state == TrackingState::Tracking && t_ns - since >= self.hold_ns {
            self.state = TrackingState::Kidnapped;
            return Ok(Some(KidnapSignal::NewWorld {
                t_ns,
                cause: NewWorldCause::FeatureCollapse {
                    features,
                    below_for_s: (t_ns - since) as f64 * 1e-9,
                },
            }));
        }
        Ok(None)
    }
}

/// Disjoint sets over world ids: path compression and union by rank, and for every root the
/// oldest member, which is the set's reference world.
#[derive(Clone, Debug, Default)]
pub struct UnionFind {
    parent: Vec<u32>,
    rank: Vec<u8>,
    oldest: Vec<u32>,
}

impl UnionFind {
    /// Adds a singleton set and returns its element.
    pub fn push(&mut self) -> u32 {
        let id = self.parent.len() as u32;
        self.parent.push(id);
        self.rank.push(0);
        self.oldest.push(id);
        id
    }

    pub fn len(&self) -> usize {
        self.parent.len()
    }

    pub fn is_empty(&self) -> bool {
        self.parent.is_empty()
    }

    /// Root of `x`'s set, or `None` for an element never pushed.
    pub fn find(&mut self, x: u32) -> Option<u32> {
        if x as usize >= self.parent.len() {
            return None;
        }
        let mut root = x;
        while self.parent[root as usize] != root {
            root = self.parent[root as usize];
        }
        let mut node = x;
        while self.parent[node as usize] != root {
            let next = self.parent[node as usize];
            self.parent[node as usize] = root;
            node = next;
        }
        Some(root)
    }

    /// Joins the sets of `a` and `b`; returns false when they already were one set (or unknown).
    pub fn union(&mut self, a: u32, b: u32) -> bool {
        let (Some(ra), Some(rb)) = (self.find(a), self.find(b)) else {
            return false;
        };
        if ra == rb {
            return false;
        }
        let (hi, lo) = if self.rank[ra as usize] >= self.rank[rb as usize] {
            (ra, rb)
        } else {
            (rb, ra)
        };
        self.parent[lo as usize] = hi;
        if self.rank[hi as usize] == self.rank[lo as usize] {
            self.rank[hi as usize] += 1;
        }
        self.oldest[hi as usize] = self.oldest[hi as usize].min(self.oldest[lo as usize]);
        true
    }

    /// Oldest member of `x`'s set.
    pub fn oldest(&mut self, x: u32) -> Option<u32> {
        self.find(x).map(|r| self.oldest[r as usize])
    }
}

/// A direct link between two worlds from one inter-world loop.
#[derive(Clone, Debug)]
pub struct WorldLink {
    /// `T_{a,b}`: the pose of world `b`'s frame in world `a`'s frame.
    pub a_T_b: Isometry3<f64>,
    /// The loop the link came from (query keyframe id, matched keyframe id).
    pub via_loop: (u64, u64),
}

/// How a world's pose in its new reference world is known after a merge.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MergeLink {
    /// The merging loop links the world to its reference directly.
    Direct,
    /// Chained along a breadth-first path of two or more links.
    Indirect,
}

/// One world that changed its reference world because of a merge.
#[derive(Clone, Debug, PartialEq)]
pub struct Merge {
    pub world: WorldId,
    pub previous_reference: WorldId,
    pub reference: WorldId,
    /// The loop (query, matched keyframe ids) that joined the two sets.
    pub via_loop: (u64, u64),
    /// World path from the reference to `world` used for the pose.
    pub path: Vec<WorldId>,
    pub link: MergeLink,
}

/// BFS result: for every reachable world its pose in the root world and the world path.
pub type WorldPoses = HashMap<WorldId, (Isometry3<f64>, Vec<WorldId>)>;

/// Per-world bookkeeping, the disjoint set and the world graph.
#[derive(Clone, Debug, Default)]
pub struct Worlds {
    created: Vec<(i64, NewWorldCause)>,
    sets: UnionFind,
    /// Direct links keyed by (smaller id, larger id); the first loop between a pair sets it.
    links: HashMap<(u32, u32), WorldLink>,
    neighbours: Vec<Vec<u32>>,
}

impl Worlds {
    pub fn new() -> Self {
        Self::default()
    }

    /// Starts a new world and returns it.
    pub fn create(&mut self, t_ns: i64, cause: NewWorldCause) -> WorldId {
        let id = self.sets.push();
        self.created.push((t_ns, cause));
        self.neighbours.push(Vec::new());
        WorldId(id)
    }

    pub fn len(&self) -> usize {
        self.created.len()
    }

    pub fn is_empty(&self) -> bool {
        self.created.is_empty()
    }

    /// The newest world, where new keyframes go.
    pub fn current(&self) -> Option<WorldId> {
        self.created.len().checked_sub(1).map(|i| WorldId(i as u32))
    }

    fn check(&self, w: WorldId) -> Result<(), WorldsError> {
        if (w.0 as usize) < self.created.len() {
            Ok(())
        } else {
            Err(WorldsError::UnknownWorld(w))
        }
    }

    /// The reference (oldest) world of `w`'s set.
    pub fn reference(&mut self, w: WorldId) -> Result<WorldId, WorldsError> {
        self.check(w)?;
        self.sets
            .oldest(w.0)
            .map(WorldId)
            .ok_or(WorldsError::UnknownWorld(w))
    }

    pub fn same_set(&mut self, a: WorldId, b: WorldId) -> Result<bool, WorldsError> {
        Ok(self.reference(a)? == self.reference(b)?)
    }

    /// Records an inter-world loop. Joins the two sets if they were apart and then reports, for
    /// every world whose reference changed, how its pose in the new reference is known.
    pub fn link(
        &mut self,
        a: WorldId,
        b: WorldId,
        a_T_b: Isometry3<f64>,
        via_loop: (u64, u64),
    ) -> Result<Vec<Merge>, WorldsError> {
        self.check(a)?;
        self.check(b)?;
        if !crate::trajectory::is_finite_pose(&a_T_b) {
            return Err(WorldsError::NonFiniteLink { a, b });
        }
        if a == b {
            return Ok(Vec::new());
        }
        let (key, link) = if a.0 < b.0 {
            ((a.0, b.0), a_T_b)
        } else {
            ((b.0, a.0), a_T_b.inverse())
        };
        if let std::collections::hash_map::Entry::Vacant(e) = self.links.entry(key) {
            e.insert(WorldLink {
                a_T_b: link,
                via_loop,
            });
            self.neighbours[key.0 as usize].push(key.1);
            self.neighbours[key.1 as usize].push(key.0);
        }
        let (ref_a, ref_b) = (self.reference(a)?, self.reference(b)?);
        if ref_a == ref_b {
            return Ok(Vec::new());
        }
        let moved_from = ref_a.max(ref_b);
        let moved: Vec<WorldId> = (0..self.len() as u32)
            .map(WorldId)
            .filter(|&w| self.reference(w) == Ok(moved_from))
            .collect();
        self.sets.union(a.0, b.0);
        let reference = self.reference(a)?;
        let poses = self.poses_in(reference);
        Ok(moved
            .into_iter()
            .filter_map(|w| {
                let (_, path) = poses.get(&w)?;
                Some(Merge {
                    world: w,
                    previous_reference: moved_from,
                    reference,
                    via_loop,
                    link: if path.len() <= 2 {
                        MergeLink::Direct
                    } else {
                        MergeLink::Indirect
                    },
                    path: path.clone(),
                })
            })
            .collect())
    }

    /// The direct link between two worlds, as `T_{a,b}`, if a loop joined them.
    pub fn direct(&self, a: WorldId, b: WorldId) -> Option<Isometry3<f64>> {
        if a.0 < b.0 {
            self.links.get(&(a.0, b.0)).map(|l| l.a_T_b)
        } else {
            self.links.get(&(b.0, a.0)).map(|l| l.a_T_b.inverse())
        }
    }

    /// Breadth-first search of the world graph from `root`: for every reachable world its pose
    /// `T_{root,w}` chained along the BFS tree, and the world path root..w.
    pub fn poses_in(&self, root: WorldId) -> WorldPoses {
        let mut out = HashMap::new();
        if root.0 as usize >= self.created.len() {
            return out;
        }
        out.insert(root, (Isometry3::identity(), vec![root]));
        let mut queue = VecDeque::from([root]);
        while let Some(w) = queue.pop_front() {
            let (root_T_w, path) = out[&w].clone();
            for &n in &self.neighbours[w.0 as usize] {
                let n = WorldId(n);
                if out.contains_key(&n) {
                    continue;
                }
                let Some(w_T_n) = self.direct(w, n) else {
                    continue;
                };
                let mut p = path.clone();
                p.push(n);
                out.insert(n, (root_T_w * w_T_n, p));
                queue.push_back(n);
            }
        }
        out
    }

    /// `T_{reference,w}` of world `w` by BFS, with the reference and the world path.
    pub fn pose_in_reference(
        &mut self,
        w: WorldId,
    ) -> Result<(WorldId, Isometry3<f64>, Vec<WorldId>), WorldsError> {
        let reference = self.reference(w)?;
        let mut poses = self.poses_in(reference);
        poses
            .remove(&w)
            .map(|(pose, path)| (reference, pose, path))
            .ok_or(WorldsError::UnknownWorld(w))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn union_find_keeps_the_oldest_as_reference() {
        let mut uf = UnionFind::default();
        for _ in 0..6 {
            uf.push();
        }
        assert!(uf.union(4, 5));
        assert!(uf.union(3, 5));
        assert!(!uf.union(3, 4));
        assert_eq!(uf.oldest(5), Some(3));
        assert!(uf.union(1, 4));
        assert_eq!(uf.oldest(3), Some(1));
        assert_eq!(uf.find(0), Some(0));
        assert_eq!(uf.find(9), None);
    }

    #[test]
    fn detector_needs_the_hold_time_and_sees_session_changes() {
        let params = VioParams {
            kidnap_min_feat: 10,
            kidnap_hold_s: 0.5,
            ..VioParams::default()
        };
        let mut d = KidnapDetector::new(&params);
        let ms = 1_000_000;
        assert_eq!(d.update(0, 7, 100), Ok(None));
        assert_eq!(d.update(100 * ms, 7, 3), Ok(None));
        assert_eq!(d.update(400 * ms, 7, 3), Ok(None));
        assert!(matches!(
            d.update(600 * ms, 7, 2),
            Ok(Some(KidnapSignal::NewWorld {
                cause: NewWorldCause::FeatureCollapse { .. },
                ..
            }))
        ));
        assert_eq!(d.state(), TrackingState::Kidnapped);
        assert_eq!(d.update(700 * ms, 7, 1), Ok(None));
        assert!(matches!(
            d.update(800 * ms, 7, 50),
            Ok(Some(KidnapSignal::Recovered { .. }))
        ));
        assert!(matches!(
            d.update(900 * ms, 8, 50),
            Ok(Some(KidnapSignal::NewWorld {
                cause: NewWorldCause::SessionChange { from: 7, to: 8 },
                ..
            }))
        ));
        assert!(d.update(850 * ms, 8, 50).is_err());
        // Re-initialised while still blind: one new world, kidnapped until features return.
        assert!(matches!(
            d.update(1000 * ms, 9, 0),
            Ok(Some(KidnapSignal::NewWorld { .. }))
        ));
        assert_eq!(d.state(), TrackingState::Kidnapped);
        assert_eq!(d.update(2000 * ms, 9, 0), Ok(None));
        assert!(matches!(
            d.update(2100 * ms, 9, 40),
            Ok(Some(KidnapSignal::Recovered { .. }))
        ));
    }
}
