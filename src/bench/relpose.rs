//! `relocd bench relpose`: loop-pair geometry per stage, one thread, from raw stereo images.

use crate::eval::relpose::{EvalError, PairSet};
use crate::geometry::{StageTimes, StereoFrontend, relative_pose_timed};
use crate::params::GeometryParams;
use crate::util::process::thread_cpu_ns;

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
