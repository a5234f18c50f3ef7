//! Kidnap recovery on a scripted run built from EuRoC ground truth (V1_01_easy, TUM format):
//! the trajectory is cut into four worlds by three kidnaps (two feature collapses, one VIO
//! re-initialisation), each world seen by a simulated VIO in its own gravity-aligned frame with
//! seeded yaw and translation drift. Loops come from ground-truth revisits, with allowed world
//! links w1–w0, w2–w1 and w3–w1 only, so w2 and w3 reach w0 solely through w1 (BFS chaining).

use crate::common;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use relocd_core::params::{GraphDof, PoseGraphParams, VioParams};
use relocd_core::trajectory::{StampedPose, ate_rmse_m, read_tum};
use relocd_core::util::rng::SimRng;
use relocd_flight::daemon::kidnap::{KidnapDetector, KidnapSignal};
use relocd_flight::pose_graph::worlds::{MergeLink, WorldId};
use relocd_flight::pose_graph::{Event, Keyframe, LoopMeasurement, PoseGraph};
use relocd_tools::bench::graph::wall_support;

const WORLDS: usize = 4;
/// World pairs (newer, older) that loops may join.
const LINKS: [(usize, usize); 3] = [(1, 0), (2, 1), (3, 1)];
/// Kidnaps 1 and 3 are feature collapses; kidnap 2 is a VIO re-initialisation (new session).
const SESSION_CHANGE_AT: usize = 2;

struct Config {
    drift: bool,
    false_ratio: f64,
    seed: u64,
}

struct Scenario {
    t_ns: Vec<i64>,
    truth: Vec<Isometry3<f64>>,
    world: Vec<usize>,
    vio: Vec<Isometry3<f64>>,
    /// `world_k_from_gt`: where the ground-truth frame sits in each VIO world.
    offsets: Vec<Isometry3<f64>>,
    /// (query, matched, query_from_matched, is_false), query newer than matched.
    loops: Vec<(usize, usize, Isometry3<f64>, bool)>,
}

fn load_truth() -> Option<Vec<StampedPose>> {
    let Some(dir) = common::shared_data() else {
        common::skip_without_shared("the EuRoC kidnap tests (V1_01 ground truth)");
        return None;
    };
    let path = dir.join("euroc/groundtruth_20hz/V1_01_easy.tum");
    match read_tum(&path) {
        Ok(t) => Some(t),
        Err(e) => panic!("{e}"),
    }
}

fn yaw(r: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), r)
}

fn build(all: &[StampedPose], cfg: &Config) -> Scenario {
    let mut rng = SimRng::new(cfg.seed);
    let poses: Vec<&StampedPose> = all.iter().step_by(4).collect();
    let n = poses.len();
    let world: Vec<usize> = (0..n).map(|i| (i * WORLDS / n).min(WORLDS - 1)).collect();
    let offsets: Vec<Isometry3<f64>> = (0..WORLDS)
        .map(|k| {
            if k == 0 {
                Isometry3::identity()
            } else {
                Isometry3::from_parts(
                    Translation3::new(4.0 * rng.normal(), 4.0 * rng.normal(), 0.5 * rng.normal()),
                    yaw(std::f64::consts::PI * (2.0 * rng.uniform() - 1.0)),
                )
            }
        })
        .collect();
    // A kidnap carries the vehicle away for 2 s: later worlds are shifted in time.
    let t_ns: Vec<i64> = (0..n)
        .map(|i| poses[i].t_ns + world[i] as i64 * 2_000_000_000)
        .collect();
    let truth: Vec<Isometry3<f64>> = poses.iter().map(|p| p.world_from_body).collect();
    // Drift per keyframe step (about 8 cm of travel): a per-world bias plus a random walk; the
    // bias alone is about 2.5 % of the distance travelled in translation and 0.3 deg/m in yaw,
    // a poor VIO (the default noise model assumes 2 % and 0.3 deg/m).
    let (yaw_sigma, t_sigma, drift_scale) = if cfg.drift {
        (0.03f64.to_radians(), 0.003, 2.0)
    } else {
        (0.0, 0.0, 0.0)
    };
    let biases: Vec<(f64, Vector3<f64>)> = (0..WORLDS)
        .map(|_| {
            let dir = Vector3::new(rng.normal(), rng.normal(), 0.3 * rng.normal()).normalize();
            let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
            (
                drift_scale * sign * 0.012f64.to_radians(),
                drift_scale * 0.001 * dir,
            )
        })
        .collect();
    let mut vio = Vec::with_capacity(n);
    let mut seq = Vec::with_capacity(n);
    let mut drifted = truth[0];
    let mut psi = 0.0;
    let mut count = 0;
    for i in 0..n {
        if i == 0 || world[i] != world[i - 1] {
            drifted = truth[i];
            psi = 0.0;
            count = 0;
        } else {
            let (yaw_bias, t_bias) = biases[world[i]];
            psi += yaw_bias + yaw_sigma * rng.normal();
            let step = truth[i].translation.vector - truth[i - 1].translation.vector;
            let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * t_sigma;
            let p = drifted.translation.vector + yaw(psi) * step + t_bias + noise;
            drifted = Isometry3::from_parts(Translation3::from(p), yaw(psi) * truth[i].rotation);
        }
        seq.push(count);
        count += 1;
        vio.push(offsets[world[i]] * drifted);
    }
    // Loops from ground-truth revisits.
    let allowed = |q: usize, m: usize| {
        let (wq, wm) = (world[q], world[m]);
        if wq == wm {
            seq[q] - seq[m] >= 40
        } else {
            LINKS.contains(&(wq, wm))
        }
    };
    let mut loops = Vec::new();
    let mut last_q: Option<usize> = None;
    for q in 0..n {
        if last_q.is_some_and(|l| q - l < 3) {
            continue;
        }
        let best = (0..q)
            .filter(|&m| allowed(q, m))
            .map(|m| {
                let d = truth[q].inverse() * truth[m];
                (m, d.translation.vector.norm(), d.rotation.angle())
            })
            .filter(|&(_, dist, ang)| dist < 1.0 && ang < 45f64.to_radians())
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((m, _, _)) = best {
            let mut q_from_m = truth[q].inverse() * truth[m];
            if cfg.drift {
                let dt = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01;
                let dr =
                    Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.3f64.to_radians();
                q_from_m = Isometry3::new(dt, dr) * q_from_m;
            }
            loops.push((q, m, q_from_m, false));
            last_q = Some(q);
        }
    }
    // Gross false loops: the same measurement, but claimed against a keyframe of the same
    // world that is more than 2 m away.
    let n_false = (loops.len() as f64 * cfg.false_ratio).round() as usize;
    let mut replaced = 0;
    while replaced < n_false {
        let i = rng.below(loops.len());
        if loops[i].3 {
            continue;
        }
        let (q, m, z, _) = loops[i];
        let candidates: Vec<usize> = (0..q)
            .filter(|&c| world[c] == world[m] && allowed(q, c))
            .filter(|&c| (truth[c].translation.vector - truth[q].translation.vector).norm() > 2.0)
            .collect();
        if candidates.is_empty() {
            continue;
        }
        loops[i] = (q, candidates[rng.below(candidates.len())], z, true);
        replaced += 1;
    }
    Scenario {
        t_ns,
        truth,
        world,
        vio,
        offsets,
        loops,
    }
}

/// Feeds the scenario in time order, as the daemon would: VIO samples through the kidnap
/// detector, keyframes, loops as they are found; the graph is updated after every keyframe that
/// brought loops.
fn run(sc: &Scenario, params: PoseGraphParams) -> (PoseGraph, Vec<Event>) {
    let mut graph = PoseGraph::new(params);
    let mut detector = KidnapDetector::new(&VioParams::default());
    let mut events = Vec::new();
    let mut session = 1u64;
    let forward = |signal: Option<KidnapSignal>, graph: &mut PoseGraph, events: &mut Vec<Event>| {
        if let Some(KidnapSignal::NewWorld { t_ns, cause }) = signal {
            events.extend(graph.start_world(t_ns, cause));
        }
    };
    for i in 0..sc.t_ns.len() {
        if i > 0 && sc.world[i] != sc.world[i - 1] {
            if sc.world[i] == SESSION_CHANGE_AT {
                session += 1;
            } else {
                // Features collapse for 1.5 s after the previous keyframe.
                for k in 1..=15 {
                    let t = sc.t_ns[i - 1] + k * 100_000_000;
                    let s = detector.update(t, session, 0).expect("monotonic");
                    forward(s, &mut graph, &mut events);
                }
            }
        }
        let s = detector
            .update(sc.t_ns[i], session, 150)
            .expect("monotonic");
        forward(s, &mut graph, &mut events);
        events.extend(
            graph
                .add_keyframe(Keyframe {
                    id: 1000 + i as u64,
                    t_ns: sc.t_ns[i],
                    vio_session: session,
                    world_from_body: sc.vio[i],
                })
                .expect("valid keyframe"),
        );
        let mut added = false;
        for &(q, m, z, _) in sc.loops.iter().filter(|l| l.0 == i) {
            let l = LoopMeasurement {
                query: 1000 + q as u64,
                matched: 1000 + m as u64,
                query_from_matched: z,
                inliers: 100,
                support: wall_support(),
            };
            events.extend(graph.add_loop(&l).expect("valid loop"));
            added = true;
        }
        if added {
            events.extend(graph.solve().expect("solve").events);
        }
    }
    (graph, events)
}

/// ATE of the corrected keyframes (one rigid alignment for the whole run, all in w0's frame).
fn ate_optimised(graph: &PoseGraph, sc: &Scenario) -> f64 {
    let kfs = graph.corrected_keyframes();
    assert!(kfs.iter().all(|k| k.reference == WorldId(0)), "all in w0");
    let est: Vec<Vector3<f64>> = kfs
        .iter()
        .map(|k| k.ref_from_body.translation.vector)
        .collect();
    let gt: Vec<Vector3<f64>> = sc.truth.iter().map(|t| t.translation.vector).collect();
    ate_rmse_m(&est, &gt).expect("ate")
}

/// ATE of the drifted VIO alone: every world mapped into the ground-truth frame by its true
/// offset (so no merge error, only drift), then one rigid alignment as for the optimised run.
fn ate_drifted(sc: &Scenario) -> f64 {
    let est: Vec<Vector3<f64>> = (0..sc.vio.len())
        .map(|i| {
            (sc.offsets[sc.world[i]].inverse() * sc.vio[i])
                .translation
                .vector
        })
        .collect();
    let gt: Vec<Vector3<f64>> = sc.truth.iter().map(|t| t.translation.vector).collect();
    ate_rmse_m(&est, &gt).expect("ate")
}

/// ATE with every drifted world aligned to the ground truth on its own (for information: the
/// best any rigid placement of the worlds could do without correcting the drift inside them).
fn ate_drifted_per_world(sc: &Scenario) -> f64 {
    let mut sse = 0.0;
    for w in 0..WORLDS {
        let idx: Vec<usize> = (0..sc.vio.len()).filter(|&i| sc.world[i] == w).collect();
        let est: Vec<Vector3<f64>> = idx.iter().map(|&i| sc.vio[i].translation.vector).collect();
        let gt: Vec<Vector3<f64>> = idx
            .iter()
            .map(|&i| sc.truth[i].translation.vector)
            .collect();
        sse += ate_rmse_m(&est, &gt).expect("ate").powi(2) * idx.len() as f64;
    }
    (sse / sc.vio.len() as f64).sqrt()
}

fn loops_per_link(sc: &Scenario) -> Vec<((usize, usize), usize)> {
    let mut out: Vec<((usize, usize), usize)> = Vec::new();
    for &(q, m, _, _) in &sc.loops {
        let key = (sc.world[q], sc.world[m]);
        match out.iter_mut().find(|(k, _)| *k == key) {
            Some((_, c)) => *c += 1,
            None => out.push((key, 1)),
        }
    }
    out
}

fn drift_scenario(dof: GraphDof) -> Option<()> {
    let all = load_truth()?;
    let sc = build(
        &all,
        &Config {
            drift: true,
            false_ratio: 0.0,
            seed: 11,
        },
    );
    let params = PoseGraphParams {
        dof,
        ..PoseGraphParams::default()
    };
    let (mut graph, events) = run(&sc, params);
    for w in 1..WORLDS as u32 {
        let reference = graph.reference_of(WorldId(w));
        assert!(
            matches!(reference, Ok(WorldId(0))),
            "w{w} joined w0: {reference:?}"
        );
    }
    let created = events
        .iter()
        .filter(|e| matches!(e, Event::WorldCreated { .. }))
        .count();
    let kidnaps = events
        .iter()
        .filter(|e| matches!(e, Event::KidnapDetected { .. }))
        .count();
    assert_eq!((created, kidnaps), (WORLDS, 2), "worlds created, kidnaps");
    let w2 = events.iter().find_map(|e| match e {
        Event::WorldsMerged(m) if m.world == WorldId(2) => Some(m.clone()),
        _ => None,
    });
    let w2 = w2.expect("w2 merged");
    assert_eq!(w2.reference, WorldId(0));
    assert_eq!(w2.link, MergeLink::Indirect);
    assert_eq!(w2.path, vec![WorldId(0), WorldId(1), WorldId(2)]);
    let drifted = ate_drifted(&sc);
    let per_world = ate_drifted_per_world(&sc);
    let optimised = ate_optimised(&graph, &sc);
    eprintln!(
        "{dof:?}: {} keyframes, loops per (query world, matched world) {:?}; ATE drifted {drifted:.3} m (each world aligned alone: {per_world:.3} m), optimised {optimised:.3} m",
        sc.vio.len(),
        loops_per_link(&sc)
    );
    assert!(
        optimised <= 0.5 * drifted,
        "optimised ATE {optimised:.3} m is not at most half the drifted {drifted:.3} m"
    );
    Some(())
}

#[test]
fn chained_kidnaps_join_one_set_and_halve_the_ate() {
    drift_scenario(GraphDof::Six);
}

#[test]
fn four_dof_graph_also_halves_the_ate() {
    drift_scenario(GraphDof::Four);
}

#[test]
fn bfs_chaining_is_exact_without_drift() {
    let Some(all) = load_truth() else { return };
    let sc = build(
        &all,
        &Config {
            drift: false,
            false_ratio: 0.0,
            seed: 5,
        },
    );
    let (mut graph, _) = run(&sc, PoseGraphParams::default());
    for w in [2usize, 3] {
        let (reference, pose) = graph.world_pose_bfs(WorldId(w as u32)).expect("bfs pose");
        assert_eq!(reference, WorldId(0));
        let truth = sc.offsets[0] * sc.offsets[w].inverse();
        let err = truth.inverse() * pose;
        let (dt_mm, dr_deg) = (
            err.translation.vector.norm() * 1e3,
            err.rotation.angle().to_degrees(),
        );
        eprintln!("w{w} in w0 by BFS: error {dt_mm:.6} mm, {dr_deg:.6} deg");
        assert!(
            dt_mm <= 1.0 && dr_deg <= 0.01,
            "w{w}: {dt_mm} mm, {dr_deg} deg"
        );
    }
    assert!(
        graph.worlds().direct(WorldId(2), WorldId(0)).is_none(),
        "w2 never met w0"
    );
}

fn false_loop_scenario(dof: GraphDof) -> Option<()> {
    let all = load_truth()?;
    // Every loop enters the graph at once (no second opinion before a join), so the switches
    // alone must cope with the false ones.
    let params = PoseGraphParams {
        dof,
        merge_min_loops: 1,
        ..PoseGraphParams::default()
    };
    let config = |false_ratio| Config {
        drift: true,
        false_ratio,
        seed: 11,
    };
    let clean = build(&all, &config(0.0));
    let dirty = build(&all, &config(0.1));
    let (g_clean, _) = run(&clean, params.clone());
    let (g_dirty, events) = run(&dirty, params);
    let ate_clean = ate_optimised(&g_clean, &clean);
    let ate_dirty = ate_optimised(&g_dirty, &dirty);
    let switches = g_dirty.loop_switches();
    let mut false_switches = Vec::new();
    let mut true_switches = Vec::new();
    for (&(q, m, _, is_false), &(sq, sm, s)) in dirty.loops.iter().zip(&switches) {
        assert_eq!((1000 + q as u64, 1000 + m as u64), (sq, sm));
        if is_false {
            false_switches.push(s);
        } else {
            true_switches.push(s);
        }
    }
    let off_events = events
        .iter()
        .filter(|e| matches!(e, Event::LoopSwitchedOff { .. }))
        .count();
    let max_false = false_switches.iter().cloned().fold(0.0, f64::max);
    let true_mean = true_switches.iter().sum::<f64>() / true_switches.len() as f64;
    eprintln!(
        "{dof:?}: {} loops, {} false: ATE clean {ate_clean:.3} m, with false loops {ate_dirty:.3} m; false switches {false_switches:.3?}; true switches mean {true_mean:.3}; {off_events} switched-off events",
        dirty.loops.len(),
        false_switches.len()
    );
    assert!(!false_switches.is_empty());
    assert!(
        ate_dirty <= ate_clean + 0.05,
        "false loops moved the ATE from {ate_clean:.3} to {ate_dirty:.3} m"
    );
    assert!(max_false < 0.1, "a false loop kept switch {max_false:.3}");
    assert!(off_events >= false_switches.len());
    Some(())
}

#[test]
fn false_loops_are_switched_off() {
    false_loop_scenario(GraphDof::Six);
}

#[test]
fn false_loops_are_switched_off_in_4dof() {
    false_loop_scenario(GraphDof::Four);
}
