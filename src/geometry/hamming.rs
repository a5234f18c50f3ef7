//! Hamming distances between 256-bit ORB descriptors and brute-force nearest neighbours.
//!
//! Written here rather than taken from OpenCV's `BFMatcher` because Debian builds OpenCV for an
//! SSE2 baseline, where its Hamming norm counts bits by table lookup (about 10x slower than the
//! `popcnt` instruction). The same code is compiled a second time with `popcnt` and AVX2 enabled
//! and picked at run time when the CPU has them.

/// Bits that differ between two descriptors.
#[inline(always)]
pub fn hamming(a: &[u8; 32], b: &[u8; 32]) -> u32 {
    let word = |d: &[u8; 32], i: usize| {
        let mut w = [0u8; 8];
        w.copy_from_slice(&d[8 * i..8 * i + 8]);
        u64::from_le_bytes(w)
    };
    (0..4).map(|i| (word(a, i) ^ word(b, i)).count_ones()).sum()
}

/// Distances to all of `b` first (a loop the compiler vectorises), then the smallest.
#[inline(always)]
fn nearest_generic(a: &[[u8; 32]], b: &[[u8; 32]]) -> Vec<(usize, usize, u32)> {
    let mut dist = vec![0u32; b.len()];
    a.iter()
        .enumerate()
        .filter_map(|(i, da)| {
            for (d, db) in dist.iter_mut().zip(b) {
                *d = hamming(da, db);
            }
            let (j, d) = dist.iter().enumerate().min_by_key(|(_, d)| **d)?;
            Some((i, j, *d))
        })
        .collect()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt,avx2")]
fn nearest_avx2(a: &[[u8; 32]], b: &[[u8; 32]]) -> Vec<(usize, usize, u32)> {
    nearest_generic(a, b)
}

/// For every descriptor of `a`, its nearest descriptor in `b`: `(index in a, index in b, distance)`.
pub fn nearest_neighbours(a: &[[u8; 32]], b: &[[u8; 32]]) -> Vec<(usize, usize, u32)> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("popcnt") && std::arch::is_x86_feature_detected!("avx2")
    {
        // SAFETY: the CPU supports the features `nearest_avx2` is compiled for (checked above).
        return unsafe { nearest_avx2(a, b) };
    }
    nearest_generic(a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_and_neighbours() {
        let zero = [0u8; 32];
        let mut one = [0u8; 32];
        one[31] = 0b1000_0001;
        let all = [0xFFu8; 32];
        assert_eq!(hamming(&zero, &all), 256);
        assert_eq!(hamming(&zero, &one), 2);
        let nn = nearest_neighbours(&[zero, all], &[all, one]);
        assert_eq!(nn, vec![(0, 1, 2), (1, 0, 0)]);
        assert_eq!(nn, nearest_generic(&[zero, all], &[all, one]));
    }
}
