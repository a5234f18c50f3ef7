//! Retirement (#39): removing stored keyframes that newer ones make redundant, by the
//! admission rule's own coverage test ([`crate::place::coverage::retain_uncovered`]). A
//! keyframe at either end of a stored loop is never removed: the worlds' joins and the pose
//! graph's loops rest on those. Newer keyframes are kept first (the place as it is now).
//! The removal is one transaction: after a crash the file holds all of it or none.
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
    /// Keyframes kept because a loop rests on them.
    pub pinned: u64,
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

    /// The ids of the keyframes a loop rests on.
    fn loop_ends(&self) -> Result<HashSet<u64>, MapStoreError> {
        let mut stmt = self
            .conn
            .prepare("SELECT query FROM loops UNION SELECT matched FROM loops")
            .map_err(self.sqlite())?;
        let rows = stmt
            .query_map([], |r| r.get::<_, i64>(0))
            .map_err(self.sqlite())?;
        let mut out = HashSet::new();
        for r in rows {
            out.insert(r.map_err(self.sqlite())? as u64);
        }
        Ok(out)
    }

    /// Removes the keyframes that newer or loop-bearing ones cover, in one transaction.
    /// `vacuum` then rewrites the file without the freed pages (slow on a large map; a daemon
    /// leaves them for its next flight's keyframes).
    pub fn compact(
        &mut self,
        rule: CoverRule,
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
        let pinned = self.loop_ends()?;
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
            for (id, _, _) in placed.iter().filter(|p| !kept.contains(&p.0)) {
                keyframe.execute([*id as i64]).map_err(err)?;
                corrected.execute([*id as i64]).map_err(err)?;
            }
        }
        tx.commit().map_err(err)?;
        report.keyframes_after = kept.len() as u64;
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

    /// Keyframes 10 cm apart on a line (the test keyframes' x is their id, so scaled down
    /// here), in one world, with a loop resting on keyframe 3.
    #[test]
    fn compaction_removes_covered_keyframes_keeps_loop_ends_and_the_file_checks() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir.path().join("map.relocd");
        let mut m = MapStore::create(&path, "abc123", &camera()).expect("create");
        let keyframes: Vec<_> = (0..10)
            .map(|id| {
                let mut k = keyframe(id);
                k.world = 0;
                k.world_from_body.translation.vector.x = id as f64 * 0.1;
                k
            })
            .collect();
        let batch = WriteBatch {
            keyframes,
            loops: vec![MapLoop {
                query: 9,
                matched: 3,
                query_from_matched: Isometry3::identity(),
                inliers: 50,
                switch: Some(1.0),
            }],
            ..WriteBatch::default()
        };
        m.write(&batch).expect("write");
        let rule = CoverRule {
            distance_m: 0.25,
            angle_rad: 0.3,
        };
        let r = m.compact(rule, true).expect("compact");
        let kept: Vec<u64> = m
            .keyframes()
            .expect("keyframes")
            .iter()
            .map(|k| k.id)
            .collect();
        // 9 and 3 hold the loop; newest first, 6 is the next that neither covers, then 0.
        assert_eq!(kept, vec![0, 3, 6, 9]);
        assert_eq!(
            (r.keyframes_before, r.keyframes_after, r.pinned),
            (10, 4, 2)
        );
        assert!(r.file_bytes_after < r.file_bytes_before, "{r:?}");
        m.check()
            .expect("the compacted file passes the integrity check");
        // Compacting again changes nothing.
        let again = m.compact(rule, false).expect("again");
        assert_eq!(again.keyframes_after, 4);
    }
}
