//! Worlds: the separate coordinate frames the VIO runs in between kidnaps.
//!
//! Each kidnap (tracked features collapsing for a while, see [`crate::daemon::kidnap`]) or VIO
//! re-initialisation (a new VIO session id) starts a new world `w_k`; keyframes after it belong to `w_k`. Loops between
//! keyframes of two worlds give their relative pose `T_{k,k'} = T_{k,i} · T_{ij} · T_{k',j}⁻¹`
//! and join them in a disjoint set (union-find with path compression and union by rank). Worlds
//! that never saw each other get their relative pose by chaining direct links along a
//! breadth-first path of the world graph (Kuse & Shen, sec. "Kidnap recovery"), which is what
//! lets a chain `w2 → w1 → w0` resolve although `w2` never met `w0`. The oldest world of a set is
//! its reference: the output frame of every world in the set. In a fleet (`fleet.*`) worlds
//! carry anchor keys instead, so that every vehicle picks the same reference: the world of the
//! lowest fleet identity (docs/fleet.md).

use std::collections::{HashMap, VecDeque};
use std::fmt;

use nalgebra::Isometry3;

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
    /// A world of the map file loaded at start-up (world 0 holds the map's keyframes).
    PriorMap,
    /// A place for a fleet peer's frame, made at start-up and named by its first keyframe.
    FleetFrame,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WorldsError {
    #[error("unknown world {0}")]
    UnknownWorld(WorldId),
    #[error("world-to-world pose {a}→{b} is not finite")]
    NonFiniteLink { a: WorldId, b: WorldId },
}

/// Disjoint sets over world ids: path compression and union by rank, and for every root the
/// member of the lowest anchor key (the oldest, unless keys were set), which is the set's
/// reference world.
#[derive(Clone, Debug, Default)]
pub struct UnionFind {
    parent: Vec<u32>,
    rank: Vec<u8>,
    oldest: Vec<u32>,
    /// The anchor key of each element; the lowest anchors a set. By default the element.
    key: Vec<u64>,
}

impl UnionFind {
    /// Adds a singleton set and returns its element.
    pub fn push(&mut self) -> u32 {
        let id = self.parent.len() as u32;
        self.parent.push(id);
        self.rank.push(0);
        self.oldest.push(id);
        self.key.push(u64::from(id));
        id
    }

    /// Sets the anchor key of an element that is still alone (a fleet peer's frame is named
    /// when its first keyframe arrives); false if it is unknown or already joined.
    pub fn set_key(&mut self, x: u32, key: u64) -> bool {
        let alone = self.find(x) == Some(x)
            && !self
                .parent
                .iter()
                .enumerate()
                .any(|(i, &p)| p == x && i as u32 != x);
        if alone {
            self.key[x as usize] = key;
        }
        alone
    }

    fn anchor_of(&self, a: u32, b: u32) -> u32 {
        if (self.key[a as usize], a) <= (self.key[b as usize], b) {
            a
        } else {
            b
        }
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
        self.oldest[hi as usize] =
            self.anchor_of(self.oldest[hi as usize], self.oldest[lo as usize]);
        true
    }

    /// The anchoring member of `x`'s set: the oldest, unless anchor keys say otherwise.
    pub fn oldest(&mut self, x: u32) -> Option<u32> {
        self.find(x).map(|r| self.oldest[r as usize])
    }
}

/// A direct link between two worlds from one inter-world loop.
#[derive(Clone, Debug)]
pub struct WorldLink {
    /// `T_{a,b}`: the pose of world `b`'s frame in world `a`'s frame.
    pub a_from_b: Isometry3<f64>,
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

    /// Why world `w` was started.
    pub fn cause(&self, w: WorldId) -> Option<NewWorldCause> {
        self.created.get(w.0 as usize).map(|c| c.1)
    }

    /// Gives world `w` the anchor key `key` (the lowest key of a set is its reference), while
    /// `w` is alone; false once it has joined another world.
    pub fn set_anchor_key(&mut self, w: WorldId, key: u64) -> Result<bool, WorldsError> {
        self.check(w)?;
        Ok(self.sets.set_key(w.0, key))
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
        a_from_b: Isometry3<f64>,
        via_loop: (u64, u64),
    ) -> Result<Vec<Merge>, WorldsError> {
        self.check(a)?;
        self.check(b)?;
        if !relocd_core::trajectory::is_finite_pose(&a_from_b) {
            return Err(WorldsError::NonFiniteLink { a, b });
        }
        if a == b {
            return Ok(Vec::new());
        }
        let (key, link) = if a.0 < b.0 {
            ((a.0, b.0), a_from_b)
        } else {
            ((b.0, a.0), a_from_b.inverse())
        };
        if let std::collections::hash_map::Entry::Vacant(e) = self.links.entry(key) {
            e.insert(WorldLink {
                a_from_b: link,
                via_loop,
            });
            self.neighbours[key.0 as usize].push(key.1);
            self.neighbours[key.1 as usize].push(key.0);
        }
        let (ref_a, ref_b) = (self.reference(a)?, self.reference(b)?);
        if ref_a == ref_b {
            return Ok(Vec::new());
        }
        let before: Vec<(WorldId, WorldId)> = (0..self.len() as u32)
            .map(WorldId)
            .filter_map(|w| Some((w, self.reference(w).ok()?)))
            .collect();
        self.sets.union(a.0, b.0);
        let reference = self.reference(a)?;
        let moved_from = if reference == ref_a { ref_b } else { ref_a };
        let moved: Vec<WorldId> = before
            .into_iter()
            .filter(|&(_, r)| r == moved_from)
            .map(|(w, _)| w)
            .collect();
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
            self.links.get(&(a.0, b.0)).map(|l| l.a_from_b)
        } else {
            self.links.get(&(b.0, a.0)).map(|l| l.a_from_b.inverse())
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
            let (root_from_w, path) = out[&w].clone();
            for &n in &self.neighbours[w.0 as usize] {
                let n = WorldId(n);
                if out.contains_key(&n) {
                    continue;
                }
                let Some(w_from_n) = self.direct(w, n) else {
                    continue;
                };
                let mut p = path.clone();
                p.push(n);
                out.insert(n, (root_from_w * w_from_n, p));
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
    fn anchor_keys_pick_the_reference_and_the_worlds_that_move() {
        let mut w = Worlds::new();
        for _ in 0..3 {
            w.create(0, NewWorldCause::Start);
        }
        // World 2 is a peer's frame that ranks below both of this vehicle's worlds.
        assert_eq!(w.set_anchor_key(WorldId(2), 0), Ok(true));
        assert_eq!(w.set_anchor_key(WorldId(0), 10), Ok(true));
        assert_eq!(w.set_anchor_key(WorldId(1), 11), Ok(true));
        let t = Isometry3::translation(1.0, 0.0, 0.0);
        let m = w.link(WorldId(0), WorldId(1), t, (1, 2)).unwrap();
        assert_eq!(m.len(), 1);
        assert_eq!((m[0].world, m[0].reference), (WorldId(1), WorldId(0)));
        let m = w.link(WorldId(1), WorldId(2), t, (3, 4)).unwrap();
        let moved: Vec<_> = m.iter().map(|m| m.world).collect();
        assert_eq!(moved, vec![WorldId(0), WorldId(1)]);
        assert!(
            m.iter()
                .all(|m| m.reference == WorldId(2) && m.previous_reference == WorldId(0))
        );
        assert_eq!(w.reference(WorldId(0)), Ok(WorldId(2)));
        assert_eq!(
            w.set_anchor_key(WorldId(0), 0),
            Ok(false),
            "joined: its key stays"
        );
    }
}
