//! Pose graph inputs, the solver thread and the corrected output on small scripted runs (no
//! data files needed).

use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use relocd_core::params::{KidnapOutput, PoseGraphParams};
use relocd_core::util::stats::PointSpread;
use relocd_flight::daemon::kidnap::TrackingState;
use relocd_flight::daemon::output::{OutputDecision, PoseCorrector, output_decision};
use relocd_flight::pose_graph::worlds::{MergeLink, NewWorldCause, WorldId};
use relocd_flight::pose_graph::{
    Corrections, Event, GraphInput, GraphSolver, Keyframe, LoopMeasurement, PoseGraph,
    PoseGraphError, WorldCorrection,
};
use relocd_tools::bench::graph::wall_support;

/// Ground truth on a circle of radius 3 m, one keyframe every 5 degrees, facing along the path.
fn circle(i: usize) -> Isometry3<f64> {
    let a = (i as f64 * 5.0).to_radians();
    Isometry3::from_parts(
        Translation3::new(3.0 * a.cos(), 3.0 * a.sin(), 1.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a + std::f64::consts::FRAC_PI_2),
    )
}

fn keyframe(id: u64, session: u64, world_from_body: Isometry3<f64>) -> Keyframe {
    Keyframe {
        id,
        t_ns: id as i64 * 100_000_000,
        vio_session: session,
        world_from_body,
    }
}

fn graph_with_one_world(n: usize) -> PoseGraph {
    let mut g = PoseGraph::new(PoseGraphParams::default());
    for i in 0..n {
        g.add_keyframe(keyframe(i as u64, 1, circle(i)))
            .expect("valid keyframe");
    }
    g
}

#[test]
fn degenerate_input_is_rejected_with_a_reason() {
    let mut g = graph_with_one_world(100);
    let identity = Isometry3::identity();
    let lp = |query, matched, query_from_matched| LoopMeasurement {
        query,
        matched,
        query_from_matched,
        inliers: 80,
        support: wall_support(),
    };
    let self_loop = g.add_loop(&lp(50, 50, identity));
    assert!(
        matches!(self_loop, Err(PoseGraphError::SelfLoop { id: 50 })),
        "{self_loop:?}"
    );
    let adjacent = g.add_loop(&lp(51, 50, identity));
    assert!(
        matches!(adjacent, Err(PoseGraphError::TooClose { gap: 1, .. })),
        "{adjacent:?}"
    );
    let mut nan = identity;
    nan.translation.vector.x = f64::NAN;
    let e = g.add_loop(&lp(90, 10, nan)).expect_err("NaN loop");
    assert!(e.to_string().contains("query_from_matched"), "{e}");
    let e = g.add_loop(&lp(90, 777, identity)).expect_err("unknown");
    assert!(
        matches!(
            e,
            PoseGraphError::UnknownKeyframe {
                query: 90,
                matched: 777,
                role: "matched",
                id: 777
            }
        ),
        "{e:?}"
    );
    assert!(
        e.to_string().contains("matched keyframe 777 is unknown"),
        "{e}"
    );
    let mut nan_kf = keyframe(500, 1, identity);
    nan_kf.world_from_body.rotation =
        UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
    assert!(matches!(
        g.add_keyframe(nan_kf),
        Err(PoseGraphError::NonFiniteKeyframe { id: 500 })
    ));
    assert!(matches!(
        g.add_keyframe(keyframe(3, 1, identity)),
        Err(PoseGraphError::DuplicateKeyframe { id: 3 })
    ));
    assert_eq!(g.loop_count(), 0, "rejected loops leave no trace");
    // A genuine loop is still accepted and the graph solves.
    let truth = circle(90).inverse() * circle(18);
    g.add_loop(&lp(90, 18, truth)).expect("valid loop");
    assert!(matches!(
        g.add_loop(&lp(18, 90, truth.inverse())),
        Err(PoseGraphError::DuplicateLoop {
            query: 18,
            matched: 90
        })
    ));
    let report = g.solve().expect("solve");
    assert_eq!((report.nodes, report.loops), (4, 1));
}

#[test]
fn a_new_vio_session_starts_a_world() {
    let mut g = graph_with_one_world(10);
    let events = g
        .add_keyframe(keyframe(10, 2, Isometry3::identity()))
        .expect("valid keyframe");
    assert_eq!(
        events,
        vec![Event::WorldCreated {
            world: WorldId(1),
            t_ns: 1_000_000_000,
            cause: NewWorldCause::SessionChange { from: 1, to: 2 }
        }]
    );
    assert_eq!(g.worlds().current(), Some(WorldId(1)));
}

/// Waits until the published corrections cover `loops` loops.
fn wait_for(solver: &GraphSolver, loops: usize) -> Arc<Corrections> {
    let rx = solver.corrections();
    let start = Instant::now();
    loop {
        let c = rx.borrow().clone();
        if c.loops == loops && c.version > 0 {
            return c;
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "solver did not publish"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn solver_thread_merges_a_kidnapped_world_and_flags_the_reset() {
    let solver = GraphSolver::spawn(PoseGraphParams::default()).expect("spawn");
    let params = PoseGraphParams::default();
    let mut corrector = PoseCorrector::new(&params);
    // World 0: keyframes 0..60 in the ground-truth frame.
    for i in 0..60 {
        solver
            .send(GraphInput::Keyframe(keyframe(i, 1, circle(i as usize))))
            .expect("send");
    }
    // Kidnap: world 1's VIO frame is the truth frame moved by w1_from_gt.
    let w1_from_gt = Isometry3::new(Vector3::new(5.0, -2.0, 0.0), Vector3::new(0.0, 0.0, 1.2));
    solver
        .send(GraphInput::NewWorld {
            t_ns: 6_000_000_000,
            cause: NewWorldCause::FeatureCollapse {
                features: 0,
                below_for_s: 0.5,
            },
        })
        .expect("send");
    for i in 60..140 {
        solver
            .send(GraphInput::Keyframe(keyframe(
                i,
                1,
                w1_from_gt * circle(i as usize),
            )))
            .expect("send");
    }
    // One lap is 72 keyframes. A loop inside world 1 (keyframe 139 revisits 67): world 1 is
    // still on its own.
    solver
        .send(GraphInput::Loop(LoopMeasurement {
            query: 139,
            matched: 67,
            query_from_matched: circle(139).inverse() * circle(67),
            inliers: 90,
            support: wall_support(),
        }))
        .expect("send");
    let before = wait_for(&solver, 1);
    let vio_now = w1_from_gt * circle(139);
    let p = corrector.correct(&before, WorldId(1), &vio_now);
    assert_eq!(p.reference, WorldId(1));
    // Keyframe 130 (world 1) revisits keyframe 58 (world 0): one loop is not enough to join
    // the worlds (pose_graph.merge_min_loops = 2); it is held.
    let between = |query: u64, matched: u64, error: Isometry3<f64>| {
        GraphInput::Loop(LoopMeasurement {
            query,
            matched,
            query_from_matched: circle(query as usize).inverse() * error * circle(matched as usize),
            inliers: 90,
            support: wall_support(),
        })
    };
    solver
        .send(between(130, 58, Isometry3::identity()))
        .expect("send");
    // A second loop from another query keyframe that disagrees by 1 m does not join them; a
    // third that agrees (from the same matched keyframe, another query) does, the two agreeing
    // loops enter the graph and the disagreeing one is dropped; a fourth is an ordinary loop.
    solver
        .send(between(131, 59, Isometry3::translation(1.0, 0.0, 0.0)))
        .expect("send");
    solver
        .send(between(132, 58, Isometry3::identity()))
        .expect("send");
    solver
        .send(between(133, 58, Isometry3::identity()))
        .expect("send");
    let after = wait_for(&solver, 4);
    let c = after.get(WorldId(1)).expect("w1");
    assert_eq!(c.reference, WorldId(0));
    let err = c.ref_from_world * w1_from_gt;
    assert!(
        err.translation.vector.norm() < 1e-3 && err.rotation.angle() < 1e-4,
        "T_ref←w1 off truth by {} m",
        err.translation.vector.norm()
    );
    let p = corrector.correct(&after, WorldId(1), &vio_now);
    assert!(p.reset, "a change of reference frame is a reset");
    assert!((p.ref_from_body.translation.vector - circle(139).translation.vector).norm() < 1e-3);
    let events = solver.drain_events();
    assert!(events.contains(&Event::KidnapDetected {
        t_ns: 6_000_000_000
    }));
    let held: Vec<(u64, u32)> = events
        .iter()
        .filter_map(|e| match e {
            Event::LoopHeld {
                query, agreeing, ..
            } => Some((*query, *agreeing)),
            _ => None,
        })
        .collect();
    assert_eq!(held, vec![(130, 0), (131, 0)]);
    assert!(events.iter().any(|e| matches!(e,
        Event::WorldsMerged(m) if m.world == WorldId(1) && m.link == MergeLink::Direct
            && m.via_loop == (132, 58))));
}

#[test]
fn corrector_flags_jumps_beyond_the_thresholds() {
    let params = PoseGraphParams {
        reset_jump_m: 0.1,
        reset_jump_deg: 2.0,
        ..PoseGraphParams::default()
    };
    let corrections = |ref_from_world: Isometry3<f64>| Corrections {
        version: 1,
        keyframes: 1,
        loops: 0,
        inputs: 1,
        worlds: vec![WorldCorrection {
            world: WorldId(0),
            reference: WorldId(0),
            ref_from_world,
        }],
    };
    let body = Isometry3::translation(2.0, 0.0, 0.0);
    let mut c = PoseCorrector::new(&params);
    let first = c.correct(&corrections(Isometry3::identity()), WorldId(0), &body);
    assert!(!first.reset);
    let small = c.correct(
        &corrections(Isometry3::translation(0.05, 0.0, 0.0)),
        WorldId(0),
        &body,
    );
    assert!(!small.reset);
    // 3 degrees of yaw about the origin move the body at 2 m by about 0.1 m and turn it 3 deg.
    let turned = c.correct(
        &corrections(Isometry3::new(
            Vector3::new(0.05, 0.0, 0.0),
            Vector3::new(0.0, 0.0, 3f64.to_radians()),
        )),
        WorldId(0),
        &body,
    );
    assert!(turned.reset);
    // A world the corrections do not know yet is its own, uncorrected reference; moving to
    // it from world 0 changes the output frame, which is a reset.
    let unknown = c.correct(&corrections(Isometry3::identity()), WorldId(4), &body);
    assert_eq!(unknown.reference, WorldId(4));
    assert_eq!(unknown.ref_from_body, body);
    assert!(unknown.reset);
    // Its arrival in the corrections, still uncorrected, is not another jump.
    let arrived = Corrections {
        worlds: (0..5)
            .map(|w| WorldCorrection {
                world: WorldId(w),
                reference: WorldId(w),
                ref_from_world: Isometry3::identity(),
            })
            .collect(),
        ..corrections(Isometry3::identity())
    };
    assert!(!c.correct(&arrived, WorldId(4), &body).reset);
}

#[test]
fn kidnap_policy_withholds_or_degrades_poses_while_kidnapped() {
    use OutputDecision::*;
    let cases = [
        (TrackingState::Tracking, KidnapOutput::Stop, Send),
        (TrackingState::Kidnapped, KidnapOutput::Stop, Withhold),
        (TrackingState::Tracking, KidnapOutput::DeadReckon, Send),
        (
            TrackingState::Kidnapped,
            KidnapOutput::DeadReckon,
            SendDegraded,
        ),
    ];
    for (state, policy, expected) in cases {
        assert_eq!(
            output_decision(state, policy),
            expected,
            "{state:?} with {policy:?}"
        );
    }
}

/// Loops that agree on the world-to-world transform but all rest on one small object (a
/// 0.3 m poster, seen from consecutive keyframes) are not independent evidence: however many
/// there are, the worlds stay apart (`pose_graph.merge_min_support_m`). One more loop, on a
/// part of the place 1.5 m from the poster, joins them.
#[test]
fn agreeing_loops_on_one_small_object_do_not_join_worlds() {
    let mut g = graph_with_one_world(60);
    g.start_world(
        6_000_000_000,
        NewWorldCause::FeatureCollapse {
            features: 0,
            below_for_s: 0.5,
        },
    );
    let w1_from_gt = Isometry3::new(Vector3::new(5.0, -2.0, 0.0), Vector3::new(0.0, 0.0, 1.2));
    for i in 60..140 {
        g.add_keyframe(keyframe(i, 2, w1_from_gt * circle(i as usize)))
            .expect("valid keyframe");
    }
    // A patch of the scene at `at_gt` (ground-truth frame), as the query keyframe sees it.
    let patch = |query: usize, at_gt: Vector3<f64>| {
        let at_body = circle(query).inverse() * nalgebra::Point3::from(at_gt);
        PointSpread::uniform_box(80, at_body.coords, Vector3::new(0.3, 0.3, 0.3))
    };
    let poster = Vector3::new(3.5, 0.5, 1.2);
    let elsewhere = poster + Vector3::new(0.0, 1.5, 0.0);
    let lp = |query: usize, matched: usize, support| LoopMeasurement {
        query: query as u64,
        matched: matched as u64,
        query_from_matched: circle(query).inverse() * circle(matched),
        inliers: 90,
        support,
    };
    let mut events = Vec::new();
    for (q, m) in [(130, 58), (131, 59), (132, 57)] {
        events.extend(g.add_loop(&lp(q, m, patch(q, poster))).expect("valid loop"));
    }
    let held: Vec<(u64, u32, f64)> = events
        .iter()
        .filter_map(|e| match e {
            Event::LoopHeld {
                query,
                agreeing,
                support_m,
                ..
            } => Some((*query, *agreeing, *support_m)),
            _ => None,
        })
        .collect();
    assert_eq!(
        held.iter().map(|h| (h.0, h.1)).collect::<Vec<_>>(),
        vec![(130, 0), (131, 1), (132, 2)],
        "{held:?}"
    );
    // The three loops see the same 0.3 m patch: std 0.3 / sqrt(12) together too.
    for h in &held {
        assert!((h.2 - 0.3 / 12f64.sqrt()).abs() < 1e-6, "{held:?}");
    }
    assert!(!events.iter().any(|e| matches!(e, Event::WorldsMerged(_))));
    let joined = g
        .add_loop(&lp(133, 56, patch(133, elsewhere)))
        .expect("valid loop");
    assert!(
        joined.iter().any(|e| matches!(e,
            Event::WorldsMerged(m) if m.world == WorldId(1) && m.via_loop == (133, 56))),
        "{joined:?}"
    );
}

/// #18: a map loaded at start-up is world 0 (its keyframes already in the map frame, their
/// times from several flights' clocks), the map's other world ids are reserved, and a live
/// world that revisits it joins it: its corrections put its VIO poses into the map frame.
#[test]
fn a_live_world_joins_a_prior_map_loaded_into_world_0() {
    let mut g = PoseGraph::new(PoseGraphParams::default());
    // Keyframes of two earlier flights: the second flight's clock restarted.
    let prior: Vec<Keyframe> = (0..72)
        .map(|i| Keyframe {
            id: (1 << 62) | i as u64,
            t_ns: if i < 40 { i as i64 } else { i as i64 - 40 } * 100_000_000,
            vio_session: u64::MAX,
            world_from_body: circle(i),
        })
        .collect();
    g.load_prior(3, prior, None).expect("prior map");
    assert_eq!(g.worlds().len(), 3);
    assert!(matches!(
        g.load_prior(1, Vec::new(), None),
        Err(PoseGraphError::PriorAfterStart)
    ));
    // The live flight: world 3, in a VIO frame of its own.
    g.start_world(0, NewWorldCause::Start);
    let w3_from_map = Isometry3::new(Vector3::new(-4.0, 1.0, 0.0), Vector3::new(0.0, 0.0, 0.7));
    for i in 0..30u64 {
        g.add_keyframe(keyframe(i + 1, 7, w3_from_map * circle(i as usize)))
            .expect("live keyframe");
    }
    let mut merged = false;
    for (query, matched) in [(10u64, 9usize), (20, 19)] {
        let l = LoopMeasurement {
            query,
            matched: (1 << 62) | matched as u64,
            query_from_matched: circle(query as usize - 1).inverse() * circle(matched),
            inliers: 90,
            support: wall_support(),
        };
        let events = g.add_loop(&l).expect("loop");
        merged |= events.iter().any(|e| {
            matches!(e, Event::WorldsMerged(m) if m.world == WorldId(3) && m.reference == WorldId(0))
        });
    }
    assert!(merged, "the live world joined the map");
    g.solve().expect("solve");
    let c = g.corrections();
    let w3 = c.get(WorldId(3)).expect("w3");
    assert_eq!(w3.reference, WorldId(0));
    let err = w3.ref_from_world * w3_from_map;
    assert!(
        err.translation.vector.norm() < 1e-3 && err.rotation.angle() < 1e-4,
        "T_map←w3 off by {} m",
        err.translation.vector.norm()
    );
}
