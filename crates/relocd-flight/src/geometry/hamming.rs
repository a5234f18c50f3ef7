//! Hamming distances between 256-bit ORB descriptors and brute-force nearest neighbours.
//!
//! Written here rather than taken from OpenCV's `BFMatcher`: Debian builds OpenCV for an SSE2
//! baseline, and its matcher was about ten times slower than this loop with the `popcnt`
//! instruction (docs/deployment.md). The loop is compiled a second time with `popcnt` enabled
//! and picked at run time when the CPU has it.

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

#[inline(always)]
fn words(d: &[u8; 32]) -> [u64; 4] {
    let mut w = [0u64; 4];
    for (k, chunk) in d.chunks_exact(8).enumerate() {
        let mut b = [0u8; 8];
        b.copy_from_slice(chunk);
        w[k] = u64::from_le_bytes(b);
    }
    w
}

/// Plain loops without closures: closures are separate functions that would not inherit the
/// `popcnt` feature of the caller.
#[inline(always)]
fn nearest_generic(a: &[[u8; 32]], b: &[[u8; 32]]) -> Vec<(usize, usize, u32)> {
    let mut wb = Vec::with_capacity(b.len());
    for d in b {
        wb.push(words(d));
    }
    let mut out = Vec::with_capacity(a.len());
    for (i, da) in a.iter().enumerate() {
        let x = words(da);
        let (mut best_j, mut best_d) = (usize::MAX, u32::MAX);
        for (j, y) in wb.iter().enumerate() {
            let d = (x[0] ^ y[0]).count_ones()
                + (x[1] ^ y[1]).count_ones()
                + (x[2] ^ y[2]).count_ones()
                + (x[3] ^ y[3]).count_ones();
            if d < best_d {
                (best_j, best_d) = (j, d);
            }
        }
        if best_j != usize::MAX {
            out.push((i, best_j, best_d));
        }
    }
    out
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
fn nearest_popcnt(a: &[[u8; 32]], b: &[[u8; 32]]) -> Vec<(usize, usize, u32)> {
    nearest_generic(a, b)
}

/// For every descriptor of `a`, its nearest descriptor in `b` (the first on ties):
/// `(index in a, index in b, distance)`.
pub fn nearest_neighbours(a: &[[u8; 32]], b: &[[u8; 32]]) -> Vec<(usize, usize, u32)> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU has the `popcnt` instruction `nearest_popcnt` is compiled for.
        return unsafe { nearest_popcnt(a, b) };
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
