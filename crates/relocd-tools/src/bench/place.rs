//! `relocd bench descriptor` and `bench index`: descriptor networks per frame, and descriptor
//! index search per query with its recall against exact search and the machine's read
//! bandwidth.

use std::path::Path;
use std::time::Instant;

use opencv::core::Mat;
use opencv::prelude::*;

use relocd_core::params::{ExecutionProvider, IndexMode};
use relocd_core::util::rng::SimRng;
use relocd_core::util::stats::percentile_of;
use relocd_flight::place::descriptor::{Descriptor, DescriptorError};
use relocd_flight::place::detector::{DescriptorIndex, PlaceError, dot_f32, sum_f32};

#[derive(Debug, thiserror::Error)]
pub enum PlaceBenchError {
    #[error(transparent)]
    Descriptor(#[from] DescriptorError),
    #[error(transparent)]
    Index(#[from] PlaceError),
    #[error("making the benchmark frame")]
    Frame(#[source] opencv::Error),
}

/// Median milliseconds per `describe` of a 752x480 frame (resize included) after one warm-up.
pub fn time_descriptor(d: &mut Descriptor, iterations: usize) -> Result<f64, PlaceBenchError> {
    let (w, h) = (752, 480);
    let data: Vec<u8> = (0..w * h).map(|i| ((i % w) ^ (i / w)) as u8).collect();
    let frame = Mat::new_rows_cols_with_data(h, w, &data)
        .and_then(|m| m.try_clone())
        .map_err(PlaceBenchError::Frame)?;
    d.describe(&frame)?;
    let mut ms = Vec::with_capacity(iterations);
    for _ in 0..iterations.max(1) {
        let t = Instant::now();
        d.describe(&frame)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(percentile_of(&mut ms, 0.5))
}

/// Deterministic synthetic descriptors, clustered like descriptors of places, for the index
/// benchmark and tests.
pub struct SyntheticDescriptors(SimRng);

impl SyntheticDescriptors {
    pub fn new(seed: u64) -> Self {
        Self(SimRng::new(seed))
    }

    /// Uniform in [-1, 1).
    fn uniform(&mut self) -> f32 {
        (self.0.uniform() * 2.0 - 1.0) as f32
    }

    /// `centre + noise * U(-1, 1)` per dimension, L2-normalised.
    pub fn unit_near(&mut self, centre: &[f32], noise: f32, out: &mut Vec<f32>) {
        out.clear();
        out.extend(centre.iter().map(|c| c + noise * self.uniform()));
        let n = out
            .iter()
            .map(|x| x * x)
            .sum::<f32>()
            .sqrt()
            .max(f32::MIN_POSITIVE);
        out.iter_mut().for_each(|x| *x /= n);
    }
}

/// Places (cluster centres) per 1,000 rows, member noise and revisit noise of the synthetic map:
/// members of one place have cosine about 0.6, a revisit about 0.9 to its source keyframe.
const ROWS_PER_PLACE: usize = 200;
const MEMBER_NOISE: f32 = 0.06;
const REVISIT_NOISE: f32 = 0.04;

/// Timing and recall of one index benchmark.
#[derive(Clone, Debug)]
pub struct IndexBench {
    pub rows: usize,
    pub ms_per_query: f64,
    /// Recall@1 against exact f32 search.
    pub recall_at_1: f64,
    pub memory_bytes: usize,
}

/// Fills an index with a synthetic map of `rows` unit descriptors and returns it with `queries`
/// revisit queries (noisy copies of random rows).
pub fn synthetic_map(
    dim: usize,
    rows: usize,
    queries: usize,
    mode: IndexMode,
    shortlist: usize,
) -> Result<(DescriptorIndex, Vec<Vec<f32>>), PlaceBenchError> {
    let mut rng = SyntheticDescriptors::new(0x9E37_79B9_7F4A_7C15);
    let zero = vec![0f32; dim];
    let mut centres = Vec::new();
    let mut v = Vec::with_capacity(dim);
    for _ in 0..rows.div_ceil(ROWS_PER_PLACE) {
        rng.unit_near(&zero, 1.0, &mut v);
        centres.push(v.clone());
    }
    let mut index = DescriptorIndex::new(dim, mode, shortlist);
    index.reserve(rows);
    let mut sources = Vec::with_capacity(queries);
    let stride = (rows / queries.max(1)).max(1);
    for i in 0..rows {
        rng.unit_near(&centres[i % centres.len()], MEMBER_NOISE, &mut v);
        index.push(&v)?;
        if i % stride == stride / 2 && sources.len() < queries {
            sources.push(v.clone());
        }
    }
    let qs = sources
        .iter()
        .map(|s| {
            let mut q = Vec::with_capacity(dim);
            rng.unit_near(s, REVISIT_NOISE, &mut q);
            q
        })
        .collect();
    Ok((index, qs))
}

/// Exact best row of each query over the f32 rows, scanning the index once in cache-sized blocks.
pub fn exact_best_rows(index: &DescriptorIndex, queries: &[Vec<f32>]) -> Vec<usize> {
    let mut best = vec![(f32::NEG_INFINITY, 0usize); queries.len()];
    const BLOCK: usize = 256;
    for start in (0..index.len()).step_by(BLOCK) {
        for row in start..(start + BLOCK).min(index.len()) {
            let Some(r) = index.row_f32(row) else {
                continue;
            };
            for (b, q) in best.iter_mut().zip(queries) {
                let s = dot_f32(q, r);
                if s > b.0 {
                    *b = (s, row);
                }
            }
        }
    }
    best.into_iter().map(|b| b.1).collect()
}

/// Times `search(k = 1)` per query and its recall@1 against `truth`.
pub fn time_search(
    index: &DescriptorIndex,
    queries: &[Vec<f32>],
    truth: &[usize],
) -> Result<(f64, f64), PlaceBenchError> {
    let t = Instant::now();
    let mut found = Vec::with_capacity(queries.len());
    for q in queries {
        found.push(index.search(q, 1, |_| true)?.first().map(|h| h.row));
    }
    let ms = t.elapsed().as_secs_f64() * 1e3 / queries.len().max(1) as f64;
    let hits = found
        .iter()
        .zip(truth)
        .filter(|(f, t)| **f == Some(**t))
        .count();
    Ok((ms, hits as f64 / truth.len().max(1) as f64))
}

/// Single-thread sequential read bandwidth in GB/s: the best of three sums over `data`.
pub fn read_bandwidth_gbps(data: &[f32]) -> f64 {
    let mut best = f64::INFINITY;
    let mut sink = 0f32;
    for _ in 0..3 {
        let t = Instant::now();
        sink += sum_f32(std::hint::black_box(data));
        best = best.min(t.elapsed().as_secs_f64());
    }
    std::hint::black_box(sink);
    (data.len() * 4) as f64 / best / 1e9
}

/// `bench descriptor`: ms per frame, one thread, of the 512-D network at 320x240 and 640x480, the
/// 1536-D one and the VGG16-shaped one at 320x240, all in one run. Prints a line per figure and
/// returns the figures keyed as the JSON output.
pub fn bench_descriptor(
    models: &Path,
    ort_library: &str,
    iterations: usize,
    print: &mut dyn FnMut(&str),
) -> Result<serde_json::Value, PlaceBenchError> {
    let runs = [
        (
            "ms_512_320x240",
            "relocd_netvlad_512.onnx",
            320,
            240,
            iterations,
        ),
        (
            "ms_512_640x480",
            "relocd_netvlad_512.onnx",
            640,
            480,
            iterations,
        ),
        (
            "ms_1536_320x240",
            "relocd_netvlad_1536.onnx",
            320,
            240,
            iterations,
        ),
        // About 100x slower: fewer runs.
        (
            "ms_vgg16_320x240",
            "relocd_vgg16_netvlad_512.onnx",
            320,
            240,
            iterations.div_ceil(5),
        ),
    ];
    let mut out = serde_json::Map::new();
    let mut ms_of = std::collections::HashMap::new();
    for (key, file, w, h, n) in runs {
        let mut d = Descriptor::open(
            &models.join(file),
            ort_library,
            w,
            h,
            1,
            ExecutionProvider::Cpu,
        )?;
        let ms = time_descriptor(&mut d, n)?;
        print(&format!(
            "{key:<18} {ms:8.2} ms  ({file}, {}-D, median of {n}, 1 thread)",
            d.dim()
        ));
        ms_of.insert(key, ms);
        out.insert(key.to_string(), serde_json::json!(ms));
    }
    if let (Some(a), Some(b)) = (ms_of.get("ms_512_320x240"), ms_of.get("ms_vgg16_320x240")) {
        print(&format!(
            "512-D MobileNetV2 / VGG16-shaped time at 320x240: {:.3}",
            a / b
        ));
    }
    Ok(serde_json::Value::Object(out))
}

/// `bench index`: the machine's single-thread read bandwidth; 4,000 x 512 exact (and compact)
/// search; `large_rows` x 512 approximate search with recall@1 against exact. Prints a line per
/// figure and returns the JSON figures.
pub fn bench_index(
    large_rows: usize,
    queries: usize,
    shortlist: usize,
    print: &mut dyn FnMut(&str),
) -> Result<serde_json::Value, PlaceBenchError> {
    let dim = 512;
    let buffer = vec![1f32; 1 << 28];
    let gbps = read_bandwidth_gbps(&buffer);
    drop(buffer);
    print(&format!(
        "memory read bandwidth (1 thread, 1 GiB sum): {gbps:.2} GB/s"
    ));
    let (small, qs) = synthetic_map(dim, 4000, queries, IndexMode::Exact, 1)?;
    let truth = exact_best_rows(&small, &qs);
    let (ms_4k, _) = time_search(&small, &qs, &truth)?;
    let mb = small.memory_bytes() as f64 / 1e6;
    print(&format!(
        "4,000 x {dim} exact f32: {ms_4k:.3} ms/query ({mb:.1} MB; {:.3} ms at the measured bandwidth)",
        mb / 1e3 / gbps * 1e3
    ));
    drop(small);
    let (compact, qs) = synthetic_map(dim, 4000, queries, IndexMode::Compact, 1)?;
    let (ms_c, rec_c) = time_search(&compact, &qs, &truth)?;
    print(&format!(
        "4,000 x {dim} compact int8: {ms_c:.3} ms/query, recall@1 vs exact {rec_c:.3} ({:.1} MB)",
        compact.memory_bytes() as f64 / 1e6
    ));
    drop(compact);
    let t = Instant::now();
    let (big, qs) = synthetic_map(dim, large_rows, queries, IndexMode::Approximate, shortlist)?;
    print(&format!(
        "built a {large_rows} x {dim} synthetic map in {:.1} s ({:.2} GB)",
        t.elapsed().as_secs_f64(),
        big.memory_bytes() as f64 / 1e9
    ));
    let truth = exact_best_rows(&big, &qs);
    let (ms_1m, recall_1m) = time_search(&big, &qs, &truth)?;
    let f32_gb = (large_rows * dim * 4) as f64 / 1e9;
    print(&format!(
        "{large_rows} x {dim} approximate (sign codes + f32 re-rank of {shortlist}): {ms_1m:.2} ms/query, \
         recall@1 vs exact {recall_1m:.3} over {} queries; an exact f32 scan needs at least {:.1} ms at the measured bandwidth",
        qs.len(),
        f32_gb / gbps * 1e3
    ));
    Ok(serde_json::json!({
        "ms_per_query_4k": ms_4k,
        "ms_per_query_1m": ms_1m,
        "recall_at_1_1m": recall_1m,
        "memory_bandwidth_gbps": gbps,
    }))
}
