//! Order statistics of measured figures, and the spread of a 3-D point set.

use nalgebra::{Isometry3, Matrix3, Vector3};

/// The `q` quantile (0 to 1) of ascending `sorted` values, by the nearest rank
/// `round((n − 1) · q)`; NaN when there are none.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * q.clamp(0.0, 1.0)).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Sorts `values` and returns their `q` quantile (see [`percentile`]).
pub fn percentile_of(values: &mut [f64], q: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    percentile(values, q)
}

/// Count, mean and scatter (sum of outer products about the mean) of a 3-D point set: enough
/// to say how far the set reaches, and to join sets expressed in different frames after a
/// change of frame, without keeping the points.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PointSpread {
    pub count: usize,
    pub mean: Vector3<f64>,
    pub scatter: Matrix3<f64>,
}

impl PointSpread {
    pub fn of(points: impl IntoIterator<Item = Vector3<f64>>) -> Self {
        points
            .into_iter()
            .fold(Self::empty(), |s, p| s.joined(&Self::point(p)))
    }

    pub fn empty() -> Self {
        PointSpread {
            count: 0,
            mean: Vector3::zeros(),
            scatter: Matrix3::zeros(),
        }
    }

    fn point(p: Vector3<f64>) -> Self {
        PointSpread {
            count: 1,
            mean: p,
            scatter: Matrix3::zeros(),
        }
    }

    /// `count` points spread evenly through an axis-aligned box of `size` around `centre`
    /// (variance size² / 12 along each axis): the support of synthetic loops in benchmarks and
    /// tests.
    pub fn uniform_box(count: usize, centre: Vector3<f64>, size: Vector3<f64>) -> Self {
        PointSpread {
            count,
            mean: centre,
            scatter: Matrix3::from_diagonal(&size.map(|s| s * s / 12.0)) * count as f64,
        }
    }

    /// The same points in the frame `to_from_here` maps them into.
    pub fn transformed(&self, to_from_here: &Isometry3<f64>) -> Self {
        let r = to_from_here.rotation.to_rotation_matrix();
        PointSpread {
            count: self.count,
            mean: (to_from_here * nalgebra::Point3::from(self.mean)).coords,
            scatter: r.matrix() * self.scatter * r.matrix().transpose(),
        }
    }

    /// Both sets as one (Chan et al.'s pairwise update of the mean and scatter).
    pub fn joined(&self, o: &Self) -> Self {
        let n = self.count + o.count;
        if n == 0 {
            return *self;
        }
        let (na, nb) = (self.count as f64, o.count as f64);
        let d = o.mean - self.mean;
        PointSpread {
            count: n,
            mean: self.mean + d * (nb / n as f64),
            scatter: self.scatter + o.scatter + d * d.transpose() * (na * nb / n as f64),
        }
    }

    /// Standard deviation (in the points' unit) along the set's main axis: how far it reaches
    /// in its longest direction. 0 for fewer than two points.
    pub fn main_axis_std(&self) -> f64 {
        if self.count < 2 {
            return 0.0;
        }
        let cov = self.scatter / self.count as f64;
        cov.symmetric_eigenvalues().max().max(0.0).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_spread_joins_sets_across_frames() {
        // 11 points 0.1 m apart along x: variance 0.1 m², std 0.316 m.
        let line: Vec<Vector3<f64>> = (0..11)
            .map(|i| Vector3::new(0.1 * f64::from(i), 0.0, 0.0))
            .collect();
        let whole = PointSpread::of(line.iter().copied());
        assert_eq!(whole.count, 11);
        assert!((whole.main_axis_std() - 0.1 * 10f64.sqrt()).abs() < 1e-12);
        // The two halves, one of them seen from a frame turned and shifted, joined again.
        let frame_from_world =
            Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.3, 0.2, 1.1));
        let first = PointSpread::of(line[..5].iter().copied());
        let second_there = PointSpread::of(
            line[5..]
                .iter()
                .map(|p| frame_from_world * nalgebra::Point3::from(*p))
                .map(|p| p.coords),
        );
        let rejoined = first.joined(&second_there.transformed(&frame_from_world.inverse()));
        assert!((rejoined.main_axis_std() - whole.main_axis_std()).abs() < 1e-9);
        assert!((rejoined.mean - whole.mean).norm() < 1e-9);
        // An even box 1.2 m long: std 1.2 / sqrt(12) along it.
        let wall = PointSpread::uniform_box(50, Vector3::zeros(), Vector3::new(0.0, 1.2, 0.4));
        assert!((wall.main_axis_std() - 1.2 / 12f64.sqrt()).abs() < 1e-12);
        // One point, or none, reaches nowhere.
        assert_eq!(
            PointSpread::of([Vector3::new(1.0, 2.0, 3.0)]).main_axis_std(),
            0.0
        );
        assert_eq!(PointSpread::empty().joined(&PointSpread::empty()).count, 0);
    }

    #[test]
    fn nearest_rank_quantiles() {
        let v: Vec<f64> = (1..=11).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), 6.0);
        assert_eq!(percentile(&v, 0.9), 10.0);
        assert_eq!(percentile(&v, 1.0), 11.0);
        assert!(percentile(&[], 0.5).is_nan());
        let mut shuffled = vec![3.0, 1.0, 2.0];
        assert_eq!(percentile_of(&mut shuffled, 0.5), 2.0);
    }
}
