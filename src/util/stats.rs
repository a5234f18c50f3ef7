//! Order statistics of measured figures.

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

#[cfg(test)]
mod tests {
    use super::*;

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
