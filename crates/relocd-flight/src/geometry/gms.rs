//! GMS: grid-based motion statistics (Bian et al., *GMS: Grid-based Motion Statistics for Fast,
//! Ultra-robust Feature Correspondence*, CVPR 2017).
//!
//! Written here because Debian's OpenCV 4.6 lacks `xfeatures2d::matchGMS`. The idea: a true
//! match is surrounded by other true matches that land in the same neighbourhood of the other
//! image, a false one is not. Both images are cut into grids; each cell of A is paired with the
//! cell of B receiving most of its matches, and the pair is kept when the matches of the 3×3
//! neighbourhood that agree with it exceed `threshold_factor * sqrt(mean matches per cell)`.
//! Four half-cell shifts of A's grid soften the cell borders. The rotation variant also tries the
//! eight 45° turns of B's neighbourhood, the scale variant B grids of 1/2, 1/√2, √2 and 2 times
//! the cell count; the variant keeping most matches wins.

/// Cells per side of image A's grid (the paper's 20×20).
const GRID_A: usize = 20;

/// Ratios of B's grid to A's tried by the scale variant, the unscaled one first.
const SCALE_RATIOS: [f64; 5] = [
    1.0,
    0.5,
    std::f64::consts::FRAC_1_SQRT_2,
    std::f64::consts::SQRT_2,
    2.0,
];

/// The outer ring of a 3×3 neighbourhood (row-major indices, centre 4) in clockwise order;
/// an in-plane turn by 45° moves each neighbour one step along it.
const RING: [usize; 8] = [0, 1, 2, 5, 8, 7, 6, 3];

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GmsConfig {
    /// The paper's α: how many standard deviations of chance support a cell pair needs.
    pub threshold_factor: f64,
    pub with_rotation: bool,
    pub with_scale: bool,
}

/// One match between a point of A and a point of B, both in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PointMatch {
    pub a_px: [f32; 2],
    pub b_px: [f32; 2],
}

/// A rectangular grid over an image, in normalised image coordinates.
#[derive(Clone, Copy)]
struct Grid {
    cols: usize,
    rows: usize,
}

impl Grid {
    fn cells(self) -> usize {
        self.cols * self.rows
    }

    /// Cell of a normalised point; `shift` moves the grid by half a cell in x (bit 0) and y
    /// (bit 1), dropping the border cells that the shift leaves only half covered.
    fn cell(self, p: [f64; 2], shift: u8) -> Option<usize> {
        let sx = if shift & 1 != 0 { 0.5 } else { 0.0 };
        let sy = if shift & 2 != 0 { 0.5 } else { 0.0 };
        let x = (p[0] * self.cols as f64 + sx).floor();
        let y = (p[1] * self.rows as f64 + sy).floor();
        let (lo_x, lo_y) = (
            if sx > 0.0 { 1.0 } else { 0.0 },
            if sy > 0.0 { 1.0 } else { 0.0 },
        );
        if x < lo_x || y < lo_y || x >= self.cols as f64 || y >= self.rows as f64 {
            return None;
        }
        Some(x as usize + y as usize * self.cols)
    }

    /// The 3×3 neighbourhood of a cell, row-major, `None` outside the grid.
    fn neighbours(self, cell: usize) -> [Option<usize>; 9] {
        let (cx, cy) = ((cell % self.cols) as isize, (cell / self.cols) as isize);
        let mut out = [None; 9];
        for (k, slot) in out.iter_mut().enumerate() {
            let x = cx + (k % 3) as isize - 1;
            let y = cy + (k / 3) as isize - 1;
            if x >= 0 && y >= 0 && (x as usize) < self.cols && (y as usize) < self.rows {
                *slot = Some(x as usize + y as usize * self.cols);
            }
        }
        out
    }
}

/// For rotation step `r` (of 45°), which neighbour of B's cell corresponds to neighbour `k` of A's.
fn rotation_pattern(r: usize) -> [usize; 9] {
    let mut p = [4; 9];
    for (pos, &k) in RING.iter().enumerate() {
        p[k] = RING[(pos + 8 - r) % 8];
    }
    p
}

/// Match counts between cells of A and cells of B for one grid placement, as compressed rows.
/// Built by two counting passes, with no sort and no allocation per cell: a loop check builds
/// 20 placements (5 grids of B × 4 shifts of A).
struct CellStatistics {
    /// Row `a` is `pairs[start[a]..start[a + 1]]`.
    start: Vec<usize>,
    /// Per row, the distinct cells of B that cell `a` of A sends matches to, with the count;
    /// a handful per cell, so they are scanned, not searched.
    pairs: Vec<(usize, u32)>,
    /// Matches per cell of A.
    per_cell_a: Vec<u32>,
}

impl CellStatistics {
    fn new(cells_a: &[Option<usize>], cells_b: &[Option<usize>], n_cells_a: usize) -> Self {
        let mut per_cell_a = vec![0u32; n_cells_a];
        for (a, b) in cells_a.iter().zip(cells_b) {
            if let (Some(a), Some(_)) = (a, b) {
                per_cell_a[*a] += 1;
            }
        }
        // Each row's B cells, bucketed by the cell of A (a counting sort on A).
        let mut start = Vec::with_capacity(n_cells_a + 1);
        start.push(0usize);
        for &n in &per_cell_a {
            start.push(start[start.len() - 1] + n as usize);
        }
        let mut fill = start.clone();
        let mut bucketed = vec![0usize; start[n_cells_a]];
        for (a, b) in cells_a.iter().zip(cells_b) {
            if let (Some(a), Some(b)) = (a, b) {
                bucketed[fill[*a]] = *b;
                fill[*a] += 1;
            }
        }
        // Then each row's distinct B cells with their counts, in order of first appearance.
        let mut pairs: Vec<(usize, u32)> = Vec::with_capacity(bucketed.len());
        let mut row_start = Vec::with_capacity(n_cells_a + 1);
        row_start.push(0usize);
        for a in 0..n_cells_a {
            let first = pairs.len();
            for &b in &bucketed[start[a]..start[a + 1]] {
                match pairs[first..].iter_mut().find(|(cb, _)| *cb == b) {
                    Some((_, count)) => *count += 1,
                    None => pairs.push((b, 1)),
                }
            }
            row_start.push(pairs.len());
        }
        CellStatistics {
            start: row_start,
            pairs,
            per_cell_a,
        }
    }

    fn row(&self, a: usize) -> &[(usize, u32)] {
        &self.pairs[self.start[a]..self.start[a + 1]]
    }

    /// `counts[k][j]`: the matches from neighbour `k` of a cell of A to neighbour `j` of a cell
    /// of B (3×3 neighbourhoods, row-major). Every rotation's score is a sum over this table,
    /// so the rows are scanned once per cell pairing, not once per rotation.
    fn neighbourhood_counts(
        &self,
        nb_a: &[Option<usize>; 9],
        nb_b: &[Option<usize>; 9],
    ) -> [[u32; 9]; 9] {
        let mut counts = [[0u32; 9]; 9];
        for (k, la) in nb_a.iter().enumerate() {
            let Some(la) = *la else { continue };
            for &(cb, c) in self.row(la) {
                if let Some(j) = nb_b.iter().position(|lb| *lb == Some(cb)) {
                    counts[k][j] = c;
                }
            }
        }
        counts
    }

    /// For each cell of A, the cell of B receiving most of its matches (the lowest-numbered one
    /// on ties).
    fn popular_pairs(&self) -> Vec<Option<usize>> {
        (0..self.per_cell_a.len())
            .map(|a| {
                let mut best: Option<(usize, u32)> = None;
                for &(b, c) in self.row(a) {
                    if best.is_none_or(|(bb, bc)| c > bc || (c == bc && b < bb)) {
                        best = Some((b, c));
                    }
                }
                best.map(|(b, _)| b)
            })
            .collect()
    }

    /// Whether the pairing `a -> b` has enough support in the neighbourhood under rotation
    /// `pattern`; `counts` is their [`CellStatistics::neighbourhood_counts`].
    fn verified(
        &self,
        nb_a: &[Option<usize>; 9],
        nb_b: &[Option<usize>; 9],
        counts: &[[u32; 9]; 9],
        pattern: &[usize; 9],
        factor: f64,
    ) -> bool {
        let (mut score, mut support, mut used) = (0u32, 0u32, 0u32);
        for k in 0..9 {
            if let (Some(la), Some(_)) = (nb_a[k], nb_b[pattern[k]]) {
                score += counts[k][pattern[k]];
                support += self.per_cell_a[la];
                used += 1;
            }
        }
        let threshold = factor * (f64::from(support) / f64::from(used.max(1))).sqrt();
        f64::from(score) >= threshold
    }
}

/// Marks the matches GMS keeps. `size_a`/`size_b` are the image sizes in pixels (width, height).
pub fn filter(
    matches: &[PointMatch],
    size_a: (u32, u32),
    size_b: (u32, u32),
    config: &GmsConfig,
) -> Vec<bool> {
    let norm = |p: [f32; 2], s: (u32, u32)| {
        [
            f64::from(p[0]) / f64::from(s.0.max(1)),
            f64::from(p[1]) / f64::from(s.1.max(1)),
        ]
    };
    let pa: Vec<[f64; 2]> = matches.iter().map(|m| norm(m.a_px, size_a)).collect();
    let pb: Vec<[f64; 2]> = matches.iter().map(|m| norm(m.b_px, size_b)).collect();
    let grid_a = Grid {
        cols: GRID_A,
        rows: GRID_A,
    };
    let cells_a: Vec<Vec<Option<usize>>> = (0..4u8)
        .map(|shift| pa.iter().map(|p| grid_a.cell(*p, shift)).collect())
        .collect();
    let neighbours_a: Vec<[Option<usize>; 9]> =
        (0..grid_a.cells()).map(|c| grid_a.neighbours(c)).collect();
    let scales: &[f64] = if config.with_scale {
        &SCALE_RATIOS
    } else {
        &SCALE_RATIOS[..1]
    };
    let rotations = if config.with_rotation { 8 } else { 1 };
    let patterns: Vec<[usize; 9]> = (0..rotations).map(rotation_pattern).collect();

    let mut best = vec![false; matches.len()];
    let mut best_count = 0usize;
    for &ratio in scales {
        let side = ((GRID_A as f64) * ratio) as usize;
        let grid_b = Grid {
            cols: side,
            rows: side,
        };
        let cells_b: Vec<Option<usize>> = pb.iter().map(|p| grid_b.cell(*p, 0)).collect();
        let mut masks = vec![vec![false; matches.len()]; rotations];
        // Per rotation, the cell of B each cell of A is verified to pair with.
        let mut verified = vec![vec![None; grid_a.cells()]; rotations];
        for shifted in &cells_a {
            let stats = CellStatistics::new(shifted, &cells_b, grid_a.cells());
            for (a, b) in stats.popular_pairs().into_iter().enumerate() {
                let Some(b) = b else {
                    verified.iter_mut().for_each(|v| v[a] = None);
                    continue;
                };
                let (nb_a, nb_b) = (&neighbours_a[a], grid_b.neighbours(b));
                let counts = stats.neighbourhood_counts(nb_a, &nb_b);
                for (v, pattern) in verified.iter_mut().zip(&patterns) {
                    v[a] = stats
                        .verified(nb_a, &nb_b, &counts, pattern, config.threshold_factor)
                        .then_some(b);
                }
            }
            for (mask, verified) in masks.iter_mut().zip(&verified) {
                for (i, keep) in mask.iter_mut().enumerate() {
                    if let (Some(a), Some(b)) = (shifted[i], cells_b[i])
                        && verified[a] == Some(b)
                    {
                        *keep = true;
                    }
                }
            }
        }
        for mask in masks {
            let count = mask.iter().filter(|k| **k).count();
            if count > best_count {
                best_count = count;
                best = mask;
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_patterns_turn_the_ring() {
        assert_eq!(rotation_pattern(0), [0, 1, 2, 3, 4, 5, 6, 7, 8]);
        // One 45° step: top-left takes its neighbour from the left-middle cell, and so on.
        assert_eq!(rotation_pattern(1), [3, 0, 1, 6, 4, 2, 7, 8, 5]);
        assert_eq!(rotation_pattern(4), [8, 7, 6, 5, 4, 3, 2, 1, 0]);
    }

    /// Deterministic pseudo-random numbers in [0, 1).
    fn lcg(state: &mut u64) -> f32 {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*state >> 40) as f32) / (1u64 << 24) as f32
    }

    fn scene(turn_rad: f32, scale: f32) -> (Vec<PointMatch>, usize) {
        let mut s = 7u64;
        let mut m = Vec::new();
        let (c, si) = (turn_rad.cos(), turn_rad.sin());
        // 2000 true matches: a rotation/scale about the image centre.
        for _ in 0..2000 {
            let (x, y) = (lcg(&mut s) * 640.0, lcg(&mut s) * 480.0);
            let (dx, dy) = (x - 320.0, y - 240.0);
            let b = [
                320.0 + scale * (c * dx - si * dy),
                240.0 + scale * (si * dx + c * dy),
            ];
            if b[0] >= 0.0 && b[0] < 640.0 && b[1] >= 0.0 && b[1] < 480.0 {
                m.push(PointMatch {
                    a_px: [x, y],
                    b_px: b,
                });
            }
        }
        let truth = m.len();
        for _ in 0..2000 {
            m.push(PointMatch {
                a_px: [lcg(&mut s) * 640.0, lcg(&mut s) * 480.0],
                b_px: [lcg(&mut s) * 640.0, lcg(&mut s) * 480.0],
            });
        }
        (m, truth)
    }

    fn precision_recall(keep: &[bool], truth: usize) -> (f64, f64) {
        let tp = keep[..truth].iter().filter(|k| **k).count() as f64;
        let fp = keep[truth..].iter().filter(|k| **k).count() as f64;
        (tp / (tp + fp).max(1.0), tp / truth as f64)
    }

    #[test]
    fn keeps_true_and_drops_random_matches() {
        let (m, truth) = scene(0.0, 1.0);
        let cfg = GmsConfig {
            threshold_factor: 6.0,
            with_rotation: false,
            with_scale: false,
        };
        let (p, r) = precision_recall(&filter(&m, (640, 480), (640, 480), &cfg), truth);
        assert!(p > 0.97 && r > 0.9, "precision {p}, recall {r}");
    }

    #[test]
    fn rotation_variant_recovers_a_quarter_turn() {
        let (m, truth) = scene(std::f32::consts::FRAC_PI_2, 0.7);
        let plain = GmsConfig {
            threshold_factor: 6.0,
            with_rotation: false,
            with_scale: false,
        };
        let turned = GmsConfig {
            with_rotation: true,
            with_scale: true,
            ..plain
        };
        let (_, r_plain) = precision_recall(&filter(&m, (640, 480), (640, 480), &plain), truth);
        let (p, r) = precision_recall(&filter(&m, (640, 480), (640, 480), &turned), truth);
        assert!(
            p > 0.95 && r > 0.6,
            "rotation+scale: precision {p}, recall {r}"
        );
        assert!(
            r > r_plain + 0.3,
            "plain recall {r_plain} vs rotation+scale {r}"
        );
    }
}
