//! Per-keyframe work, done once when a keyframe arrives: rectification, ORB on both images and
//! stereo depth of the left features, kept in a compact [`KeyframeFeatures`].

use std::time::Instant;

use nalgebra::Vector3;
use opencv::core::{KeyPoint, Mat, Ptr, Vector};
use opencv::features2d::ORB;
use opencv::prelude::*;

use super::stereo::{self, GrayView, StereoConfig, StereoKeypoint};
use super::{GeometryError, RectifiedCamera, StageTimes, back_project, cv_err, ms_since};
use crate::geometry::calibration::{StereoCalibration, StereoRectification};
use crate::params::GeometryParams;

/// ORB's pyramid scale factor (OpenCV's default); the levels are `geometry.orb_levels`.
const ORB_SCALE: f32 = 1.2;
/// FAST threshold of ORB's detector (OpenCV's default).
const ORB_FAST_THRESHOLD: i32 = 20;

/// What a keyframe keeps for later loop checks: about 44 bytes per feature (pixel 8, descriptor
/// 32, depth 4), so 1000 features take 44 KB.
#[derive(Clone, Debug, PartialEq)]
pub struct KeyframeFeatures {
    camera: RectifiedCamera,
    /// Keypoints in the rectified left image (px).
    keypoints_px: Vec<[f32; 2]>,
    /// 256-bit ORB descriptors.
    descriptors: Vec<[u8; 32]>,
    /// Depth along the rectified optical axis (m); NaN where stereo gave none.
    depth_m: Vec<f32>,
}

impl KeyframeFeatures {
    /// Assembles features from stored parts, checking they belong together.
    pub fn from_parts(
        camera: RectifiedCamera,
        keypoints_px: Vec<[f32; 2]>,
        descriptors: Vec<[u8; 32]>,
        depth_m: Vec<f32>,
    ) -> Result<Self, GeometryError> {
        if keypoints_px.len() != descriptors.len() || keypoints_px.len() != depth_m.len() {
            return Err(GeometryError::Features(format!(
                "{} keypoints, {} descriptors, {} depths",
                keypoints_px.len(),
                descriptors.len(),
                depth_m.len()
            )));
        }
        let (w, h) = (camera.width_px as f32, camera.height_px as f32);
        if let Some(p) = keypoints_px
            .iter()
            .find(|p| !(p[0] >= 0.0 && p[0] < w && p[1] >= 0.0 && p[1] < h))
        {
            return Err(GeometryError::Features(format!(
                "keypoint {p:?} lies outside the {w}x{h} image"
            )));
        }
        if let Some(d) = depth_m
            .iter()
            .find(|d| !d.is_nan() && (!d.is_finite() || **d <= 0.0))
        {
            return Err(GeometryError::Features(format!(
                "depth {d} m is neither positive nor NaN"
            )));
        }
        Ok(KeyframeFeatures {
            camera,
            keypoints_px,
            descriptors,
            depth_m,
        })
    }

    pub fn camera(&self) -> &RectifiedCamera {
        &self.camera
    }

    pub fn keypoints_px(&self) -> &[[f32; 2]] {
        &self.keypoints_px
    }

    pub fn descriptors(&self) -> &[[u8; 32]] {
        &self.descriptors
    }

    pub fn depths_m(&self) -> &[f32] {
        &self.depth_m
    }

    pub fn len(&self) -> usize {
        self.keypoints_px.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints_px.is_empty()
    }

    /// Features with a stereo depth.
    pub fn with_depth(&self) -> usize {
        self.depth_m.iter().filter(|d| d.is_finite()).count()
    }

    /// Feature `i` as a 3-D point in the rectified left camera frame, if it has depth.
    pub fn point_cam_m(&self, i: usize) -> Option<Vector3<f64>> {
        let d = *self.depth_m.get(i)?;
        d.is_finite()
            .then(|| back_project(&self.camera, self.keypoints_px[i], d))
    }

    /// Heap bytes held (what the keyframe store pays per keyframe).
    pub fn stored_bytes(&self) -> usize {
        self.len() * (8 + 32 + 4)
    }
}

/// Turns raw stereo keyframes into [`KeyframeFeatures`] for one calibration.
pub struct StereoFrontend {
    rectification: StereoRectification,
    camera: RectifiedCamera,
    params: GeometryParams,
    orb: OrbLevels,
}

/// OpenCV's ORB run on each level of a pyramid that relocd builds, one single-level detector
/// per level with the share of the features OpenCV's own multi-level ORB gives that level. The
/// keypoints and descriptors are the multi-level ORB's
/// (`per_level_orb_equals_opencv_multi_level`), and the keypoint placement searches on the
/// same level images instead of building the pyramid a second time (about 0.9 ms per image
/// here, docs/deployment.md).
struct OrbLevels {
    /// Index: the octave.
    detectors: Vec<Ptr<ORB>>,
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

fn make_orb(params: &GeometryParams) -> Result<OrbLevels, GeometryError> {
    let detectors = features_per_level(params.orb_features, params.orb_levels)
        .into_iter()
        .map(|n| orb_detector(n, 1))
        .collect::<Result<_, _>>()?;
    Ok(OrbLevels { detectors })
}

/// Relations between parameters that their individual ranges cannot express.
fn check_params(params: &GeometryParams) -> Result<(), GeometryError> {
    if params.min_disparity_px >= params.max_disparity_px {
        return Err(GeometryError::Params(format!(
            "geometry.min_disparity_px ({}) must be below geometry.max_disparity_px ({})",
            params.min_disparity_px, params.max_disparity_px
        )));
    }
    Ok(())
}

impl StereoFrontend {
    /// Computes the rectification once and prepares the ORB detector.
    pub fn new(
        calibration: &StereoCalibration,
        params: &GeometryParams,
    ) -> Result<Self, GeometryError> {
        check_params(params)?;
        let rectification = calibration.rectification()?;
        let camera = rectification.camera.clone();
        Ok(StereoFrontend {
            rectification,
            camera,
            params: params.clone(),
            orb: make_orb(params)?,
        })
    }

    pub fn camera(&self) -> &RectifiedCamera {
        &self.camera
    }

    /// Applies changed (live) parameters to later keyframes.
    pub fn set_params(&mut self, params: &GeometryParams) -> Result<(), GeometryError> {
        check_params(params)?;
        if (params.orb_features, params.orb_levels)
            != (self.params.orb_features, self.params.orb_levels)
        {
            self.orb = make_orb(params)?;
        }
        self.params = params.clone();
        Ok(())
    }

    /// Features of one stereo keyframe given as raw (distorted) mono8 images, row-major without
    /// padding, as they arrive over shared memory.
    pub fn keyframe_features(
        &mut self,
        left: &[u8],
        right: &[u8],
        width: u32,
        height: u32,
    ) -> Result<KeyframeFeatures, GeometryError> {
        self.keyframe_features_timed(left, right, width, height)
            .map(|(f, _)| f)
    }

    /// [`Self::keyframe_features`] with the time of each stage.
    pub fn keyframe_features_timed(
        &mut self,
        left: &[u8],
        right: &[u8],
        width: u32,
        height: u32,
    ) -> Result<(KeyframeFeatures, StageTimes), GeometryError> {
        let cam = &self.camera;
        let mut times = StageTimes::default();
        let t = Instant::now();
        let (l_rect, r_rect) = self.rectified(left, right, width, height)?;
        times.rectify_ms = ms_since(t);

        let t = Instant::now();
        let cap = self.params.orb_features as usize;
        let (l_kps, l_desc) = detect(&mut self.orb, &l_rect, cap, Placement::CornerPoint)?;
        // Right keypoints only pick the stereo match (same row, within the disparity range) and
        // seed its search, which measures the disparity itself: their level pixel is enough.
        let (r_kps, r_desc) = detect(&mut self.orb, &r_rect, cap, Placement::Grid)?;
        times.orb_ms = ms_since(t);

        let t = Instant::now();
        let cfg = self.stereo_config();
        let disparities = stereo::disparities(
            gray_view(&l_rect)?,
            gray_view(&r_rect)?,
            &l_kps,
            &l_desc,
            &r_kps,
            &r_desc,
            &cfg,
        );
        let fb = (cam.f_px * cam.baseline_m) as f32;
        let depth_m: Vec<f32> = disparities
            .iter()
            .map(|d| d.map_or(f32::NAN, |d| fb / d))
            .collect();
        times.stereo_ms = ms_since(t);

        let keypoints_px = l_kps.iter().map(|k| [k.x_px, k.y_px]).collect();
        let features = KeyframeFeatures::from_parts(cam.clone(), keypoints_px, l_desc, depth_m)?;
        Ok((features, times))
    }
}

/// Time (ms) one keyframe's features spend in OpenCV kernels whose output the ORB keypoints and
/// descriptors depend on pixel for pixel, each run alone on the same images as ORB runs it
/// (for `relocd bench keyframe`): what a faster relocd cannot remove without changing them.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct KernelTimes {
    /// Both images' rectification (`remap`).
    pub rectify_ms: f64,
    /// Both images' pyramid (`resize`, bit-exact bilinear, levels 1 and up).
    pub pyramid_ms: f64,
    /// FAST-9 with non-maximum suppression on every level of both images (ORB's detector).
    pub fast_ms: f64,
    /// The 7×7 Gaussian blur ORB's descriptor samples, on every level of both images.
    pub blur_ms: f64,
}

impl KernelTimes {
    pub fn total_ms(&self) -> f64 {
        self.rectify_ms + self.pyramid_ms + self.fast_ms + self.blur_ms
    }

    pub fn scaled(&self, k: f64) -> KernelTimes {
        KernelTimes {
            rectify_ms: self.rectify_ms * k,
            pyramid_ms: self.pyramid_ms * k,
            fast_ms: self.fast_ms * k,
            blur_ms: self.blur_ms * k,
        }
    }

    pub fn add(&mut self, o: &KernelTimes) {
        self.rectify_ms += o.rectify_ms;
        self.pyramid_ms += o.pyramid_ms;
        self.fast_ms += o.fast_ms;
        self.blur_ms += o.blur_ms;
    }
}

impl StereoFrontend {
    /// [`KernelTimes`] of one raw stereo keyframe (given as to [`Self::keyframe_features`]).
    pub fn kernel_times(
        &self,
        left: &[u8],
        right: &[u8],
        width: u32,
        height: u32,
    ) -> Result<KernelTimes, GeometryError> {
        let mut times = KernelTimes::default();
        let t = Instant::now();
        let (l_rect, r_rect) = self.rectified(left, right, width, height)?;
        times.rectify_ms = ms_since(t);
        let mut fast = opencv::features2d::FastFeatureDetector::create(
            ORB_FAST_THRESHOLD,
            true,
            opencv::features2d::FastFeatureDetector_DetectorType::TYPE_9_16,
        )
        .map_err(cv_err("creating the FAST detector"))?;
        for img in [&l_rect, &r_rect] {
            let t = Instant::now();
            let pyramid = orb_pyramid(img, self.orb.detectors.len() as i32 - 1)?;
            times.pyramid_ms += ms_since(t);
            for octave in 0..self.orb.detectors.len() {
                let level = pyramid_level(img, &pyramid, octave);
                let t = Instant::now();
                let mut keypoints: Vector<KeyPoint> = Vector::new();
                fast.detect_def(level, &mut keypoints)
                    .map_err(cv_err("detecting FAST corners"))?;
                times.fast_ms += ms_since(t);
                let t = Instant::now();
                let mut blurred = Mat::default();
                opencv::imgproc::gaussian_blur(
                    level,
                    &mut blurred,
                    opencv::core::Size::new(7, 7),
                    2.0,
                    2.0,
                    opencv::core::BORDER_REFLECT_101,
                )
                .map_err(cv_err("blurring a pyramid level"))?;
                times.blur_ms += ms_since(t);
            }
        }
        Ok(times)
    }
}

impl StereoFrontend {
    fn stereo_config(&self) -> StereoConfig {
        StereoConfig {
            max_row_diff_px: self.params.stereo_row_px as f32,
            max_hamming: self.params.stereo_max_hamming,
            min_disparity_px: self.params.min_disparity_px as f32,
            max_disparity_px: self.params.max_disparity_px as f32,
            pyramid_scale: ORB_SCALE,
        }
    }

    /// Both raw mono8 images (sizes checked), rectified.
    fn rectified(
        &self,
        left: &[u8],
        right: &[u8],
        width: u32,
        height: u32,
    ) -> Result<(Mat, Mat), GeometryError> {
        self.rectification
            .rectify(
                &self.wrap("left", left, width, height)?,
                &self.wrap("right", right, width, height)?,
            )
            .map_err(cv_err("rectifying"))
    }

    /// A raw mono8 image as an OpenCV matrix, once its size is checked against the calibration.
    fn wrap<'i>(
        &self,
        which: &'static str,
        img: &'i [u8],
        width: u32,
        height: u32,
    ) -> Result<opencv::boxed_ref::BoxedRef<'i, Mat>, GeometryError> {
        let cam = &self.camera;
        if (width, height) != (cam.width_px, cam.height_px) {
            return Err(GeometryError::ImageSize {
                width,
                height,
                calib_width: cam.width_px,
                calib_height: cam.height_px,
            });
        }
        let expected = width as usize * height as usize;
        if img.len() != expected {
            return Err(GeometryError::ImageBytes {
                which,
                found: img.len(),
                expected,
                width,
                height,
            });
        }
        Mat::new_rows_cols_with_data::<u8>(height as i32, width as i32, img)
            .map_err(cv_err("wrapping the image"))
    }

    /// ORB on the raw left image turned by each of `yaws_deg`, with stereo depth from the raw
    /// pair (see [`TurnedView`]).
    pub fn turned_views(
        &mut self,
        left: &[u8],
        right: &[u8],
        width: u32,
        height: u32,
        yaws_deg: &[f64],
    ) -> Result<Vec<TurnedView>, GeometryError> {
        let (rect, r_rect) = self.rectified(left, right, width, height)?;
        let cfg = self.stereo_config();
        let fb = (self.camera.f_px * self.camera.baseline_m) as f32;
        let cam = self.camera.clone();
        let size = opencv::core::Size::new(cam.width_px as i32, cam.height_px as i32);
        let cap = self.params.orb_features as usize;
        let mut views = Vec::with_capacity(yaws_deg.len());
        for &yaw_deg in yaws_deg {
            let h = turn_homography(&cam, yaw_deg);
            let rows: Vec<[f64; 3]> = (0..3).map(|r| [h[(r, 0)], h[(r, 1)], h[(r, 2)]]).collect();
            let h_mat = Mat::from_slice_2d(&rows).map_err(cv_err("the turn homography"))?;
            let mut turned = Mat::default();
            opencv::imgproc::warp_perspective(
                &rect,
                &mut turned,
                &h_mat,
                size,
                opencv::imgproc::INTER_LINEAR,
                opencv::core::BORDER_CONSTANT,
                opencv::core::Scalar::all(0.0),
            )
            .map_err(cv_err("turning the image"))?;
            let Some(rect_from_turned) = h.try_inverse() else {
                continue;
            };
            let (kps, descriptors) = detect(&mut self.orb, &turned, cap, Placement::CornerPoint)?;
            let size_px = [cam.width_px as f32, cam.height_px as f32];
            let (mut keypoints_px, mut kept) =
                (Vec::with_capacity(kps.len()), Vec::with_capacity(kps.len()));
            for (k, d) in kps.iter().zip(descriptors) {
                let turned = [k.x_px, k.y_px];
                if let Some(p) = map_px(&rect_from_turned, turned)
                    && covers_turned(&rect_from_turned, size_px, turned)
                {
                    keypoints_px.push(p);
                    kept.push(d);
                }
            }
            // The turned descriptors do not describe the right image: depth by patch search.
            let depth_m = stereo::disparities_by_search(
                gray_view(&rect)?,
                gray_view(&r_rect)?,
                &keypoints_px,
                &cfg,
            )
            .iter()
            .map(|d| d.map_or(f32::NAN, |d| fb / d))
            .collect();
            views.push(TurnedView {
                yaw_deg,
                turned_from_rect: h,
                rect_from_turned,
                size_px,
                features: KeyframeFeatures::from_parts(cam.clone(), keypoints_px, kept, depth_m)?,
            });
        }
        Ok(views)
    }
}

/// Half the side of ORB's descriptor patch (31 px).
const ORB_PATCH_RADIUS_PX: f32 = 16.0;

/// ORB features of the rectified left image as the same camera, turned about its own vertical
/// (y, image-down) axis by `yaw_deg`, would see them: the image warped by the rotation
/// homography K·Rᵀ·K⁻¹, exact for any scene since the centre does not move. A revisit at a
/// large heading change sees the old place foreshortened, and ORB, which is not affine
/// invariant, matches it poorly; turned towards it, the place looks nearly as it did. Only the
/// current query keyframe has these (they are never stored).
#[derive(Clone, Debug, PartialEq)]
pub struct TurnedView {
    /// Positive: turned towards the image's right.
    pub yaw_deg: f64,
    /// [`turn_homography`] and its inverse.
    turned_from_rect: nalgebra::Matrix3<f64>,
    rect_from_turned: nalgebra::Matrix3<f64>,
    size_px: [f32; 2],
    /// Its features placed in the rectified left image, with the turned descriptors and their
    /// own stereo depth: what the check of a candidate against it reads.
    pub features: KeyframeFeatures,
}

impl TurnedView {
    /// Whether the turned view could hold a feature at `px` of the rectified image: the point
    /// lies in the turned image and the whole ORB patch around it there came from inside the
    /// rectified image (the black beyond its turned border holds no features, and makes
    /// corners of its own, which are dropped).
    pub fn covers(&self, px: [f32; 2]) -> bool {
        map_px(&self.turned_from_rect, px)
            .is_some_and(|q| covers_turned(&self.rect_from_turned, self.size_px, q))
    }
}

/// Whether pixel `q` of a turned image of `size_px` could hold a feature: it lies in the image
/// and the ORB patch around it maps back (`rect_from_turned`) inside the rectified image.
fn covers_turned(
    rect_from_turned: &nalgebra::Matrix3<f64>,
    size_px: [f32; 2],
    q: [f32; 2],
) -> bool {
    let [w, h] = size_px;
    let r = ORB_PATCH_RADIUS_PX;
    let inside = |p: [f32; 2]| p[0] >= 0.0 && p[1] >= 0.0 && p[0] < w && p[1] < h;
    inside(q)
        && [(-r, -r), (r, -r), (-r, r), (r, r)]
            .iter()
            .all(|&(dx, dy)| map_px(rect_from_turned, [q[0] + dx, q[1] + dy]).is_some_and(inside))
}

/// Rectified left pixel → pixel of the camera turned by `yaw_deg` about its y axis.
fn turn_homography(cam: &RectifiedCamera, yaw_deg: f64) -> nalgebra::Matrix3<f64> {
    let k = nalgebra::Matrix3::new(
        cam.f_px, 0.0, cam.cx_px, 0.0, cam.f_px, cam.cy_px, 0.0, 0.0, 1.0,
    );
    let k_inv = nalgebra::Matrix3::new(
        1.0 / cam.f_px,
        0.0,
        -cam.cx_px / cam.f_px,
        0.0,
        1.0 / cam.f_px,
        -cam.cy_px / cam.f_px,
        0.0,
        0.0,
        1.0,
    );
    // The turned camera's frame is the original's rotated by `turned_from_cam⁻¹`.
    let cam_from_turned =
        nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), yaw_deg.to_radians());
    k * cam_from_turned.matrix().transpose() * k_inv
}

/// A pixel through a homography; `None` where it maps to infinity.
fn map_px(h: &nalgebra::Matrix3<f64>, p: [f32; 2]) -> Option<[f32; 2]> {
    let q = h * Vector3::new(f64::from(p[0]), f64::from(p[1]), 1.0);
    (q.z.abs() > 1e-9).then(|| [(q.x / q.z) as f32, (q.y / q.z) as f32])
}

fn gray_view(m: &Mat) -> Result<GrayView<'_>, GeometryError> {
    Ok(GrayView {
        data: m
            .data_bytes()
            .map_err(cv_err("reading the rectified image"))?,
        width: m.cols().max(0) as usize,
        height: m.rows().max(0) as usize,
    })
}

/// Harris constant and half window of OpenCV ORB's corner score (`HARRIS_K`, 7×7 block).
const HARRIS_K: f32 = 0.04;
const HARRIS_HALF: i32 = 3;
/// Pixel steps a keypoint may climb towards a higher Harris response before the sub-pixel fit:
/// FAST's corner is not always the Harris maximum, and a fit away from the maximum is no fit.
const CLIMB_STEPS: usize = 2;

/// The images ORB detects in, levels 1 to `top`: level `k` is `cvRound(size / 1.2^k)` pixels,
/// resized from level `k − 1` with OpenCV's bit-exact bilinear interpolation, as OpenCV's
/// multi-level ORB builds them. Level 0 is the image.
fn orb_pyramid(img: &Mat, top: i32) -> Result<Vec<Mat>, GeometryError> {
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
fn harris_maximum(v: GrayView<'_>, p: [f32; 2]) -> Option<[f32; 2]> {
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
/// The refinement stops after this many iterations or a step below this (level px). EuRoC's
/// keypoints take 7.4 of 8 on average (the 0.01 px step is seldom reached); 3 gave the same
/// loop-pair errors, but a 45° revisit's turned views verified it 0.5 s later
/// (`tests/viewpoint.rs`), so all 8 are kept.
const CORNER_ITERATIONS: usize = 8;
const CORNER_EPS_PX: f32 = 0.01;

/// Moves each point of one level image to its corner point (Förstner's: the least-squares
/// point that the image gradients around it point at). The Harris maximum depends on how the
/// square window lies over the texture, which changes when a surface is seen from another
/// angle; where two edges meet, the corner point stays on the junction, because perspective
/// keeps the edges straight. On the 48 rendered wall pairs of `tests/synthetic.rs` this cut the
/// worst PnP error from 1.00 cm / 0.20° to 0.69 cm / 0.15° (with the robust PnP refinement of
/// `pose.rs`). Points near the border, or whose corner point lies more than
/// [`CORNER_MAX_MOVE_PX`] away, keep their Harris position. That bound also drops the corner
/// point of a sharp, high-contrast corner, whose Harris maximum lies a few pixels inside it;
/// allowing 3 px, or starting from ORB's pixel instead of the Harris maximum, both measured
/// worse on the rendered pairs, whose corners are mostly photograph texture.
fn corner_points(v: GrayView<'_>, points: &mut [[f32; 2]]) {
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

/// How keypoints are placed at full resolution.
#[derive(Clone, Copy, PartialEq)]
enum Placement {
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
fn pyramid_level<'a>(img: &'a Mat, pyramid: &'a [Mat], octave: usize) -> &'a Mat {
    match octave.checked_sub(1) {
        Some(k) => pyramid.get(k).unwrap_or(img),
        None => img,
    }
}

/// ORB's output on one pyramid level, in that level's pixels.
struct LevelFeatures {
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
fn detect(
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
    fn turn_homography_is_the_view_of_the_turned_camera() {
        let cam = crate::geometry::pose::tests::camera();
        let project = |p: Vector3<f64>| {
            [
                (cam.f_px * p.x / p.z + cam.cx_px) as f32,
                (cam.f_px * p.y / p.z + cam.cy_px) as f32,
            ]
        };
        for yaw_deg in [-45.0, 30.0] {
            let h = turn_homography(&cam, yaw_deg);
            // The turned camera's frame: the original's rotated about its y axis.
            let cam_from_turned =
                nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), f64::to_radians(yaw_deg));
            for x in [Vector3::new(0.4, -0.3, 3.0), Vector3::new(-1.0, 0.5, 2.0)] {
                let seen = project(cam_from_turned.inverse() * x);
                let mapped = map_px(&h, project(x)).unwrap_or([f32::NAN; 2]);
                assert!(
                    (seen[0] - mapped[0]).hypot(seen[1] - mapped[1]) < 1e-3,
                    "{yaw_deg}°: {mapped:?}, the turned camera sees {seen:?}"
                );
            }
        }
        // Turned to the right, what was straight ahead appears left of centre.
        let ahead = map_px(
            &turn_homography(&cam, 30.0),
            [cam.cx_px as f32, cam.cy_px as f32],
        );
        assert!(
            ahead.is_some_and(|p| p[0] < cam.cx_px as f32 - 100.0),
            "{ahead:?}"
        );
    }

    /// Rectangles of random grey at random places, drawn with 4×4 supersampling over a noisy
    /// background: corners at every scale for ORB.
    fn rectangles(w: usize, h: usize, seed: u64) -> Vec<u8> {
        let mut rng = crate::util::rng::SimRng::new(seed);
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

    #[test]
    fn harris_box_sums_equal_the_direct_sums() {
        let (w, h) = (40usize, 30usize);
        let mut rng = crate::util::rng::SimRng::new(11);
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
        let mut rng = crate::util::rng::SimRng::new(5);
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
