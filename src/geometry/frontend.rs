//! Per-keyframe work, done once when a keyframe arrives: rectification, ORB on both images and
//! stereo depth of the left features, kept in a compact [`KeyframeFeatures`].

use std::time::Instant;

use nalgebra::Vector3;
use opencv::core::{KeyPoint, Mat, Ptr, Vector};
use opencv::features2d::ORB;
use opencv::prelude::*;

use super::stereo::{self, GrayView, StereoConfig, StereoKeypoint};
use super::{GeometryError, RectifiedCamera, StageTimes, back_project, cv_err, ms_since};
use crate::calibration::{StereoCalibration, StereoRectification};
use crate::params::GeometryParams;

/// ORB's pyramid (OpenCV defaults: 8 levels, factor 1.2).
const ORB_SCALE: f32 = 1.2;
const ORB_LEVELS: i32 = 8;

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
    orb: Ptr<ORB>,
}

fn make_orb(features: u32) -> Result<Ptr<ORB>, GeometryError> {
    ORB::create(
        features as i32,
        ORB_SCALE,
        ORB_LEVELS,
        31,
        0,
        2,
        opencv::features2d::ORB_ScoreType::HARRIS_SCORE,
        31,
        20,
    )
    .map_err(cv_err("creating the ORB detector"))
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
            orb: make_orb(params.orb_features)?,
        })
    }

    pub fn camera(&self) -> &RectifiedCamera {
        &self.camera
    }

    /// Applies changed (live) parameters to later keyframes.
    pub fn set_params(&mut self, params: &GeometryParams) -> Result<(), GeometryError> {
        check_params(params)?;
        if params.orb_features != self.params.orb_features {
            self.orb = make_orb(params.orb_features)?;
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
        if (width, height) != (cam.width_px, cam.height_px) {
            return Err(GeometryError::ImageSize {
                width,
                height,
                calib_width: cam.width_px,
                calib_height: cam.height_px,
            });
        }
        let expected = width as usize * height as usize;
        for (which, img) in [("left", left), ("right", right)] {
            if img.len() != expected {
                return Err(GeometryError::ImageBytes {
                    which,
                    found: img.len(),
                    expected,
                    width,
                    height,
                });
            }
        }
        let mut times = StageTimes::default();
        let t = Instant::now();
        let wrap = |img| {
            Mat::new_rows_cols_with_data::<u8>(height as i32, width as i32, img)
                .map_err(cv_err("wrapping the image"))
        };
        let (l_raw, r_raw) = (wrap(left)?, wrap(right)?);
        let (l_rect, r_rect) = self
            .rectification
            .rectify(&l_raw, &r_raw)
            .map_err(cv_err("rectifying"))?;
        times.rectify_ms = ms_since(t);

        let t = Instant::now();
        let cap = self.params.orb_features as usize;
        let (l_kps, l_desc) = detect(&mut self.orb, &l_rect, cap)?;
        let (r_kps, r_desc) = detect(&mut self.orb, &r_rect, cap)?;
        times.orb_ms = ms_since(t);

        let t = Instant::now();
        let cfg = StereoConfig {
            max_row_diff_px: self.params.stereo_row_px as f32,
            max_hamming: self.params.stereo_max_hamming,
            min_disparity_px: self.params.min_disparity_px as f32,
            max_disparity_px: self.params.max_disparity_px as f32,
            pyramid_scale: ORB_SCALE,
        };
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

fn gray_view(m: &Mat) -> Result<GrayView<'_>, GeometryError> {
    Ok(GrayView {
        data: m
            .data_bytes()
            .map_err(cv_err("reading the rectified image"))?,
        width: m.cols().max(0) as usize,
        height: m.rows().max(0) as usize,
    })
}

/// ORB keypoints and descriptors of one image, at most `cap` (strongest first when ORB returns more).
fn detect(
    orb: &mut Ptr<ORB>,
    img: &Mat,
    cap: usize,
) -> Result<(Vec<StereoKeypoint>, Vec<[u8; 32]>), GeometryError> {
    let mut kps: Vector<KeyPoint> = Vector::new();
    let mut desc = Mat::default();
    orb.detect_and_compute_def(img, &opencv::core::no_array(), &mut kps, &mut desc)
        .map_err(cv_err("detecting ORB features"))?;
    if kps.is_empty() {
        return Ok((Vec::new(), Vec::new()));
    }
    let bytes = desc
        .data_bytes()
        .map_err(cv_err("reading ORB descriptors"))?;
    if desc.cols() != 32 || bytes.len() != kps.len() * 32 {
        return Err(GeometryError::Features(format!(
            "ORB gave {} keypoints but a {}x{} descriptor matrix",
            kps.len(),
            desc.rows(),
            desc.cols()
        )));
    }
    let mut all: Vec<(f32, StereoKeypoint, [u8; 32])> = kps
        .iter()
        .zip(bytes.chunks_exact(32))
        .map(|(k, d)| {
            let mut arr = [0u8; 32];
            arr.copy_from_slice(d);
            let p = k.pt();
            (
                k.response(),
                StereoKeypoint {
                    x_px: p.x,
                    y_px: p.y,
                    octave: k.octave(),
                },
                arr,
            )
        })
        .collect();
    if all.len() > cap {
        all.sort_by(|a, b| b.0.total_cmp(&a.0));
        all.truncate(cap);
    }
    Ok(all.into_iter().map(|(_, k, d)| (k, d)).unzip())
}
