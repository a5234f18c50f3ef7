//! `relocd bench memory`: resident memory of the keyframe stores a long flight fills (the loop
//! detector's descriptors, the `verify` stage's features, the pose graph's keyframes), filled
//! with the daemon's own types.

use nalgebra::Isometry3;

use relocd_core::params::Params;
use relocd_core::util::process;
use relocd_core::util::rng::SimRng;
use relocd_flight::daemon::verify::KeyframeStore;
use relocd_flight::geometry::calibration::RectifiedCamera;
use relocd_flight::geometry::{GeometryError, KeyframeFeatures};
use relocd_flight::place::detector::{KeyframeRef, LoopDetector, PlaceError};
use relocd_flight::pose_graph::worlds::WorldId;
use relocd_flight::pose_graph::{Keyframe, PoseGraph, PoseGraphError};

#[derive(Debug, thiserror::Error)]
pub enum MemoryBenchError {
    #[error("loop detector: {0}")]
    Place(#[from] PlaceError),
    #[error("pose graph: {0}")]
    Graph(#[from] PoseGraphError),
    #[error("keyframe features: {0}")]
    Features(#[from] GeometryError),
}

/// Figures of `relocd bench memory`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MemoryReport {
    pub keyframes: usize,
    pub features_per_keyframe: usize,
    /// What the stores say they hold, per keyframe.
    pub bytes_per_keyframe: f64,
    /// Resident memory before and after filling the stores, and the process's peak (MiB).
    pub rss_before_mb: f64,
    pub rss_after_mb: f64,
    pub peak_rss_mb: f64,
}

/// Fills the stores a long flight fills (the loop detector's descriptors, the `verify` stage's
/// keyframe features, the pose graph's keyframes) with `keyframes` keyframes of the given
/// size, with the daemon's own types, and measures the process's resident memory.
pub fn bench_memory(
    params: &Params,
    keyframes: usize,
    features: usize,
    dim: usize,
) -> Result<MemoryReport, MemoryBenchError> {
    let before = process::rss_mb().unwrap_or(0.0);
    let camera = euroc_camera();
    let mut rng = SimRng::new(7);
    let mut detector = LoopDetector::new(dim, &params.place_recognition);
    let mut graph = PoseGraph::new(params.pose_graph.clone());
    let mut store = KeyframeStore::default();
    for k in 0..keyframes {
        let d = synthetic_descriptor(&mut rng, dim);
        let t_ns = k as i64 * 100_000_000;
        let kf = KeyframeRef {
            id: k as u64,
            world: 0,
            t_ns,
        };
        detector.add(kf, &d)?;
        graph.add_keyframe(Keyframe {
            id: k as u64,
            t_ns,
            vio_session: 1,
            world_from_body: Isometry3::translation(k as f64 * 0.1, 0.0, 0.0),
        })?;
        let f = synthetic_features(&mut rng, &camera, features)?;
        store.insert(k as u64, f, (t_ns, WorldId(0), Isometry3::identity()));
    }
    let held = store.stored_bytes() + detector.memory_bytes();
    let after = process::rss_mb().unwrap_or(0.0);
    Ok(MemoryReport {
        keyframes,
        features_per_keyframe: features,
        bytes_per_keyframe: held as f64 / keyframes.max(1) as f64,
        rss_before_mb: before,
        rss_after_mb: after,
        peak_rss_mb: process::peak_rss_mb().unwrap_or(after),
    })
}

/// EuRoC's 752×480 rectified left camera: its size bounds the stored keypoints.
pub(crate) fn euroc_camera() -> RectifiedCamera {
    RectifiedCamera {
        width_px: 752,
        height_px: 480,
        f_px: 435.0,
        cx_px: 367.0,
        cy_px: 252.0,
        baseline_m: 0.11,
        body_from_cam: Isometry3::identity(),
    }
}

/// A random unit descriptor of `dim` values.
pub(crate) fn synthetic_descriptor(rng: &mut SimRng, dim: usize) -> Vec<f32> {
    let mut d: Vec<f32> = (0..dim).map(|_| rng.normal() as f32).collect();
    let n = d.iter().map(|x| x * x).sum::<f32>().sqrt();
    d.iter_mut().for_each(|x| *x /= n);
    d
}

/// `n` random features in `camera`'s image, half of them with a stereo depth.
pub(crate) fn synthetic_features(
    rng: &mut SimRng,
    camera: &RectifiedCamera,
    n: usize,
) -> Result<KeyframeFeatures, GeometryError> {
    let (w, h) = (
        f64::from(camera.width_px) - 1.0,
        f64::from(camera.height_px) - 1.0,
    );
    KeyframeFeatures::from_parts(
        camera.clone(),
        (0..n)
            .map(|_| [(rng.uniform() * w) as f32, (rng.uniform() * h) as f32])
            .collect(),
        (0..n).map(|_| [rng.below(256) as u8; 32]).collect(),
        (0..n)
            .map(|i| {
                if i % 2 == 0 {
                    1.0 + rng.uniform() as f32
                } else {
                    f32::NAN
                }
            })
            .collect(),
    )
}
