//! The OpenCV kernels under one keyframe's features, each timed alone on the same images as ORB
//! runs it (`relocd bench keyframe`): the floor that relocd's own code cannot lower without
//! changing its features.

use std::time::Instant;

use opencv::core::{KeyPoint, Mat, Vector};
use opencv::prelude::*;
use relocd_flight::geometry::{
    GeometryError, ORB_FAST_THRESHOLD, StereoFrontend, cv_err, ms_since, orb_pyramid, pyramid_level,
};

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

/// [`KernelTimes`] of one raw stereo keyframe (given as to
/// [`StereoFrontend::keyframe_features`]).
pub fn kernel_times(
    frontend: &StereoFrontend,
    left: &[u8],
    right: &[u8],
    width: u32,
    height: u32,
) -> Result<KernelTimes, GeometryError> {
    let mut times = KernelTimes::default();
    let t = Instant::now();
    let (l_rect, r_rect) = frontend.rectified(left, right, width, height)?;
    times.rectify_ms = ms_since(t);
    let mut fast = opencv::features2d::FastFeatureDetector::create(
        ORB_FAST_THRESHOLD,
        true,
        opencv::features2d::FastFeatureDetector_DetectorType::TYPE_9_16,
    )
    .map_err(cv_err("creating the FAST detector"))?;
    for img in [&l_rect, &r_rect] {
        let t = Instant::now();
        let pyramid = orb_pyramid(img, frontend.orb_levels() as i32 - 1)?;
        times.pyramid_ms += ms_since(t);
        for octave in 0..frontend.orb_levels() {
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
