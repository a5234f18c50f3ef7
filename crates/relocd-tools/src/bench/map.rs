//! `relocd bench map`: a map file of many keyframes (synthetic, of the daemon's own types and
//! sizes) is written as a flight writes it, then loaded as the `map` thread loads it at
//! start-up: the quick checks, SQLite's integrity check, every keyframe against its checksum,
//! the map poses; then handed to a loop detector and a pose graph as the stages take it. The
//! file is synced to disk before the load is timed; its pages are still in the page cache (a
//! cold read is bound by the storage: 900 MB at 100 MB/s from an SD card is 9 s).

use std::path::Path;
use std::time::Instant;

use nalgebra::Isometry3;

use super::memory::{MemoryBenchError, euroc_camera, synthetic_descriptor, synthetic_features};
use relocd_core::params::Params;
use relocd_core::util::rng::SimRng;
use relocd_flight::map_store::{MapKeyframe, MapStore, MapStoreError, WriteBatch};
use relocd_flight::place::detector::{KeyframeRef, LoopDetector};
use relocd_flight::pose_graph::{Keyframe, PoseGraph};

#[derive(Debug, thiserror::Error)]
pub enum MapBenchError {
    #[error(transparent)]
    Store(#[from] MapStoreError),
    #[error(transparent)]
    Fill(#[from] MemoryBenchError),
}

/// Figures of `relocd bench map`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MapBenchReport {
    pub keyframes: usize,
    pub features_per_keyframe: usize,
    /// Writing, in transactions of `batch` keyframes (s).
    pub write_s: f64,
    pub batch: usize,
    pub file_bytes: u64,
    pub bytes_per_keyframe: f64,
    /// Opening and checking the file, reading and checking every keyframe (s).
    pub read_s: f64,
    /// Handing the keyframes to a loop detector and a pose graph (s).
    pub handover_s: f64,
    /// `read_s + handover_s`: from the file to a map the daemon relocalizes in.
    pub load_s: f64,
}

/// Writes `keyframes` keyframes of `features` features into a new map in `dir`, then loads it.
pub fn bench_map(
    dir: &Path,
    keyframes: usize,
    features: usize,
    print: &mut dyn FnMut(&str),
) -> Result<MapBenchReport, MapBenchError> {
    const BATCH: usize = 50;
    const DIM: usize = 512;
    let file = dir.join("bench.relocd");
    let camera = euroc_camera();
    let mut store = MapStore::create(&file, "bench", &camera)?;
    let mut rng = SimRng::new(11);
    let started = Instant::now();
    let mut written = 0;
    while written < keyframes {
        let n = BATCH.min(keyframes - written);
        let mut batch = WriteBatch::default();
        for k in written..written + n {
            batch.keyframes.push(MapKeyframe {
                id: k as u64 + 1,
                t_ns: k as i64 * 100_000_000,
                world: 0,
                world_from_body: Isometry3::translation(k as f64 * 0.1, 0.0, 1.0),
                descriptor: synthetic_descriptor(&mut rng, DIM),
                features: synthetic_features(&mut rng, &camera, features)
                    .map_err(MemoryBenchError::from)?,
            });
        }
        store.write(&batch)?;
        written += n;
        if written % (keyframes / 10).max(1) < n {
            print(&format!(
                "bench map: {written} of {keyframes} keyframes written"
            ));
        }
    }
    store.checkpoint()?;
    drop(store);
    let write_s = started.elapsed().as_secs_f64();
    // On the disk before the load is timed, as a map of an earlier flight is (the kernel's
    // write-back would otherwise run during the load); its pages stay in the page cache.
    if let Ok(f) = std::fs::File::open(&file) {
        let _ = f.sync_all();
    }
    let file_bytes = std::fs::metadata(&file).map(|m| m.len()).unwrap_or(0);

    let started = Instant::now();
    let store = MapStore::open_header(&file, false)?;
    store.check()?;
    let prior = store.prior_map()?;
    let read_s = started.elapsed().as_secs_f64();
    let started = Instant::now();
    let params = Params::default();
    let mut detector = LoopDetector::new(DIM, &params.place_recognition);
    let mut graph_keyframes = Vec::with_capacity(prior.keyframes.len());
    let mut features_held = Vec::with_capacity(prior.keyframes.len());
    for k in prior.keyframes {
        let r = KeyframeRef {
            id: k.id,
            world: 0,
            t_ns: k.t_ns,
        };
        detector
            .add_prior(r, &k.descriptor)
            .map_err(MemoryBenchError::from)?;
        graph_keyframes.push(Keyframe {
            id: k.id,
            t_ns: k.t_ns,
            vio_session: u64::MAX,
            world_from_body: k.map_from_body,
        });
        features_held.push(k.features);
    }
    let mut graph = PoseGraph::new(params.pose_graph.clone());
    graph
        .load_prior(prior.next_world, graph_keyframes, None)
        .map_err(MemoryBenchError::from)?;
    let handover_s = started.elapsed().as_secs_f64();
    drop(features_held);
    Ok(MapBenchReport {
        keyframes,
        features_per_keyframe: features,
        write_s,
        batch: BATCH,
        file_bytes,
        bytes_per_keyframe: file_bytes as f64 / keyframes.max(1) as f64,
        read_s,
        handover_s,
        load_s: read_s + handover_s,
    })
}
