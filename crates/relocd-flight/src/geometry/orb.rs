//! ORB level by level over relocd's own pyramid (bit-identical to OpenCV's multi-level ORB),
//! with each keypoint placed at full resolution on its level's pixel grid, or sub-pixel
//! ([`super::corners`]).

use opencv::core::{KeyPoint, Mat, Ptr, Vector};
use opencv::features2d::ORB;
use opencv::prelude::*;

use super::corners::{corner_points, harris_maximum};
use super::stereo::{StereoKeypoint, gray_view};
use super::{GeometryError, cv_err};
use relocd_core::params::GeometryParams;

/// ORB's pyramid scale factor (OpenCV's default); the levels are `geometry.orb_levels`.
pub(super) const ORB_SCALE: f32 = 1.2;

/// FAST threshold of ORB's detector (OpenCV's default).
pub const ORB_FAST_THRESHOLD: i32 = 20;

/// OpenCV's ORB run on each level of a pyramid that relocd builds, one single-level detector
/// per level with the share of the features OpenCV's own multi-level ORB gives that level. The
/// keypoints and descriptors are the multi-level ORB's
/// (`per_level_orb_equals_opencv_multi_level`), and the keypoint placement searches on the
/// same level images instead of building the pyramid a second time (docs/deployment.md).
pub(super) struct OrbLevels {
    /// Index: the octave.
    pub(super) detectors: Vec<Ptr<ORB>>,
}

/// OpenCV ORB's split of `features` over `levels` (`computeKeyPoints` in orb.cpp): a geometric
/// series with ratio 1/1.2 rounded per level, the last level taking what is left.
fn features_per_level(features: u32, levels: u32) -> Vec<i32> {
    let factor = 1.0 / ORB_SCALE;
    let nfeatures = features as i32;
    let mut desired =
        nfeatures as f32 * (1.0 - factor) / (1.0 - f64::from(factor).powi(levels as i32) as f32);
    let mut out = Vec::with_capacity(levels as usize);
    let mut sum = 0;
    for _ in 1..levels {
        let n = desired.round_ties_even() as i32;
        out.push(n);
        sum += n;
        desired *= factor;
    }
    out.push((nfeatures - sum).max(0));
    out
}

fn orb_detector(features: i32, levels: i32) -> Result<Ptr<ORB>, GeometryError> {
    ORB::create(
        features,
        ORB_SCALE,
        levels,
        31,
        0,
        2,
        opencv::features2d::ORB_ScoreType::HARRIS_SCORE,
        31,
        ORB_FAST_THRESHOLD,
    )
    .map_err(cv_err("creating the ORB detector"))
}

pub(super) fn make_orb(params: &GeometryParams) -> Result<OrbLevels, GeometryError> {
    let detectors = features_per_level(params.orb_features, params.orb_levels)
        .into_iter()
        .map(|n| orb_detector(n, 1))
        .collect::<Result<_, _>>()?;
    Ok(OrbLevels { detectors })
}

/// The images ORB detects in, levels 1 to `top`: level `k` is `cvRound(size / 1.2^k)` pixels,
/// resized from level `k − 1` with OpenCV's bit-exact bilinear interpolation, as OpenCV's
/// multi-level ORB builds them. Level 0 is the image.
pub fn orb_pyramid(img: &Mat, top: i32) -> Result<Vec<Mat>, GeometryError> {
    let mut levels: Vec<Mat> = Vec::with_capacity(top.max(0) as usize);
    for k in 1..=top {
        let scale = orb_level_scale(k);
        let size =
            opencv::core::Size::new(level_px(img.cols(), scale), level_px(img.rows(), scale));
        let mut next = Mat::default();
        opencv::imgproc::resize(
            levels.last().unwrap_or(img),
            &mut next,
            size,
            0.0,
            0.0,
            opencv::imgproc::INTER_LINEAR_EXACT,
        )
        .map_err(cv_err("building the ORB pyramid"))?;
        levels.push(next);
    }
    Ok(levels)
}

/// Pixels of a level at `scale` along an axis of `full_px`, as OpenCV's ORB sizes it.
fn level_px(full_px: i32, scale: f32) -> i32 {
    (full_px as f32 * (1.0 / scale)).round() as i32
}

/// OpenCV's `getScale`: `pow(scaleFactor, level)` in double precision, stored as float.
fn orb_level_scale(octave: i32) -> f32 {
    f64::from(ORB_SCALE).powi(octave) as f32
}

/// How keypoints are placed at full resolution.
#[derive(Clone, Copy, PartialEq)]
pub(super) enum Placement {
    /// The keypoint's level pixel (centre-aligned to level 0), with no search.
    Grid,
    /// The sub-pixel Harris maximum on the keypoint's level, then the corner point.
    CornerPoint,
}

/// Full-resolution positions of one level's ORB keypoints (level pixels `points`), placed on
/// the level image as `placement` says (see [`harris_maximum`] and [`corner_points`]).
///
/// The level pixel `p` is centred on `(p + ½) · size / level_size − ½` of the full image
/// (centre-aligned resizing). OpenCV's ORB reports `p · 1.2^octave` instead, which puts pixel
/// centres on the wrong grid: about 1.3 px off at level 7 towards the image origin, by an
/// amount that depends on the level, which biases poses from keypoints matched across levels
/// (a viewpoint moving closer or further).
fn level0_positions(
    level: &Mat,
    octave: i32,
    full: (i32, i32),
    mut points: Vec<[f32; 2]>,
    placement: Placement,
) -> Result<Vec<[f32; 2]>, GeometryError> {
    if placement == Placement::CornerPoint {
        let view = gray_view(level)?;
        for p in &mut points {
            *p = harris_maximum(view, *p).unwrap_or(*p);
        }
        corner_points(view, &mut points);
    }
    let scale = orb_level_scale(octave);
    let axis = |p: f32, full_px: i32| {
        (p + 0.5) * (full_px as f32 / level_px(full_px, scale).max(1) as f32) - 0.5
    };
    Ok(points
        .into_iter()
        .map(|[x, y]| [axis(x, full.0), axis(y, full.1)])
        .collect())
}

/// Level `octave` of `img`'s pyramid, whose levels 1 and up are `pyramid`.
pub fn pyramid_level<'a>(img: &'a Mat, pyramid: &'a [Mat], octave: usize) -> &'a Mat {
    match octave.checked_sub(1) {
        Some(k) => pyramid.get(k).unwrap_or(img),
        None => img,
    }
}

/// ORB's output on one pyramid level, in that level's pixels.
pub(super) struct LevelFeatures {
    octave: i32,
    keypoints: Vector<KeyPoint>,
    descriptors: Vec<[u8; 32]>,
}

impl OrbLevels {
    /// ORB on each level of `img`'s pyramid; also returns the pyramid (levels 1 and up).
    fn run(&mut self, img: &Mat) -> Result<(Vec<Mat>, Vec<LevelFeatures>), GeometryError> {
        let pyramid = orb_pyramid(img, self.detectors.len() as i32 - 1)?;
        let mut levels = Vec::with_capacity(self.detectors.len());
        for (octave, detector) in self.detectors.iter_mut().enumerate() {
            let level = pyramid_level(img, &pyramid, octave);
            let mut keypoints: Vector<KeyPoint> = Vector::new();
            let mut desc = Mat::default();
            detector
                .detect_and_compute_def(level, &opencv::core::no_array(), &mut keypoints, &mut desc)
                .map_err(cv_err("detecting ORB features"))?;
            if keypoints.is_empty() {
                continue;
            }
            let bytes = desc
                .data_bytes()
                .map_err(cv_err("reading ORB descriptors"))?;
            if desc.cols() != 32 || bytes.len() != keypoints.len() * 32 {
                return Err(GeometryError::Features(format!(
                    "ORB gave {} keypoints but a {}x{} descriptor matrix",
                    keypoints.len(),
                    desc.rows(),
                    desc.cols()
                )));
            }
            let descriptors = bytes
                .chunks_exact(32)
                .map(|d| {
                    let mut arr = [0u8; 32];
                    arr.copy_from_slice(d);
                    arr
                })
                .collect();
            levels.push(LevelFeatures {
                octave: octave as i32,
                keypoints,
                descriptors,
            });
        }
        Ok((pyramid, levels))
    }
}

/// ORB keypoints and descriptors of one image, at most `cap` (strongest first when ORB returns
/// more), placed as `placement` says.
pub(super) fn detect(
    orb: &mut OrbLevels,
    img: &Mat,
    cap: usize,
    placement: Placement,
) -> Result<(Vec<StereoKeypoint>, Vec<[u8; 32]>), GeometryError> {
    let (pyramid, levels) = orb.run(img)?;
    let mut all: Vec<(f32, StereoKeypoint, [u8; 32])> = Vec::with_capacity(cap + cap / 4);
    for f in levels {
        let level = pyramid_level(img, &pyramid, f.octave as usize);
        let points = f.keypoints.iter().map(|k| [k.pt().x, k.pt().y]).collect();
        let positions =
            level0_positions(level, f.octave, (img.cols(), img.rows()), points, placement)?;
        for ((k, d), [x_px, y_px]) in f.keypoints.iter().zip(f.descriptors).zip(positions) {
            let octave = f.octave;
            all.push((k.response(), StereoKeypoint { x_px, y_px, octave }, d));
        }
    }
    if all.len() > cap {
        all.sort_by(|a, b| b.0.total_cmp(&a.0));
        all.truncate(cap);
    }
    Ok(all.into_iter().map(|(_, k, d)| (k, d)).unzip())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rectangles of random grey at random places, drawn with 4×4 supersampling over a noisy
    /// background: corners at every scale for ORB.
    fn rectangles(w: usize, h: usize, seed: u64) -> Vec<u8> {
        let mut rng = relocd_core::util::rng::SimRng::new(seed);
        let rects: Vec<([f32; 4], f32)> = (0..400)
            .map(|_| {
                let (x, y) = (rng.index(w) as f32, rng.index(h) as f32);
                let (dx, dy) = (4.0 + rng.index(80) as f32, 4.0 + rng.index(80) as f32);
                ([x, y, x + dx, y + dy], rng.index(256) as f32)
            })
            .collect();
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                let mut grey = 100.0 + rng.index(9) as f32;
                for (r, g) in &rects {
                    let mut inside = 0.0;
                    for s in 0..16 {
                        let (px, py) = (x + (s % 4) as f32 / 4.0, y + (s / 4) as f32 / 4.0);
                        if px >= r[0] && px < r[2] && py >= r[1] && py < r[3] {
                            inside += 1.0 / 16.0;
                        }
                    }
                    grey += inside * (g - grey);
                }
                grey.round().clamp(0.0, 255.0) as u8
            })
            .collect()
    }

    /// ORB level by level over relocd's pyramid gives what OpenCV's multi-level ORB gives on
    /// the whole image: the same keypoints (level pixel, octave, response, angle) and the same
    /// descriptors.
    #[test]
    fn per_level_orb_equals_opencv_multi_level() {
        let (w, h) = (752usize, 480usize);
        let params = GeometryParams::default();
        for seed in [3, 8] {
            let pixels = rectangles(w, h, seed);
            let img = Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, &pixels)
                .and_then(|m| m.try_clone())
                .unwrap();
            let mut multi =
                orb_detector(params.orb_features as i32, params.orb_levels as i32).unwrap();
            let mut kps: Vector<KeyPoint> = Vector::new();
            let mut desc = Mat::default();
            multi
                .detect_and_compute_def(&img, &opencv::core::no_array(), &mut kps, &mut desc)
                .unwrap();
            let bytes = desc.data_bytes().unwrap();
            // (octave, level x, level y, response, angle, descriptor), in ORB's order.
            let key = |octave: i32, x: f32, y: f32, k: &KeyPoint, d: &[u8]| {
                (
                    octave,
                    x.round() as i32,
                    y.round() as i32,
                    k.response().to_bits(),
                    k.angle().to_bits(),
                    d.to_vec(),
                )
            };
            let theirs: Vec<_> = kps
                .iter()
                .zip(bytes.chunks_exact(32))
                .map(|(k, d)| {
                    let s = orb_level_scale(k.octave());
                    key(k.octave(), k.pt().x / s, k.pt().y / s, &k, d)
                })
                .collect();
            let (_, levels) = make_orb(&params).unwrap().run(&img).unwrap();
            let ours: Vec<_> = levels
                .iter()
                .flat_map(|f| {
                    f.keypoints
                        .iter()
                        .zip(&f.descriptors)
                        .map(|(k, d)| key(f.octave, k.pt().x, k.pt().y, &k, d))
                })
                .collect();
            assert!(theirs.len() > 900, "{} keypoints", theirs.len());
            let octaves: std::collections::BTreeSet<i32> = ours.iter().map(|k| k.0).collect();
            assert_eq!(octaves.len(), params.orb_levels as usize, "{octaves:?}");
            assert_eq!(ours.len(), theirs.len(), "seed {seed}");
            for (i, (o, t)) in ours.iter().zip(&theirs).enumerate() {
                assert_eq!(o, t, "seed {seed}, keypoint {i}");
            }
        }
    }
}
