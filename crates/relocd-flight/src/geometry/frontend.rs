//! Per-keyframe work, done once when a keyframe arrives: rectification, ORB on both images and
//! stereo depth of the left features, kept in a compact [`KeyframeFeatures`].

use std::time::Instant;

use opencv::core::Mat;

use super::orb::{ORB_SCALE, OrbLevels, Placement, detect, make_orb};
use super::stereo::{self, StereoConfig, gray_view};
use super::{GeometryError, KeyframeFeatures, RectifiedCamera, StageTimes, cv_err, ms_since};
use crate::geometry::calibration::{StereoCalibration, StereoRectification};
use relocd_core::params::GeometryParams;

/// Turns raw stereo keyframes into [`KeyframeFeatures`] for one calibration.
pub struct StereoFrontend {
    rectification: StereoRectification,
    pub(super) camera: RectifiedCamera,
    pub(super) params: GeometryParams,
    pub(super) orb: OrbLevels,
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

    /// ORB's pyramid levels (`geometry.orb_levels` in effect).
    pub fn orb_levels(&self) -> usize {
        self.orb.detectors.len()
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

impl StereoFrontend {
    pub(super) fn stereo_config(&self) -> StereoConfig {
        StereoConfig {
            max_row_diff_px: self.params.stereo_row_px as f32,
            max_hamming: self.params.stereo_max_hamming,
            min_disparity_px: self.params.min_disparity_px as f32,
            max_disparity_px: self.params.max_disparity_px as f32,
            pyramid_scale: ORB_SCALE,
        }
    }

    /// Both raw mono8 images (sizes checked), rectified.
    pub fn rectified(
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
}
