//! Retirement (#39): removing stored keyframes that newer ones make redundant, by the
//! admission rule's own coverage test ([`crate::place::coverage::retain_uncovered`]). The
//! worlds' join evidence is never removed: for every pair of worlds that a loop links, the
//! first `join_loops` such loops (`pose_graph.merge_min_loops`, by query id) keep both their
//! keyframes. Any other loop goes with a keyframe it rests on, so the file holds no loop to a
//! keyframe it lacks (the corrected poses already carry what the loops did to the map). Newer
//! keyframes are kept first (the place as it is now). The removal is one transaction: after a
//! crash the file holds all of it or none.
//! `relocd map compact` runs it and then VACUUMs the file; a daemon runs it when a flight ends.

use std::collections::{HashMap, HashSet};

use nalgebra::Isometry3;

use super::{MapStore, MapStoreError, blobs_pose};
use crate::place::coverage::{CoverRule, retain_uncovered};

/// What a compaction did.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct CompactReport {
    pub keyframes_before: u64,
    pub keyframes_after: u64,
    /// Keyframes kept as join evidence.
    pub pinned: u64,
    pub loops_before: u64,
    pub loops_after: u64,
    pub file_bytes_before: u64,
    pub file_bytes_after: u64,
}

/// A keyframe's pose, as the compaction needs it.
struct PoseRow {
    id: u64,
    world: u32,
    world_from_body: Isometry3<f64>,
}

impl MapStore {
    /// Every keyframe's id, world and VIO pose (no descriptors or features), by id.
    fn keyframe_poses(&self) -> Result<Vec<PoseRow>, MapStoreError> {
        let mut stmt = self
            .conn
            .prepare(
                "SELECT id, world, world_from_body_xyz, world_from_body_xyzw FROM keyframes ORDER BY id",
            )
            .map_err(self.sqlite())?;
        let rows = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, u32>(1)?,
                    r.get::<_, Vec<u8>>(2)?,
                    r.get::<_, Vec<u8>>(3)?,
                ))
            })
            .map_err(self.sqlite())?;
        let mut out = Vec::new();
        for row in rows {
            let (id, world, xyz, q) = row.map_err(self.sqlite())?;
            let world_from_body = blobs_pose(&xyz, &q).ok_or_else(|| MapStoreError::Record {
                file: self.file.clone(),
                table: "keyframes",
                id,
                what: "world_from_body is not a finite pose".to_string(),
            })?;
            out.push(PoseRow {
                id: id as u64,
                world,
                world_from_body,
            });
        }
        Ok(out)
    }

    /// Every keyframe's set (the reference world of its world) and its pose in that frame:
    /// its corrected pose when one was written, else its world's newest correction applied.
    pub(super) fn placed_keyframes(
        &self,
    ) -> Result<Vec<(u64, u32, Isometry3<f64>)>, MapStoreError> {
        let worlds: HashMap<u32, _> = self.worlds()?.into_iter().map(|w| (w.id, w)).collect();
        let corrected = self.corrections()?;
        Ok(self
            .keyframe_poses()?
            .into_iter()
            .map(|k| {
                if let Some(c) = corrected.get(&k.id) {
                    return (k.id, c.reference, c.ref_from_body);
                }
                match worlds.get(&k.world) {
                    Some(w) => (k.id, w.reference, w.ref_from_world * k.world_from_body),
                    None => (k.id, k.world, k.world_from_body),
                }
            })
            .collect())
    }

    /// The keyframes of the join evidence: for each pair of worlds a loop links, the first
    /// `join_loops` loops between them (by query id), both ends.
    fn join_evidence(&self, join_loops: usize) -> Result<HashSet<u64>, MapStoreError> {
        let mut stmt = self
            .conn
            .prepare(
                "SELECT l.query, l.matched, q.world, m.world FROM loops l
                 JOIN keyframes q ON q.id = l.query JOIN keyframes m ON m.id = l.matched
                 WHERE q.world != m.world ORDER BY l.query, l.matched",
            )
            .map_err(self.sqlite())?;
        let rows = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, i64>(1)?,
                    r.get::<_, u32>(2)?,
                    r.get::<_, u32>(3)?,
                ))
            })
            .map_err(self.sqlite())?;
        let mut per_pair: HashMap<(u32, u32), usize> = HashMap::new();
        let mut out = HashSet::new();
        for r in rows {
            let (q, m, wq, wm) = r.map_err(self.sqlite())?;
            let n = per_pair.entry((wq.min(wm), wq.max(wm))).or_default();
            if *n < join_loops {
                *n += 1;
                out.insert(q as u64);
                out.insert(m as u64);
            }
        }
        Ok(out)
    }

    fn loop_count(&self) -> Result<u64, MapStoreError> {
        self.conn
            .query_row("SELECT COUNT(*) FROM loops", [], |r| r.get::<_, i64>(0))
            .map(|n| n as u64)
            .map_err(self.sqlite())
    }

    /// Removes the keyframes that newer ones or the join evidence (`join_loops` loops per
    /// pair of worlds) cover, with their loops, in one transaction. `vacuum` then rewrites the
    /// file without the freed pages (slow on a large map; a daemon leaves them for its next
    /// flight's keyframes).
    pub fn compact(
        &mut self,
        rule: CoverRule,
        join_loops: usize,
        vacuum: bool,
    ) -> Result<CompactReport, MapStoreError> {
        let file_bytes = || std::fs::metadata(&self.file).map(|m| m.len()).unwrap_or(0);
        // The sizes compare the files with their write-ahead logs folded in.
        self.checkpoint()?;
        let mut report = CompactReport {
            file_bytes_before: file_bytes(),
            ..CompactReport::default()
        };
        let mut placed = self.placed_keyframes()?;
        report.keyframes_before = placed.len() as u64;
        // Newest first: ids grow with time, across flights too.
        placed.sort_by_key(|p| std::cmp::Reverse(p.0));
        let pinned = self.join_evidence(join_loops)?;
        report.loops_before = self.loop_count()?;
        let views: Vec<(u32, Isometry3<f64>)> = placed.iter().map(|(_, s, p)| (*s, *p)).collect();
        let kept = retain_uncovered(rule, &views, |i| pinned.contains(&placed[i].0));
        report.pinned = placed.iter().filter(|p| pinned.contains(&p.0)).count() as u64;
        let kept: HashSet<u64> = kept.into_iter().map(|i| placed[i].0).collect();
        let file = self.file.clone();
        let err = |source| MapStoreError::Sqlite {
            file: file.clone(),
            source,
        };
        let tx = self.conn.transaction().map_err(err)?;
        {
            let mut keyframe = tx
                .prepare_cached("DELETE FROM keyframes WHERE id = ?1")
                .map_err(err)?;
            let mut corrected = tx
                .prepare_cached("DELETE FROM corrected WHERE id = ?1")
                .map_err(err)?;
            let mut loops = tx
                .prepare_cached("DELETE FROM loops WHERE query = ?1 OR matched = ?1")
                .map_err(err)?;
            for (id, _, _) in placed.iter().filter(|p| !kept.contains(&p.0)) {
                keyframe.execute([*id as i64]).map_err(err)?;
                corrected.execute([*id as i64]).map_err(err)?;
                loops.execute([*id as i64]).map_err(err)?;
            }
        }
        tx.commit().map_err(err)?;
        report.keyframes_after = kept.len() as u64;
        report.loops_after = self.loop_count()?;
        if vacuum {
            self.conn
                .execute_batch("VACUUM; PRAGMA wal_checkpoint(TRUNCATE);")
                .map_err(self.sqlite())?;
        }
        report.file_bytes_after = file_bytes();
        Ok(report)
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{camera, keyframe};
    use super::super::{MapLoop, WriteBatch};
    use super::*;

    /// Keyframes 10 cm apart on a line in world 0 (the test keyframes' x is their id, so
    /// scaled down here), keyframe 10 in world 1 beside them; a loop inside world 0 (8 → 2) and
    /// one between the worlds (4 → 10), the join's evidence.
    #[test]
    fn compaction_removes_covered_keyframes_and_their_loops_and_keeps_the_join_evidence() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir.path().join("map.relocd");
        let mut m = MapStore::create(&path, "abc123", &camera()).expect("create");
        let keyframes: Vec<_> = (0..11)
            .map(|id| {
                let mut k = keyframe(id);
                k.world = if id == 10 { 1 } else { 0 };
                k.world_from_body.translation.vector.x =
                    if id == 10 { 0.45 } else { id as f64 * 0.1 };
                k
            })
            .collect();
        let l = |query, matched| MapLoop {
            query,
            matched,
            query_from_matched: Isometry3::identity(),
            inliers: 50,
            switch: Some(1.0),
        };
        let batch = WriteBatch {
            keyframes,
            loops: vec![l(8, 2), l(4, 10)],
            ..WriteBatch::default()
        };
        m.write(&batch).expect("write");
        let rule = CoverRule {
            distance_m: 0.25,
            angle_rad: 0.3,
        };
        let r = m.compact(rule, 2, true).expect("compact");
        let kept: Vec<u64> = m
            .keyframes()
            .expect("keyframes")
            .iter()
            .map(|k| k.id)
            .collect();
        // 4 and 10 hold the join; newest first, 9 is the next that 4 does not cover, then 1.
        assert_eq!(kept, vec![1, 4, 9, 10]);
        assert_eq!(
            (r.keyframes_before, r.keyframes_after, r.pinned),
            (11, 4, 2)
        );
        assert_eq!(
            (r.loops_before, r.loops_after),
            (2, 1),
            "8 → 2 went with its keyframes"
        );
        assert!(r.file_bytes_after < r.file_bytes_before, "{r:?}");
        m.check()
            .expect("the compacted file passes the integrity check");
        // Compacting again changes nothing.
        let again = m.compact(rule, 2, false).expect("again");
        assert_eq!(again.keyframes_after, 4);
    }
}
