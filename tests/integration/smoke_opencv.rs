//! OpenCV install path: ORB runs on a real EuRoC frame from ../shared/data.

use crate::common;

use opencv::core::{KeyPoint, Mat, Vector};
use opencv::prelude::*;
use opencv::{features2d, imgcodecs};

#[test]
fn orb_finds_features_on_a_real_euroc_frame() {
    let Some(data) = common::shared_data() else {
        return common::skip_without_shared("ORB on a real EuRoC frame");
    };
    let cam0 = data.join("euroc/V1_01_easy_micro/mav0/cam0/data");
    let mut frames: Vec<_> = std::fs::read_dir(&cam0)
        .expect("cam0 folder")
        .flatten()
        .map(|e| e.path())
        .collect();
    frames.sort();
    let path = frames
        .first()
        .expect("at least one frame")
        .to_string_lossy()
        .to_string();
    let img = imgcodecs::imread(&path, imgcodecs::IMREAD_GRAYSCALE).expect("imread");
    assert_eq!(
        (img.cols(), img.rows()),
        (752, 480),
        "EuRoC frames are 752x480"
    );

    let mut orb = features2d::ORB::create_def().expect("ORB");
    let mut kps = Vector::<KeyPoint>::new();
    let mut desc = Mat::default();
    orb.detect_and_compute_def(&img, &Mat::default(), &mut kps, &mut desc)
        .expect("detect_and_compute");
    // ORB's default cap is 500; a textured indoor frame reaches it.
    assert!(kps.len() >= 400, "only {} ORB keypoints", kps.len());
    assert_eq!(desc.rows() as usize, kps.len());
    assert_eq!(desc.cols(), 32, "ORB descriptors are 256 bits");
}
