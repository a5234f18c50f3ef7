//! GMS on real ORB matches between a EuRoC frame and an in-plane turned (and shrunk) copy of
//! it, where the true position of every match is known: the rotation and scale variants must
//! keep the true matches that the plain grid loses, and drop the false ones.

use crate::common;

use opencv::core::{Mat, Size, Vector};
use opencv::prelude::*;
use relocd_flight::geometry::gms::{self, GmsConfig, PointMatch};
use relocd_flight::geometry::hamming::nearest_neighbours;
use relocd_tools::image::{Mono8, read_mono8};

fn orb(img: &Mat) -> (Vec<[f32; 2]>, Vec<[u8; 32]>) {
    let mut orb = opencv::features2d::ORB::create(
        1000,
        1.2,
        8,
        31,
        0,
        2,
        opencv::features2d::ORB_ScoreType::HARRIS_SCORE,
        31,
        20,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let mut kps = Vector::new();
    let mut desc = Mat::default();
    orb.detect_and_compute_def(img, &opencv::core::no_array(), &mut kps, &mut desc)
        .unwrap_or_else(|e| panic!("{e}"));
    let bytes = desc.data_bytes().unwrap_or_else(|e| panic!("{e}"));
    let pts = kps.iter().map(|k| [k.pt().x, k.pt().y]).collect();
    let d = bytes
        .chunks_exact(32)
        .map(|c| {
            let mut a = [0u8; 32];
            a.copy_from_slice(c);
            a
        })
        .collect();
    (pts, d)
}

#[test]
fn rotation_and_scale_variants_keep_true_matches_under_a_quarter_turn() {
    let Some(data) = common::shared_data() else {
        common::skip_without_shared("the GMS rotation test (a real EuRoC image)");
        return;
    };
    let Mono8 {
        width: w,
        height: h,
        data: bytes,
    } = read_mono8(&data.join("euroc/lcd_pairs/left_img_0.png")).unwrap_or_else(|e| panic!("{e}"));
    let a = Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, &bytes)
        .unwrap_or_else(|e| panic!("{e}"))
        .clone_pointee();
    let mut turned = Mat::default();
    opencv::core::rotate(&a, &mut turned, opencv::core::ROTATE_90_CLOCKWISE)
        .unwrap_or_else(|e| panic!("{e}"));
    let scale = 0.7f32;
    let mut b = Mat::default();
    let size = Size::new(
        (h as f32 * scale).round() as i32,
        (w as f32 * scale).round() as i32,
    );
    opencv::imgproc::resize(&turned, &mut b, size, 0.0, 0.0, opencv::imgproc::INTER_AREA)
        .unwrap_or_else(|e| panic!("{e}"));
    let (pa, da) = orb(&a);
    let (pb, db) = orb(&b);
    let matches: Vec<PointMatch> = nearest_neighbours(&da, &db)
        .into_iter()
        .map(|(i, j, _)| PointMatch {
            a_px: pa[i],
            b_px: pb[j],
        })
        .collect();
    // Clockwise quarter turn: (x, y) -> (h - 1 - y, x), then the shrink (pixel centres).
    let truth = |p: [f32; 2]| {
        [
            ((h as f32 - 1.0 - p[1]) + 0.5) * scale - 0.5,
            (p[0] + 0.5) * scale - 0.5,
        ]
    };
    let correct: Vec<bool> = matches
        .iter()
        .map(|m| {
            let t = truth(m.a_px);
            (t[0] - m.b_px[0]).hypot(t[1] - m.b_px[1]) < 5.0
        })
        .collect();
    let size_b = (b.cols() as u32, b.rows() as u32);
    let run = |rotation: bool, scale: bool| {
        let cfg = GmsConfig {
            threshold_factor: 6.0,
            with_rotation: rotation,
            with_scale: scale,
        };
        let keep = gms::filter(&matches, (w, h), size_b, &cfg);
        let kept = keep.iter().filter(|k| **k).count();
        let good = keep
            .iter()
            .zip(&correct)
            .filter(|(k, c)| **k && **c)
            .count();
        (kept, good)
    };
    let all_correct = correct.iter().filter(|c| **c).count();
    let (kept_plain, good_plain) = run(false, false);
    let (kept_var, good_var) = run(true, true);
    eprintln!(
        "{} matches, {all_correct} correct ({:.0}%); plain GMS keeps {kept_plain} ({good_plain} correct); rotation+scale GMS keeps {kept_var} ({good_var} correct, {:.0}%)",
        matches.len(),
        100.0 * all_correct as f64 / matches.len() as f64,
        100.0 * good_var as f64 / kept_var.max(1) as f64
    );
    assert!(all_correct > 150, "ORB should find the turned image");
    assert!(
        good_var as f64 > 0.7 * all_correct as f64,
        "variants keep {good_var} of {all_correct}"
    );
    // Precision well above the raw matches' (about 74% here).
    let raw_precision = all_correct as f64 / matches.len() as f64;
    let precision = good_var as f64 / kept_var.max(1) as f64;
    assert!(
        precision > 0.9 && precision > raw_precision + 0.1,
        "precision {precision}"
    );
    assert!(
        good_var as f64 > 1.5 * good_plain as f64,
        "plain {good_plain} vs variants {good_var}"
    );
}
