//! `relocd bench relpose`: loop-pair geometry per stage, one thread, from raw stereo images.

use super::kernels::{KernelTimes, kernel_times};
use crate::eval::relpose::{EvalError, PairSet};
use relocd_core::params::GeometryParams;
use relocd_core::util::process::thread_cpu_ns;
use relocd_flight::geometry::{StageTimes, StereoFrontend, relative_pose_timed};

/// Mean times of `relocd bench relpose`.
///
/// A pair's cost in the daemon is one keyframe's features (the candidate's were computed and
/// stored when it arrived) plus the check; `per_pair` is split that way. `raw_pair_ms` is the
/// cost when neither keyframe has features yet.
pub struct BenchReport {
    /// Per stage: the features of one keyframe (mean of the two) and the pair check.
    pub per_pair: StageTimes,
    pub pairs: usize,
    /// One keyframe's features (what each arriving keyframe costs once).
    pub keyframe_ms: f64,
    /// The pair check alone on stored features (what each loop candidate costs).
    pub check_ms: f64,
    /// Both keyframes' features from raw images plus the check.
    pub raw_pair_ms: f64,
    /// On-CPU time of `per_pair` (Linux `/proc/thread-self/schedstat`), which leaves out the
    /// time the thread waited for a core on a loaded machine; `None` where unavailable.
    pub cpu_ms_per_pair: Option<f64>,
}

/// Times every positive pair from raw images, `rounds` times over.
pub fn bench_relpose(
    set: &PairSet,
    params: &GeometryParams,
    rounds: u32,
) -> Result<BenchReport, EvalError> {
    let mut frontend = StereoFrontend::new(&set.calibration, params)?;
    let (mut features, mut check) = (StageTimes::default(), StageTimes::default());
    let (mut cpu_features_ns, mut cpu_check_ns) = (Some(0u64), Some(0u64));
    let mut n = 0usize;
    for _ in 0..rounds.max(1) {
        for &(i, j) in &set.positives {
            let (a, b) = (&set.frames[i], &set.frames[j]);
            let c0 = thread_cpu_ns();
            let (fa, ta) =
                frontend.keyframe_features_timed(&a.left, &a.right, a.width, a.height)?;
            let (fb, tb) =
                frontend.keyframe_features_timed(&b.left, &b.right, b.width, b.height)?;
            let c1 = thread_cpu_ns();
            let (_, tp) = relative_pose_timed(&fa, &fb, params)?;
            let c2 = thread_cpu_ns();
            let lap = |acc: Option<u64>, from: Option<u64>, to: Option<u64>| {
                Some(acc? + to?.saturating_sub(from?))
            };
            cpu_features_ns = lap(cpu_features_ns, c0, c1);
            cpu_check_ns = lap(cpu_check_ns, c1, c2);
            features.add(&ta);
            features.add(&tb);
            check.add(&tp);
            n += 1;
        }
    }
    let k = 1.0 / n.max(1) as f64;
    let mut per_pair = features.scaled(0.5 * k);
    let keyframe_ms = per_pair.total_ms();
    let check_ms = check.total_ms() * k;
    per_pair.add(&check.scaled(k));
    let cpu_ms_per_pair = match (cpu_features_ns, cpu_check_ns) {
        (Some(f), Some(c)) => Some((0.5 * f as f64 + c as f64) * 1e-6 * k),
        _ => None,
    };
    Ok(BenchReport {
        per_pair,
        pairs: n,
        keyframe_ms,
        check_ms,
        raw_pair_ms: 2.0 * keyframe_ms + check_ms,
        cpu_ms_per_pair,
    })
}

/// Mean times of `relocd bench keyframe`: what one arriving keyframe costs on one thread, end
/// to end in the image stages: its descriptor, its features, and one loop candidate's check
/// (against a keyframe whose features were stored when it arrived).
#[derive(Clone, Debug, serde::Serialize)]
pub struct KeyframeReport {
    pub keyframes: usize,
    pub width_px: u32,
    pub height_px: u32,
    pub descriptor_ms: f64,
    pub features_ms: f64,
    pub check_ms: f64,
    pub ms_per_keyframe: f64,
    /// On-CPU time of `ms_per_keyframe` (leaves out waits for a core); `None` where unavailable.
    pub cpu_ms_per_keyframe: Option<f64>,
    /// The library kernels inside `ms_per_keyframe`, each timed again alone on the same
    /// keyframe: ONNX Runtime's network run (without the resize and input copy of the
    /// descriptor) and the OpenCV kernels of [`KernelTimes`].
    pub network_ms: f64,
    pub kernels: KernelTimes,
    /// `network_ms` plus all of `kernels`: the part of `ms_per_keyframe` that relocd's own code
    /// cannot shorten without changing the descriptor or the ORB features.
    pub library_kernels_ms: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum KeyframeBenchError {
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error(transparent)]
    Descriptor(#[from] relocd_flight::place::descriptor::DescriptorError),
    #[error("image as OpenCV matrix: {0}")]
    OpenCv(#[from] opencv::Error),
}

/// Times the query keyframe of every positive pair `rounds` times over.
pub fn bench_keyframe(
    set: &PairSet,
    params: &GeometryParams,
    descriptor: &mut relocd_flight::place::descriptor::Descriptor,
    rounds: u32,
) -> Result<KeyframeReport, KeyframeBenchError> {
    use opencv::core::{Mat, MatTraitConst};
    use std::time::Instant;
    let mut frontend = StereoFrontend::new(&set.calibration, params).map_err(EvalError::from)?;
    let (mut d_ms, mut f_ms, mut c_ms) = (0.0, 0.0, 0.0);
    let mut cpu_ns = Some(0u64);
    let (mut network_ms, mut kernels) = (0.0, KernelTimes::default());
    let mut n = 0usize;
    for _ in 0..rounds.max(1) {
        for &(i, j) in &set.positives {
            let (a, b) = (&set.frames[i], &set.frames[j]);
            let stored = frontend
                .keyframe_features(&b.left, &b.right, b.width, b.height)
                .map_err(EvalError::from)?;
            let left = Mat::new_rows_cols_with_data(a.height as i32, a.width as i32, &a.left)?
                .try_clone()?;
            let c0 = thread_cpu_ns();
            let t0 = Instant::now();
            descriptor.describe(&left)?;
            let t1 = Instant::now();
            let fa = frontend
                .keyframe_features(&a.left, &a.right, a.width, a.height)
                .map_err(EvalError::from)?;
            let t2 = Instant::now();
            relative_pose_timed(&fa, &stored, params).map_err(EvalError::from)?;
            let t3 = Instant::now();
            let c1 = thread_cpu_ns();
            d_ms += (t1 - t0).as_secs_f64() * 1e3;
            f_ms += (t2 - t1).as_secs_f64() * 1e3;
            c_ms += (t3 - t2).as_secs_f64() * 1e3;
            cpu_ns = match (cpu_ns, c0, c1) {
                (Some(acc), Some(a0), Some(a1)) => Some(acc + a1.saturating_sub(a0)),
                _ => None,
            };
            // Outside the timed keyframe: the library kernels alone.
            let t = Instant::now();
            descriptor.rerun_network()?;
            network_ms += t.elapsed().as_secs_f64() * 1e3;
            kernels.add(
                &kernel_times(&frontend, &a.left, &a.right, a.width, a.height)
                    .map_err(EvalError::from)?,
            );
            n += 1;
        }
    }
    let k = 1.0 / n.max(1) as f64;
    let (width_px, height_px) = set
        .frames
        .first()
        .map(|f| (f.width, f.height))
        .unwrap_or_default();
    Ok(KeyframeReport {
        keyframes: n,
        width_px,
        height_px,
        descriptor_ms: d_ms * k,
        features_ms: f_ms * k,
        check_ms: c_ms * k,
        ms_per_keyframe: (d_ms + f_ms + c_ms) * k,
        cpu_ms_per_keyframe: cpu_ns.map(|c| c as f64 * 1e-6 * k),
        network_ms: network_ms * k,
        kernels: kernels.scaled(k),
        library_kernels_ms: (network_ms + kernels.total_ms()) * k,
    })
}
