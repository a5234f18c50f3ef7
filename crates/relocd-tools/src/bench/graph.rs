//! `relocd bench graph`: pose-graph update time on a scripted multi-world run.

use std::sync::Arc;

use nalgebra::{Isometry3, Translation3, Vector3};

use relocd_core::params::PoseGraphParams;
use relocd_core::util::pose::yaw_rotation;
use relocd_core::util::rng::SimRng;
use relocd_core::util::stats::{PointSpread, percentile};
use relocd_flight::pose_graph::worlds::{NewWorldCause, WorldId};
use relocd_flight::pose_graph::{
    Keyframe, LoopMeasurement, PoseGraph, PoseGraphError, SolveReport,
};

/// Settings of `relocd bench graph`.
#[derive(Clone, Debug)]
pub struct GraphBenchConfig {
    pub worlds: usize,
    pub keyframes: usize,
    /// Loops in the graph before the timed updates (one per world links it to an older world).
    pub initial_loops: usize,
    /// Timed updates: each adds one loop from the newest world and re-solves.
    pub updates: usize,
    pub seed: u64,
}

/// Figures of `relocd bench graph`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct GraphBenchReport {
    pub dof: &'static str,
    pub worlds: usize,
    pub keyframes: usize,
    pub loops: usize,
    /// Nodes and factors of the reduced graph at the last update.
    pub graph_nodes: usize,
    pub graph_factors: usize,
    pub updates: usize,
    pub ms_first_solve: f64,
    pub ms_per_update_median: f64,
    pub ms_per_update_p90: f64,
    pub ms_per_update_max: f64,
    pub iterations_median: usize,
    pub worlds_in_reference_set: usize,
}

/// Ground truth of the benchmark: a smooth closed curve over a 20 m × 16 m area.
fn bench_truth(i: usize) -> Isometry3<f64> {
    let s = i as f64;
    let p = Vector3::new(
        10.0 * (0.0031 * s).sin(),
        8.0 * (0.0047 * s + 1.0).sin(),
        1.5 + 0.5 * (0.011 * s).sin(),
    );
    let v = Vector3::new(
        0.031 * (0.0031 * s).cos(),
        0.0376 * (0.0047 * s + 1.0).cos(),
        0.0,
    );
    Isometry3::from_parts(Translation3::from(p), yaw_rotation(v.y.atan2(v.x)))
}

/// Times graph updates on a scripted multi-world run: `worlds` VIO frames with seeded drift,
/// loops with the true relative pose plus noise, the graph solved once, then `updates` times
/// "add a loop, solve" timed on their own.
pub fn bench_graph(
    params: PoseGraphParams,
    cfg: &GraphBenchConfig,
) -> Result<GraphBenchReport, PoseGraphError> {
    let mut rng = SimRng::new(cfg.seed);
    let worlds = cfg.worlds.max(1);
    let per_world = (cfg.keyframes / worlds).max(2);
    let dof = params.dof;
    let mut graph = PoseGraph::new(params);
    let mut truth: Vec<Isometry3<f64>> = Vec::with_capacity(per_world * worlds);
    for w in 0..worlds {
        let offset = Isometry3::from_parts(
            Translation3::new(5.0 * rng.normal(), 5.0 * rng.normal(), 0.0),
            yaw_rotation(std::f64::consts::PI * (2.0 * rng.uniform() - 1.0)),
        );
        let start = w * per_world;
        let mut drifted = bench_truth(start);
        let mut yaw = 0.0;
        for i in start..start + per_world {
            let gt = bench_truth(i);
            if i > start {
                yaw += 0.0002 + 0.0005 * rng.normal();
                let step = gt.translation.vector - truth[i - 1].translation.vector;
                let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.003;
                drifted = Isometry3::from_parts(
                    Translation3::from(
                        drifted.translation.vector + yaw_rotation(yaw) * step + noise,
                    ),
                    yaw_rotation(yaw) * gt.rotation,
                );
            }
            truth.push(gt);
            if i == start && w > 0 {
                graph.start_world(
                    i as i64 * 200_000_000,
                    NewWorldCause::SessionChange {
                        from: w as u64,
                        to: w as u64 + 1,
                    },
                );
            }
            graph.add_keyframe(Keyframe {
                id: i as u64,
                t_ns: i as i64 * 200_000_000,
                vio_session: w as u64 + 1,
                world_from_body: offset * drifted,
            })?;
        }
    }
    let min_gap = graph.params().min_loop_gap as usize;
    let add = |graph: &mut PoseGraph, rng: &mut SimRng, q: usize, m: usize| {
        let noise = Isometry3::new(
            Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01,
            Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.003,
        );
        let l = LoopMeasurement {
            query: q as u64,
            matched: m as u64,
            query_from_matched: noise * truth[q].inverse() * truth[m],
            inliers: 100,
            support: wall_support(),
        };
        // Random pairs may repeat or fall too close; those are skipped like any rejected loop.
        graph.add_loop(&l).is_ok()
    };
    let mut loops = 0;
    let mut attempts = 0;
    for w in 1..worlds {
        let other = rng.below(w);
        let q = w * per_world + rng.below(per_world);
        let m = other * per_world + rng.below(per_world);
        loops += usize::from(add(&mut graph, &mut rng, q, m));
    }
    while loops < cfg.initial_loops && attempts < 100 * cfg.initial_loops {
        attempts += 1;
        let w = rng.below(worlds);
        let q = w * per_world + rng.below(per_world);
        let m = w * per_world + rng.below(per_world);
        if q.abs_diff(m) >= min_gap {
            loops += usize::from(add(&mut graph, &mut rng, q.max(m), q.min(m)));
        }
    }
    let t0 = std::time::Instant::now();
    graph.solve()?;
    let ms_first_solve = t0.elapsed().as_secs_f64() * 1e3;
    let newest = (worlds - 1) * per_world;
    let mut times = Vec::with_capacity(cfg.updates);
    let mut iterations = Vec::with_capacity(cfg.updates);
    let mut last = SolveReport::default();
    attempts = 0;
    while times.len() < cfg.updates && attempts < 100 * cfg.updates {
        attempts += 1;
        let q = newest + rng.below(per_world);
        let m = rng.below(truth.len());
        let t = std::time::Instant::now();
        if !add(&mut graph, &mut rng, q, m) {
            continue;
        }
        last = graph.solve()?;
        let _published = Arc::new(graph.corrections());
        times.push(t.elapsed().as_secs_f64() * 1e3);
        iterations.push(last.iterations);
    }
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    iterations.sort_unstable();
    let in_reference = (0..worlds as u32)
        .filter(|&w| matches!(graph.reference_of(WorldId(w)), Ok(WorldId(0))))
        .count();
    Ok(GraphBenchReport {
        dof: dof.word(),
        worlds,
        keyframes: graph.keyframe_count(),
        loops: graph.loop_count(),
        graph_nodes: last.nodes,
        graph_factors: last.factors,
        updates: times.len(),
        ms_first_solve,
        ms_per_update_median: percentile(&sorted, 0.5),
        ms_per_update_p90: percentile(&sorted, 0.9),
        ms_per_update_max: sorted.last().copied().unwrap_or(f64::NAN),
        iterations_median: iterations.get(iterations.len() / 2).copied().unwrap_or(0),
        worlds_in_reference_set: in_reference,
    })
}

/// A synthetic loop's inliers: a wall 2 m ahead of the query (FLU), 2 m wide and 1 m high
/// (the graph tests' loops use it too).
pub fn wall_support() -> PointSpread {
    PointSpread::uniform_box(
        100,
        Vector3::new(2.0, 0.0, 0.0),
        Vector3::new(0.0, 2.0, 1.0),
    )
}
