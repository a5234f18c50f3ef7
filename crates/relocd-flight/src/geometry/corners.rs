//! Sub-pixel keypoints: the Harris maximum near ORB's pixel, then Förstner's corner point.

use super::stereo::GrayView;

/// Harris constant and half window of OpenCV ORB's corner score (`HARRIS_K`, 7×7 block).
const HARRIS_K: f32 = 0.04;

const HARRIS_HALF: i32 = 3;

/// Pixel steps a keypoint may climb towards a higher Harris response before the sub-pixel fit:
/// FAST's corner is not always the Harris maximum, and a fit away from the maximum is no fit.
const CLIMB_STEPS: usize = 2;

/// Side of the gradient patch that covers the 7×7 Harris blocks of a 3×3 neighbourhood.
const PATCH: usize = 2 * HARRIS_HALF as usize + 3;

/// Harris responses of the 3×3 pixels around (`x`, `y`), each over a 7×7 block of
/// central-difference gradients. The nine blocks overlap, so the gradient products are computed
/// once over their 9×9 union and summed per block; `None` where a block leaves the image.
fn harris_3x3(v: GrayView<'_>, x: i32, y: i32) -> Option<[[f32; 3]; 3]> {
    let reach = HARRIS_HALF + 2;
    if x < reach || y < reach || x + reach >= v.width as i32 || y + reach >= v.height as i32 {
        return None;
    }
    let at = |x: i32, y: i32| f32::from(v.data[y as usize * v.width + x as usize]);
    let mut products = [[[0f32; 3]; PATCH]; PATCH];
    let r = HARRIS_HALF + 1;
    for (j, row) in products.iter_mut().enumerate() {
        let py = y - r + j as i32;
        for (i, cell) in row.iter_mut().enumerate() {
            let px = x - r + i as i32;
            let gx = at(px + 1, py) - at(px - 1, py);
            let gy = at(px, py + 1) - at(px, py - 1);
            *cell = [gx * gx, gy * gy, gx * gy];
        }
    }
    // Box sums by rows, then by columns, each window from its neighbour. The products are
    // integers below 2^24 even when summed over a block, so f32 keeps them exact and the result
    // equals the direct sum.
    let side = 2 * HARRIS_HALF as usize + 1;
    let mut by_row = [[[0f32; 3]; 3]; PATCH];
    for (row, sums) in products.iter().zip(by_row.iter_mut()) {
        let mut s = [0f32; 3];
        for p in &row[..side] {
            for c in 0..3 {
                s[c] += p[c];
            }
        }
        sums[0] = s;
        for dx in 1..3 {
            for c in 0..3 {
                s[c] += row[dx + side - 1][c] - row[dx - 1][c];
            }
            sums[dx] = s;
        }
    }
    let mut out = [[0f32; 3]; 3];
    for dx in 0..3 {
        let mut s = [0f32; 3];
        for sums in &by_row[..side] {
            for c in 0..3 {
                s[c] += sums[dx][c];
            }
        }
        for (dy, out_row) in out.iter_mut().enumerate() {
            if dy > 0 {
                for c in 0..3 {
                    s[c] += by_row[dy + side - 1][dx][c] - by_row[dy - 1][dx][c];
                }
            }
            let [xx, yy, xy] = s;
            out_row[dx] = xx * yy - xy * xy - HARRIS_K * (xx + yy) * (xx + yy);
        }
    }
    Some(out)
}

/// The sub-pixel Harris maximum near an integer keypoint of a level image: climb to the
/// locally highest response, then fit a parabola along each axis. `None` when no maximum is
/// reached within [`CLIMB_STEPS`] or the window leaves the image.
///
/// ORB's keypoints lie on the level's pixel grid, so a feature moving by a fraction of a pixel
/// between two views moves its keypoint by 0 or 1 level pixels (up to 3.6 px at level 7): on a
/// flat wall seen under a small motion every keypoint rounds the same way, an error that does
/// not average out over many matches. The Harris maximum moves with the image content.
pub(super) fn harris_maximum(v: GrayView<'_>, p: [f32; 2]) -> Option<[f32; 2]> {
    let (mut x, mut y) = (p[0].round() as i32, p[1].round() as i32);
    for _ in 0..=CLIMB_STEPS {
        let r = harris_3x3(v, x, y)?;
        let mut best = (1usize, 1usize);
        for (dy, row) in r.iter().enumerate() {
            for (dx, cell) in row.iter().enumerate() {
                if *cell > r[best.0][best.1] {
                    best = (dy, dx);
                }
            }
        }
        if best == (1, 1) {
            // Vertex of the parabola through (-1, m), (0, c), (1, p); within ±½ because c is
            // the largest of the three.
            let vertex = |m: f32, c: f32, p: f32| {
                let curvature = m - 2.0 * c + p;
                if curvature < 0.0 {
                    0.5 * (m - p) / curvature
                } else {
                    0.0
                }
            };
            return Some([
                x as f32 + vertex(r[1][0], r[1][1], r[1][2]),
                y as f32 + vertex(r[0][1], r[1][1], r[2][1]),
            ]);
        }
        x += best.1 as i32 - 1;
        y += best.0 as i32 - 1;
    }
    None
}

/// Half side of the corner-point window (7×7, the Harris block) and how far (level px) the
/// corner point may lie from the Harris maximum before it is not trusted.
const CORNER_HALF: i32 = HARRIS_HALF;

const CORNER_SIDE: usize = 2 * CORNER_HALF as usize + 1;

const CORNER_MAX_MOVE_PX: f32 = 1.5;

/// The refinement stops after this many iterations or a step below this (level px). Fewer
/// iterations gave the same loop-pair errors but verified an oblique revisit later
/// (`tests/integration/viewpoint.rs`; docs/deployment.md).
const CORNER_ITERATIONS: usize = 8;

const CORNER_EPS_PX: f32 = 0.01;

/// Moves each point of one level image to its corner point (Förstner's: the least-squares
/// point that the image gradients around it point at). The Harris maximum depends on how the
/// square window lies over the texture, which changes when a surface is seen from another
/// angle; where two edges meet, the corner point stays on the junction, because perspective
/// keeps the edges straight, and on rendered wall pairs the worst PnP error drops
/// (`tests/integration/synthetic.rs`; figures in docs/deployment.md). Points near the border,
/// or whose corner point lies more than [`CORNER_MAX_MOVE_PX`] away, keep their Harris position. That bound also drops the corner
/// point of a sharp, high-contrast corner, whose Harris maximum lies a few pixels inside it;
/// allowing 3 px, or starting from ORB's pixel instead of the Harris maximum, both measured
/// worse on the rendered pairs, whose corners are mostly photograph texture.
pub(super) fn corner_points(v: GrayView<'_>, points: &mut [[f32; 2]]) {
    // Window weights exp(−(d / half)²) along each axis, as OpenCV's `cornerSubPix` weighs
    // its window (the method this replaces: same sums, no allocation per point).
    let axis: [f32; CORNER_SIDE] = std::array::from_fn(|i| {
        let d = (i as f32 - CORNER_HALF as f32) / CORNER_HALF as f32;
        (-d * d).exp()
    });
    let weight: [[f32; CORNER_SIDE]; CORNER_SIDE] =
        std::array::from_fn(|j| std::array::from_fn(|i| axis[j] * axis[i]));
    for p in points.iter_mut() {
        if let Some(c) = corner_point(v, *p, &weight)
            && (c[0] - p[0]).hypot(c[1] - p[1]) <= CORNER_MAX_MOVE_PX
        {
            *p = c;
        }
    }
}

/// The corner point near `start`: each iteration samples the window around the current point
/// bilinearly, and solves `(Σ w g gᵀ) c = Σ w g gᵀ q` over its pixels `q` with central-difference
/// gradients `g`. `None` where the window leaves the image or holds no corner (a flat or
/// single-edge patch, whose system is singular).
fn corner_point(
    v: GrayView<'_>,
    start: [f32; 2],
    weight: &[[f32; CORNER_SIDE]; CORNER_SIDE],
) -> Option<[f32; 2]> {
    // The sampled patch: the window plus one pixel each side for the gradients.
    const SIDE: usize = CORNER_SIDE + 2;
    let reach = (CORNER_HALF + 2) as f32;
    let (w, h) = (v.width as f32, v.height as f32);
    let mut c = start;
    for _ in 0..CORNER_ITERATIONS {
        if !(c[0] >= reach && c[1] >= reach && c[0] < w - reach - 1.0 && c[1] < h - reach - 1.0) {
            return None;
        }
        let (x0, y0) = (c[0].floor(), c[1].floor());
        let (fx, fy) = (c[0] - x0, c[1] - y0);
        let r = CORNER_HALF as usize + 1;
        let (left, top) = (x0 as usize - r, y0 as usize - r);
        // Bilinear sampling as two passes: along the rows, then down the columns.
        let mut along = [[0f32; SIDE]; SIDE + 1];
        for (j, out) in along.iter_mut().enumerate() {
            let start = (top + j) * v.width + left;
            let src = &v.data[start..start + SIDE + 1];
            for (o, pair) in out.iter_mut().zip(src.windows(2)) {
                *o = (1.0 - fx) * f32::from(pair[0]) + fx * f32::from(pair[1]);
            }
        }
        let mut patch = [[0f32; SIDE]; SIDE];
        for (j, out) in patch.iter_mut().enumerate() {
            for (i, o) in out.iter_mut().enumerate() {
                *o = (1.0 - fy) * along[j][i] + fy * along[j + 1][i];
            }
        }
        let (mut gxx, mut gxy, mut gyy, mut bx, mut by) = (0f32, 0f32, 0f32, 0f32, 0f32);
        for j in 1..=CORNER_SIDE {
            let qy = j as f32 - r as f32;
            let (up, row, down) = (&patch[j - 1], &patch[j], &patch[j + 1]);
            for i in 1..=CORNER_SIDE {
                let qx = i as f32 - r as f32;
                let m = weight[j - 1][i - 1];
                let gx = row[i + 1] - row[i - 1];
                let gy = down[i] - up[i];
                let (xx, xy, yy) = (m * gx * gx, m * gx * gy, m * gy * gy);
                gxx += xx;
                gxy += xy;
                gyy += yy;
                bx += xx * qx + xy * qy;
                by += xy * qx + yy * qy;
            }
        }
        let det = gxx * gyy - gxy * gxy;
        let tiny = f32::EPSILON * (gxx + gyy) * (gxx + gyy);
        if det.is_nan() || det.abs() <= tiny {
            return None;
        }
        // The solution is relative to the window's centre, the current point.
        let step = [(gyy * bx - gxy * by) / det, (gxx * by - gxy * bx) / det];
        c = [c[0] + step[0], c[1] + step[1]];
        if step[0] * step[0] + step[1] * step[1] < CORNER_EPS_PX * CORNER_EPS_PX {
            break;
        }
    }
    Some(c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::stereo::gray_view;
    use opencv::core::{Mat, Vector};
    use opencv::prelude::*;

    /// A bright quadrant under an affine warp (a frame corner seen at an angle), box-filtered
    /// over each pixel by 8×8 supersampling. Returns the image, its side and the junction (px).
    fn warped_corner() -> (Vec<u8>, usize, [f32; 2]) {
        let side = 64usize;
        let junction = [31.3f64, 30.6f64];
        // Image → pattern coordinates: foreshortened along x and sheared.
        let (a, b, c, d) = (0.9, 0.15, -0.05, 1.0);
        let mut img = vec![0u8; side * side];
        for y in 0..side {
            for x in 0..side {
                let mut bright = 0u32;
                for sy in 0..8 {
                    for sx in 0..8 {
                        let px = x as f64 - 0.5 + (f64::from(sx) + 0.5) / 8.0 - junction[0];
                        let py = y as f64 - 0.5 + (f64::from(sy) + 0.5) / 8.0 - junction[1];
                        if a * px + b * py > 0.0 && c * px + d * py > 0.0 {
                            bright += 1;
                        }
                    }
                }
                img[y * side + x] = (40.0 + 160.0 * f64::from(bright) / 64.0).round() as u8;
            }
        }
        (img, side, [junction[0] as f32, junction[1] as f32])
    }

    #[test]
    fn harris_box_sums_equal_the_direct_sums() {
        let (w, h) = (40usize, 30usize);
        let mut rng = relocd_core::util::rng::SimRng::new(11);
        let data: Vec<u8> = (0..w * h).map(|_| rng.index(256) as u8).collect();
        let v = GrayView {
            data: &data,
            width: w,
            height: h,
        };
        let at = |x: i32, y: i32| f32::from(data[y as usize * w + x as usize]);
        for (x, y) in [(6, 6), (20, 15), (33, 23)] {
            let fast = harris_3x3(v, x, y).unwrap();
            for dy in 0..3 {
                for dx in 0..3 {
                    let (cx, cy) = (x + dx - 1, y + dy - 1);
                    let (mut xx, mut yy, mut xy) = (0f32, 0f32, 0f32);
                    for py in cy - HARRIS_HALF..=cy + HARRIS_HALF {
                        for px in cx - HARRIS_HALF..=cx + HARRIS_HALF {
                            let gx = at(px + 1, py) - at(px - 1, py);
                            let gy = at(px, py + 1) - at(px, py - 1);
                            xx += gx * gx;
                            yy += gy * gy;
                            xy += gx * gy;
                        }
                    }
                    let direct = xx * yy - xy * xy - HARRIS_K * (xx + yy) * (xx + yy);
                    assert_eq!(fast[dy as usize][dx as usize], direct, "({cx}, {cy})");
                }
            }
        }
    }

    /// The refinement gives OpenCV's `cornerSubPix` points (same window, weights, iterations
    /// and stop), near the corners of rectangles at sub-pixel places.
    #[test]
    fn corner_points_equal_opencv_corner_sub_pix() {
        let (w, h) = (96usize, 72usize);
        let mut rng = relocd_core::util::rng::SimRng::new(5);
        // Rectangles (x0, y0, x1, y1, grey), drawn with 4×4 supersampling.
        // One per 24×24 cell, so that no rectangle hides another's corner.
        let rects: Vec<([f32; 4], f32)> = (0..12)
            .map(|i| {
                let (x, y) = (
                    (i % 4) as f32 * 24.0 + 6.0 + rng.index(40) as f32 / 10.0,
                    (i / 4) as f32 * 24.0 + 6.0 + rng.index(40) as f32 / 10.0,
                );
                let (dx, dy) = (
                    8.0 + rng.index(40) as f32 / 10.0,
                    8.0 + rng.index(40) as f32 / 10.0,
                );
                ([x, y, x + dx, y + dy], 40.0 + rng.index(180) as f32)
            })
            .collect();
        let mut pixels = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut sum = 0.0;
                for sy in 0..4 {
                    for sx in 0..4 {
                        let (px, py) = (
                            x as f32 - 0.375 + sx as f32 / 4.0,
                            y as f32 - 0.375 + sy as f32 / 4.0,
                        );
                        let mut grey = 128.0;
                        for (r, g) in &rects {
                            if px >= r[0] && px < r[2] && py >= r[1] && py < r[3] {
                                grey = *g;
                            }
                        }
                        sum += grey;
                    }
                }
                pixels[y * w + x] = (sum / 16.0).round() as u8;
            }
        }
        let img = Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, &pixels)
            .and_then(|m| m.try_clone())
            .unwrap_or_default();
        let view = gray_view(&img).unwrap();
        // Within a pixel of each rectangle's top-left corner, as a FAST corner is.
        let starts: Vec<[f32; 2]> = rects
            .iter()
            .map(|(r, _)| [r[0] + 0.6, r[1] - 0.7])
            .collect();
        let mut ours = starts.clone();
        corner_points(view, &mut ours);
        let mut theirs: Vector<opencv::core::Point2f> = starts
            .iter()
            .map(|p| opencv::core::Point2f::new(p[0], p[1]))
            .collect();
        let criteria = opencv::core::TermCriteria::new(
            opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
            CORNER_ITERATIONS as i32,
            f64::from(CORNER_EPS_PX),
        )
        .unwrap();
        opencv::imgproc::corner_sub_pix(
            &img,
            &mut theirs,
            opencv::core::Size::new(CORNER_HALF, CORNER_HALF),
            opencv::core::Size::new(-1, -1),
            criteria,
        )
        .unwrap();
        let mut moved = 0;
        for ((s, o), t) in starts.iter().zip(&ours).zip(theirs.iter()) {
            let t = if (t.x - s[0]).hypot(t.y - s[1]) <= CORNER_MAX_MOVE_PX {
                [t.x, t.y]
            } else {
                *s
            };
            assert!(
                (o[0] - t[0]).hypot(o[1] - t[1]) < 0.01,
                "from {s:?}: ours {o:?}, OpenCV {t:?}"
            );
            moved += usize::from(o != s);
        }
        assert!(moved >= 10, "only {moved} of {} points moved", starts.len());
    }

    #[test]
    fn corner_point_lands_on_a_warped_junction() {
        let (img, side, truth) = warped_corner();
        let view = GrayView {
            data: &img,
            width: side,
            height: side,
        };
        let off = |p: [f32; 2]| (p[0] - truth[0]).hypot(p[1] - truth[1]);
        // Starts within a pixel of the junction, as a FAST corner is. Measured: 0.20 px off from
        // both.
        for start in [[31.0, 31.0], [32.0, 30.0]] {
            let mut points = [start];
            corner_points(view, &mut points);
            assert!(
                off(points[0]) < 0.25,
                "from {start:?}: corner point {:?}, junction {truth:?}",
                points[0]
            );
        }
        // The Harris maximum of the same corner sits well inside the bright wedge (2.9 px off).
        let harris = harris_maximum(view, [31.0, 31.0]).unwrap_or([31.0, 31.0]);
        assert!(off(harris) > 1.0, "Harris maximum {harris:?}");
    }
}
