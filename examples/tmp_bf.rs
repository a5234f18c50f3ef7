use opencv::core::{Mat, Vector};
use opencv::prelude::*;
use std::time::Instant;
fn best<F: FnMut()>(n: usize, mut f: F) -> f64 {
    let mut b = f64::MAX;
    for _ in 0..n {
        let t = Instant::now();
        f();
        b = b.min(t.elapsed().as_secs_f64() * 1e3);
    }
    b
}
fn main() {
    opencv::core::set_num_threads(1).unwrap();
    let img =
        opencv::imgcodecs::imread("/work/shared/data/euroc/lcd_pairs/left_img_0.png", 0).unwrap();
    for (lv, score, nf) in [
        (8, opencv::features2d::ORB_ScoreType::HARRIS_SCORE, 1000),
        (8, opencv::features2d::ORB_ScoreType::FAST_SCORE, 1000),
        (4, opencv::features2d::ORB_ScoreType::HARRIS_SCORE, 1000),
        (8, opencv::features2d::ORB_ScoreType::HARRIS_SCORE, 2000),
    ] {
        let mut orb =
            opencv::features2d::ORB::create(nf, 1.2, lv, 31, 0, 2, score, 31, 20).unwrap();
        let ms = best(15, || {
            let mut kps = Vector::new();
            let mut d = Mat::default();
            orb.detect_and_compute_def(&img, &opencv::core::no_array(), &mut kps, &mut d)
                .unwrap();
        });
        println!("orb levels {lv} {score:?} n {nf}: {ms:.2} ms");
    }
    let cal = relocd::calibration::StereoCalibration::from_euroc_files(
        std::path::Path::new("/work/shared/data/euroc/lcd_pairs/sensorLeft.yaml"),
        std::path::Path::new("/work/shared/data/euroc/lcd_pairs/sensorRight.yaml"),
    )
    .unwrap();
    let rect = cal.rectification().unwrap();
    let ms = best(15, || {
        rect.rectify(&img, &img).unwrap();
    });
    println!("rectify pair {ms:.2} ms");
}
