//! Depth of left-image features from a rectified stereo pair.
//!
//! Each left ORB keypoint is matched to the right keypoints lying on (nearly) the same rectified
//! row with a plausible disparity, by Hamming distance; the disparity is then refined to a
//! fraction of a pixel by matching an image patch along the row (sum of absolute differences,
//! parabola through the three best costs), the scheme ORB-SLAM2 uses (Mur-Artal & Tardós, T-RO
//! 2017). Matches whose patch cost is far above the typical one are dropped as outliers.

use opencv::core::Mat;
use opencv::prelude::*;

use super::hamming::hamming;
use super::{GeometryError, cv_err};

/// A keypoint as the stereo matcher needs it.
#[derive(Clone, Copy, Debug)]
pub struct StereoKeypoint {
    pub x_px: f32,
    pub y_px: f32,
    /// ORB pyramid level the keypoint was found on.
    pub octave: i32,
}

#[derive(Clone, Copy, Debug)]
pub struct StereoConfig {
    /// Row tolerance at pyramid level 0 (grows with the level's scale).
    pub max_row_diff_px: f32,
    pub max_hamming: u32,
    pub min_disparity_px: f32,
    pub max_disparity_px: f32,
    /// ORB's pyramid scale factor.
    pub pyramid_scale: f32,
}

/// A rectified mono8 image borrowed as rows of bytes.
#[derive(Clone, Copy)]
pub struct GrayView<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
}

/// A view of a mono8 matrix (the rectified images and their pyramid levels).
pub(super) fn gray_view(m: &Mat) -> Result<GrayView<'_>, GeometryError> {
    Ok(GrayView {
        data: m
            .data_bytes()
            .map_err(cv_err("reading the rectified image"))?,
        width: m.cols().max(0) as usize,
        height: m.rows().max(0) as usize,
    })
}

/// Half the side of the refinement patch (11×11 pixels).
const PATCH_HALF: i32 = 5;
/// How far (px) the patch search goes either side of the descriptor match.
const SEARCH_HALF: i32 = 5;

/// `len` pixels of row `y` of `v` starting at column `x0` (the caller keeps them inside).
fn patch_row(v: GrayView<'_>, x0: i32, y: i32, len: usize) -> &[u8] {
    let start = y as usize * v.width + x0 as usize;
    &v.data[start..start + len]
}

/// Mean-removed sum of absolute differences between the patch of `left` centred on `(xl, y)`
/// and the patch of `right` centred on `(xr, y)`; `None` when a patch leaves the image.
fn patch_cost(left: GrayView<'_>, right: GrayView<'_>, xl: i32, xr: i32, y: i32) -> Option<u32> {
    let h = PATCH_HALF;
    let inside = |v: GrayView<'_>, x: i32| {
        x - h >= 0 && (x + h) < v.width as i32 && y - h >= 0 && (y + h) < v.height as i32
    };
    if !inside(left, xl) || !inside(right, xr) {
        return None;
    }
    let side = (2 * h + 1) as usize;
    let (mut sum_l, mut sum_r) = (0i32, 0i32);
    for dy in -h..=h {
        sum_l += patch_row(left, xl - h, y + dy, side)
            .iter()
            .map(|p| i32::from(*p))
            .sum::<i32>();
        sum_r += patch_row(right, xr - h, y + dy, side)
            .iter()
            .map(|p| i32::from(*p))
            .sum::<i32>();
    }
    let n = (2 * h + 1) * (2 * h + 1);
    let offset = (sum_l - sum_r) / n;
    let mut cost = 0u32;
    for dy in -h..=h {
        for (a, b) in
            patch_row(left, xl - h, y + dy, side)
                .iter()
                .zip(patch_row(right, xr - h, y + dy, side))
        {
            cost += (i32::from(*a) - i32::from(*b) - offset).unsigned_abs();
        }
    }
    Some(cost)
}

/// Gauss–Newton steps of [`align_along_row`]; it converges in two or three.
const ALIGN_STEPS: usize = 6;
/// Step (px) below which the alignment has converged.
const ALIGN_CONVERGED_PX: f32 = 1e-3;

/// The sub-pixel column of the right patch that matches the left patch centred on (`xl`, `y`):
/// Gauss–Newton on the mean-removed squared difference, the right image interpolated linearly
/// along the row, starting at `xr` (the parabola through the three best SAD costs). `None` when
/// the patch leaves the image or the alignment moves more than a pixel from its start.
///
/// A parabola through SAD costs is biased towards whole pixels by up to about 0.1 px ("pixel
/// locking"); on a surface seen at one depth every point has the same fractional disparity,
/// so the bias does not average out and warps the stereo points.
fn align_along_row(
    left: GrayView<'_>,
    right: GrayView<'_>,
    xl: i32,
    y: i32,
    xr: f32,
) -> Option<f32> {
    let h = PATCH_HALF;
    let side = (2 * h + 1) as usize;
    let n = (side * side) as f32;
    let start = xr;
    let mut xr = xr;
    for _ in 0..ALIGN_STEPS {
        let x0 = xr.floor() as i32;
        let f = xr - x0 as f32;
        if xl - h < 0
            || x0 - h < 0
            || x0 + h + 1 >= right.width as i32
            || xl + h >= left.width as i32
            || y - h < 0
            || y + h >= left.height as i32
        {
            return None;
        }
        // e(xr) = L − R(xr) and its derivative g = −dR/dxr, both mean-removed per patch.
        let (mut se, mut sg, mut sgg, mut seg) = (0f32, 0f32, 0f32, 0f32);
        for dy in -h..=h {
            let l = patch_row(left, xl - h, y + dy, side);
            let r = patch_row(right, x0 - h, y + dy, side + 1);
            for (i, lv) in l.iter().enumerate() {
                let (ra, rb) = (f32::from(r[i]), f32::from(r[i + 1]));
                let e = f32::from(*lv) - (ra + (rb - ra) * f);
                let g = rb - ra;
                se += e;
                sg += g;
                sgg += g * g;
                seg += e * g;
            }
        }
        let var_g = sgg - sg * sg / n;
        if var_g <= f32::EPSILON {
            return None;
        }
        // Minimise Σ (e' − g'·step)², e' and g' mean-removed: R moves by g·step.
        let step = (seg - se * sg / n) / var_g;
        xr += step;
        if (xr - start).abs() > 1.0 {
            return None;
        }
        if step.abs() < ALIGN_CONVERGED_PX {
            break;
        }
    }
    Some(xr)
}

/// Disparity (px) of each left keypoint, `None` where no reliable right match exists.
pub fn disparities(
    left: GrayView<'_>,
    right: GrayView<'_>,
    left_kps: &[StereoKeypoint],
    left_desc: &[[u8; 32]],
    right_kps: &[StereoKeypoint],
    right_desc: &[[u8; 32]],
    cfg: &StereoConfig,
) -> Vec<Option<f32>> {
    let scale = |octave: i32| cfg.pyramid_scale.powi(octave.clamp(0, 16));
    // Right keypoints listed under every row they may match.
    let mut rows: Vec<Vec<usize>> = vec![Vec::new(); right.height];
    for (i, kp) in right_kps.iter().enumerate() {
        let band = cfg.max_row_diff_px * scale(kp.octave);
        let lo = (kp.y_px - band).floor().max(0.0) as usize;
        let hi = ((kp.y_px + band).ceil().max(0.0) as usize).min(right.height.saturating_sub(1));
        for row in rows.iter_mut().take(hi + 1).skip(lo) {
            row.push(i);
        }
    }
    let mut found: Vec<Option<(f32, u32)>> = vec![None; left_kps.len()];
    for (i, kp) in left_kps.iter().enumerate() {
        let y = kp.y_px.round();
        if y < 0.0 || y as usize >= rows.len() {
            continue;
        }
        let mut best: Option<(usize, u32)> = None;
        for &j in &rows[y as usize] {
            let r = &right_kps[j];
            let d = kp.x_px - r.x_px;
            if d < cfg.min_disparity_px
                || d > cfg.max_disparity_px
                || (r.octave - kp.octave).abs() > 1
            {
                continue;
            }
            let dist = hamming(&left_desc[i], &right_desc[j]);
            if dist <= cfg.max_hamming && best.is_none_or(|(_, bd)| dist < bd) {
                best = Some((j, dist));
            }
        }
        let Some((j, _)) = best else { continue };
        // Patch search around the descriptor match, at pyramid level 0.
        let xr0 = right_kps[j].x_px.round() as i32;
        found[i] = match_along_row(
            left,
            right,
            [kp.x_px.round() as i32, y as i32],
            xr0 - SEARCH_HALF..=xr0 + SEARCH_HALF,
            cfg,
        );
    }
    drop_outliers(found)
}

/// Disparity (px) of each left pixel found by a patch search over the whole disparity range
/// alone, with no descriptor to pick the start: for points whose left descriptor does not
/// describe the right image (those of a turned view). The best patch must beat every other
/// one more than [`SEARCH_HALF`] px away by [`UNIQUE_RATIO`], or a repeated texture could
/// give any of its repeats.
pub fn disparities_by_search(
    left: GrayView<'_>,
    right: GrayView<'_>,
    pixels: &[[f32; 2]],
    cfg: &StereoConfig,
) -> Vec<Option<f32>> {
    let found = pixels
        .iter()
        .map(|p| {
            let (xl, y) = (p[0].round() as i32, p[1].round() as i32);
            let lo = xl - cfg.max_disparity_px.floor() as i32;
            let hi = xl - cfg.min_disparity_px.ceil() as i32;
            let costs: Vec<(i32, u32)> = (lo..=hi)
                .filter_map(|xr| patch_cost(left, right, xl, xr, y).map(|c| (xr, c)))
                .collect();
            let &(best_xr, best) = costs.iter().min_by_key(|(_, c)| *c)?;
            let rival = costs
                .iter()
                .filter(|(xr, _)| (xr - best_xr).abs() > SEARCH_HALF)
                .map(|(_, c)| *c)
                .min();
            if rival.is_some_and(|r| (r as f32) <= UNIQUE_RATIO * best as f32) {
                return None;
            }
            match_along_row(
                left,
                right,
                [xl, y],
                best_xr - SEARCH_HALF..=best_xr + SEARCH_HALF,
                cfg,
            )
        })
        .collect();
    drop_outliers(found)
}

/// How much better than any other the best patch of [`disparities_by_search`] must be.
const UNIQUE_RATIO: f32 = 1.3;

/// The disparity of the left patch at `left_px` against right columns `xr`: the least patch
/// cost, refined to sub-pixel (parabola, then [`align_along_row`]), with its cost. `None` when
/// the minimum lies on the range's border or the refinement fails.
fn match_along_row(
    left: GrayView<'_>,
    right: GrayView<'_>,
    left_px: [i32; 2],
    xr: std::ops::RangeInclusive<i32>,
    cfg: &StereoConfig,
) -> Option<(f32, u32)> {
    let [xl, yl] = left_px;
    let x0 = *xr.start();
    let costs: Vec<Option<u32>> = xr.map(|x| patch_cost(left, right, xl, x, yl)).collect();
    let (k, c0) = costs
        .iter()
        .enumerate()
        .filter_map(|(k, c)| c.map(|c| (k, c)))
        .min_by_key(|(_, c)| *c)?;
    // A minimum at the search border is not a minimum.
    if k == 0 || k + 1 == costs.len() {
        return None;
    }
    let (cm, cp) = (costs[k - 1]?, costs[k + 1]?);
    let (cm, c0f, cp) = (cm as f32, c0 as f32, cp as f32);
    let denom = 2.0 * (cm + cp - 2.0 * c0f);
    let delta = if denom > 0.0 { (cm - cp) / denom } else { 0.0 };
    if delta.abs() > 1.0 {
        return None;
    }
    let xr = align_along_row(left, right, xl, yl, (x0 + k as i32) as f32 + delta)?;
    let disparity = xl as f32 - xr;
    (disparity >= cfg.min_disparity_px && disparity <= cfg.max_disparity_px)
        .then_some((disparity, c0))
}

/// Drops matches whose patch cost lies far above the median of all of them.
fn drop_outliers(found: Vec<Option<(f32, u32)>>) -> Vec<Option<f32>> {
    let mut costs: Vec<u32> = found.iter().flatten().map(|(_, c)| *c).collect();
    if costs.is_empty() {
        return vec![None; found.len()];
    }
    let mid = costs.len() / 2;
    let median = *costs.select_nth_unstable(mid).1 as f32;
    let limit = 2.1 * median.max(1.0);
    found
        .into_iter()
        .map(|f| f.and_then(|(d, c)| ((c as f32) <= limit).then_some(d)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use relocd_core::util::rng::SimRng;

    const W: usize = 200;
    const H: usize = 60;

    fn noise(seed: u64, n: usize) -> Vec<u8> {
        let mut rng = SimRng::new(seed);
        (0..n).map(|_| (rng.uniform() * 255.0) as u8).collect()
    }

    fn view(d: &[u8]) -> GrayView<'_> {
        GrayView {
            data: d,
            width: W,
            height: H,
        }
    }

    #[test]
    fn patch_search_finds_the_disparity_and_refuses_a_repeated_texture() {
        let cfg = StereoConfig {
            max_row_diff_px: 1.0,
            max_hamming: 50,
            min_disparity_px: 2.0,
            max_disparity_px: 60.0,
            pyramid_scale: 1.2,
        };
        // A fronto-parallel wall: the right image is the left one shifted by 17 px.
        let left = noise(5, W * H);
        let right: Vec<u8> = (0..W * H)
            .map(|i| if i % W + 17 < W { left[i + 17] } else { 0 })
            .collect();
        let found = disparities_by_search(
            view(&left),
            view(&right),
            &[[120.0, 30.0], [90.0, 20.0]],
            &cfg,
        );
        assert!(
            found
                .iter()
                .all(|d| d.is_some_and(|d| (d - 17.0).abs() < 0.05)),
            "{found:?}"
        );
        // A texture repeating every 12 px along the row matches in several places: no depth.
        let tile = noise(9, 12 * H);
        let stripes: Vec<u8> = (0..W * H)
            .map(|i| tile[(i / W) * 12 + i % W % 12])
            .collect();
        let repeated =
            disparities_by_search(view(&stripes), view(&stripes), &[[120.0, 30.0]], &cfg);
        assert_eq!(repeated, vec![None]);
    }
}
