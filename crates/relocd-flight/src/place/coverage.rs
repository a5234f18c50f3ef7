//! Which views the map already holds (#39): the stored keyframes' corrected body poses, each
//! in the frame of its world's set, on a grid. A pose is covered when a stored keyframe of the
//! same set lies close to it and its attitude turned little from it (the angle of the relative
//! rotation, so any camera mounting counts alike): VINS-Fusion `loop_fusion`'s `SKIP_DIS` with
//! a heading test beside it, so a place seen from a new direction is a new view.
//!
//! Two radii: a view stored at least `revisit_after_s` before (or by an earlier flight) covers
//! a keyframe within the wide `cover_*` rule, since the place is being revisited; a newer one,
//! of the same pass, only within the narrow `pass_*` rule, so that a place flown once keeps
//! the views that a relocalization from another heading needs (measured with `relocd eval
//! viewpoint`: at the wide rule alone, kidnaps turned 15–60° took up to 2 s longer to join;
//! at the default pass radius of 1 cm and 1°, only a hover adds nothing).
//!
//! The daemon's `describe` stage asks it before any image work ([`Coverage::covers`]), and
//! `relocd map compact` applies one rule to a saved map ([`retain_uncovered`]).

use std::collections::HashMap;

use nalgebra::Isometry3;

/// The coverage test's two thresholds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CoverRule {
    pub distance_m: f64,
    pub angle_rad: f64,
}

impl CoverRule {
    /// The wide rule, for a place revisited (`map.cover_*`).
    pub fn from_params(p: &relocd_core::params::MapParams) -> CoverRule {
        CoverRule {
            distance_m: p.cover_distance_m,
            angle_rad: p.cover_angle_deg.to_radians(),
        }
    }

    /// The narrow rule, within one pass (`map.pass_*`).
    pub fn pass_from_params(p: &relocd_core::params::MapParams) -> CoverRule {
        CoverRule {
            distance_m: p.pass_distance_m,
            angle_rad: p.pass_angle_deg.to_radians(),
        }
    }

    /// Whether `a` and `b` (same frame) hold about the same view.
    pub fn same_view(&self, a: &Isometry3<f64>, b: &Isometry3<f64>) -> bool {
        (a.translation.vector - b.translation.vector).norm() < self.distance_m
            && a.rotation.angle_to(&b.rotation) < self.angle_rad
    }

    fn cell(&self, pose: &Isometry3<f64>) -> [i64; 3] {
        let p = pose.translation.vector / self.distance_m;
        [p.x.floor() as i64, p.y.floor() as i64, p.z.floor() as i64]
    }
}

/// One stored view: a keyframe's corrected pose in the frame of `set` (a reference world),
/// and when it was taken (VIO time; `i64::MIN` for an earlier flight's).
#[derive(Clone, Debug)]
struct View {
    set: u32,
    ref_from_body: Isometry3<f64>,
    t_ns: i64,
}

/// A view's time for one taken by an earlier flight: older than any of this flight's.
pub const EARLIER_FLIGHT: i64 = i64::MIN;

/// The stored views, searchable by set and position.
#[derive(Debug)]
pub struct Coverage {
    /// Applied against views at least `revisit_after_ns` older than the query.
    revisit: CoverRule,
    /// Applied against newer views (the same pass).
    pass: CoverRule,
    revisit_after_ns: i64,
    /// The grid's cells: the wider of the two distances.
    grid: CoverRule,
    views: Vec<View>,
    /// Views by (set, grid cell).
    cells: HashMap<(u32, [i64; 3]), Vec<usize>>,
}

impl Coverage {
    /// One rule for every view (a saved map: every view is of an earlier flight).
    pub fn new(rule: CoverRule) -> Coverage {
        Coverage::with_pass(rule, rule, 0)
    }

    /// The wide `revisit` rule for views `revisit_after_ns` or more older than the query, the
    /// narrow `pass` rule for newer ones.
    pub fn with_pass(revisit: CoverRule, pass: CoverRule, revisit_after_ns: i64) -> Coverage {
        let grid = if revisit.distance_m >= pass.distance_m {
            revisit
        } else {
            pass
        };
        Coverage {
            revisit,
            pass,
            revisit_after_ns,
            grid,
            views: Vec::new(),
            cells: HashMap::new(),
        }
    }

    /// The daemon's rules from `map.*`.
    pub fn from_params(p: &relocd_core::params::MapParams) -> Coverage {
        Coverage::with_pass(
            CoverRule::from_params(p),
            CoverRule::pass_from_params(p),
            (p.revisit_after_s * 1e9) as i64,
        )
    }

    pub fn len(&self) -> usize {
        self.views.len()
    }

    pub fn is_empty(&self) -> bool {
        self.views.is_empty()
    }

    /// Whether any view is held in a set other than `set`.
    pub fn has_other_sets(&self, set: u32) -> bool {
        self.views.iter().any(|v| v.set != set)
    }

    /// Whether a stored view of `set` holds about the same view as `ref_from_body`, taken at
    /// `t_ns`.
    pub fn covers(&self, set: u32, ref_from_body: &Isometry3<f64>, t_ns: i64) -> bool {
        let [x, y, z] = self.grid.cell(ref_from_body);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(ids) = self.cells.get(&(set, [x + dx, y + dy, z + dz])) else {
                        continue;
                    };
                    let same = |v: &View| {
                        let rule = if t_ns.saturating_sub(v.t_ns) >= self.revisit_after_ns {
                            &self.revisit
                        } else {
                            &self.pass
                        };
                        rule.same_view(&v.ref_from_body, ref_from_body)
                    };
                    if ids.iter().any(|&i| same(&self.views[i])) {
                        return true;
                    }
                }
            }
        }
        false
    }

    pub fn insert(&mut self, set: u32, ref_from_body: Isometry3<f64>, t_ns: i64) {
        let i = self.views.len();
        self.cells
            .entry((set, self.grid.cell(&ref_from_body)))
            .or_default()
            .push(i);
        self.views.push(View {
            set,
            ref_from_body,
            t_ns,
        });
    }

    /// Moves the views of every set that has joined another into that one's frame:
    /// `joined(set)` gives the set's new reference and `T_new←set`, or `None` while it is its
    /// own reference. Called when the worlds' references change (a merge).
    pub fn rebase(&mut self, joined: impl Fn(u32) -> Option<(u32, Isometry3<f64>)>) {
        let mut moved = false;
        for v in &mut self.views {
            if let Some((reference, new_from_set)) = joined(v.set) {
                v.set = reference;
                v.ref_from_body = new_from_set * v.ref_from_body;
                moved = true;
            }
        }
        if moved {
            self.cells.clear();
            for (i, v) in self.views.iter().enumerate() {
                self.cells
                    .entry((v.set, self.grid.cell(&v.ref_from_body)))
                    .or_default()
                    .push(i);
            }
        }
    }
}

/// The map compaction rule: of `views` (`(set, pose)`, ordered from most to least worth
/// keeping), keeps each one that no view kept before it covers, and every `pinned` one
/// (a loop's end: the join evidence and the graph's loops rest on it). Returns the indices
/// kept, in `views` order.
pub fn retain_uncovered(
    rule: CoverRule,
    views: &[(u32, Isometry3<f64>)],
    pinned: impl Fn(usize) -> bool,
) -> Vec<usize> {
    let mut kept = Coverage::new(rule);
    // Pinned views are kept first, so that they cover the others.
    let mut keep = vec![false; views.len()];
    for (i, (set, pose)) in views.iter().enumerate() {
        if pinned(i) {
            kept.insert(*set, *pose, EARLIER_FLIGHT);
            keep[i] = true;
        }
    }
    for (i, (set, pose)) in views.iter().enumerate() {
        if !keep[i] && !kept.covers(*set, pose, 0) {
            kept.insert(*set, *pose, EARLIER_FLIGHT);
            keep[i] = true;
        }
    }
    (0..views.len()).filter(|&i| keep[i]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn pose(x: f64, y: f64, yaw_deg: f64) -> Isometry3<f64> {
        Isometry3::new(Vector3::new(x, y, 1.0), Vector3::z() * yaw_deg.to_radians())
    }

    const RULE: CoverRule = CoverRule {
        distance_m: 0.3,
        angle_rad: 15.0 * std::f64::consts::PI / 180.0,
    };

    #[test]
    fn a_view_is_covered_only_near_in_position_and_attitude_and_in_its_own_set() {
        let mut c = Coverage::new(RULE);
        c.insert(0, pose(1.0, 1.0, 90.0), 0);
        assert!(c.covers(0, &pose(1.2, 1.1, 100.0), 0));
        // Across a cell border too.
        assert!(c.covers(0, &pose(0.85, 0.95, 85.0), 0));
        assert!(!c.covers(0, &pose(1.35, 1.0, 90.0), 0), "0.35 m away");
        assert!(!c.covers(0, &pose(1.0, 1.0, 110.0), 0), "20 degrees turned");
        assert!(
            !c.covers(1, &pose(1.0, 1.0, 90.0), 0),
            "another set's frame"
        );
        assert!(c.has_other_sets(1) && !c.has_other_sets(0));
    }

    #[test]
    fn within_one_pass_only_the_narrow_rule_covers_and_a_revisit_takes_the_wide_one() {
        let pass = CoverRule {
            distance_m: 0.1,
            angle_rad: 5f64.to_radians(),
        };
        let s = 1_000_000_000;
        let mut c = Coverage::with_pass(RULE, pass, 10 * s);
        c.insert(0, pose(0.0, 0.0, 0.0), 100 * s);
        assert!(
            c.covers(0, &pose(0.05, 0.0, 2.0), 101 * s),
            "the same pass, 5 cm on"
        );
        assert!(
            !c.covers(0, &pose(0.2, 0.0, 0.0), 101 * s),
            "the same pass, 20 cm on"
        );
        assert!(
            c.covers(0, &pose(0.2, 0.0, 0.0), 111 * s),
            "a revisit 11 s later"
        );
        let mut earlier = Coverage::with_pass(RULE, pass, 10 * s);
        earlier.insert(0, pose(0.0, 0.0, 0.0), EARLIER_FLIGHT);
        assert!(
            earlier.covers(0, &pose(0.2, 0.0, 0.0), 0),
            "an earlier flight's view"
        );
    }

    #[test]
    fn a_joined_set_is_moved_into_its_new_reference() {
        let mut c = Coverage::new(RULE);
        c.insert(2, pose(0.0, 0.0, 0.0), 0);
        let ref_from_2 = Isometry3::new(
            Vector3::new(3.0, 0.0, 0.0),
            Vector3::z() * 90f64.to_radians(),
        );
        c.rebase(|s| (s == 2).then_some((0, ref_from_2)));
        assert!(c.covers(0, &pose(3.0, 0.0, 90.0), 0));
        assert!(!c.covers(2, &pose(0.0, 0.0, 0.0), 0));
    }

    #[test]
    fn compaction_keeps_pinned_views_and_one_of_each_covered_group() {
        let views = vec![
            (0, pose(0.0, 0.0, 0.0)),
            (0, pose(0.1, 0.0, 0.0)),
            (0, pose(0.2, 0.0, 0.0)),
            (0, pose(2.0, 0.0, 0.0)),
            (1, pose(0.0, 0.0, 0.0)),
        ];
        assert_eq!(retain_uncovered(RULE, &views, |_| false), vec![0, 3, 4]);
        // A pinned view is kept and covers the first.
        assert_eq!(retain_uncovered(RULE, &views, |i| i == 1), vec![1, 3, 4]);
    }
}
