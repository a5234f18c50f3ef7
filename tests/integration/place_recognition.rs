//! Loop-candidate rule on scripted scores, world-aware exclusion, and the index against brute force.

use relocd_core::params::{IndexMode, PlaceRecognitionParams};
use relocd_flight::place::detector::{
    CandidateRule, DescriptorIndex, KeyframeRef, LoopDetector, PlaceError,
};
use relocd_tools::bench::place::SyntheticDescriptors;

const DIM: usize = 64;

/// A unit vector with cosine `score` to basis vector `target` and the rest along the private
/// basis vector `own` (so it has score 0 to every other basis-built vector).
fn scripted(target: usize, own: usize, score: f32) -> Vec<f32> {
    let mut v = vec![0f32; DIM];
    v[own] = (1.0 - score * score).sqrt();
    v[target] = score;
    v
}

fn basis(i: usize) -> Vec<f32> {
    scripted(i, i, 1.0)
}

fn kf(id: u64, world: u32) -> KeyframeRef {
    KeyframeRef {
        id,
        world,
        t_ns: id as i64 * 100_000_000,
    }
}

fn params(exclude_recent: u32) -> PlaceRecognitionParams {
    PlaceRecognitionParams {
        exclude_recent,
        threshold: 0.8,
        consistent_queries: 3,
        consistency_window: 6,
        ..PlaceRecognitionParams::default()
    }
}

#[test]
fn three_consecutive_agreeing_queries_make_a_candidate() {
    let mut det = LoopDetector::new(DIM, &params(5));
    // Keyframes 0..20: a traversal, each along its own basis vector.
    for i in 0..20 {
        assert_eq!(det.add(kf(i, 0), &basis(i as usize)), Ok(vec![]));
    }
    // Scripted queries: (matched keyframe, score) -> whether a candidate must come out.
    let script: &[(usize, f32, bool)] = &[
        (2, 0.90, false),  // 1st agreeing query
        (3, 0.85, false),  // 2nd, within 6 of keyframe 2
        (4, 0.70, false),  // below threshold: the run breaks
        (4, 0.90, false),  // run restarts at 4
        (15, 0.90, false), // 11 keyframes away from 4: a new run at 15
        (12, 0.95, false), // within 6 of 15: 2nd
        (10, 0.88, true),  // within 6 of 15: 3rd -> candidate (query 26, match 10)
        (9, 0.90, true),   // still within 6 of 15 (6 away): agreement lasts
        (8, 0.90, false),  // 7 away from 15: a new run
    ];
    // Queries use private basis vectors from 40 on.
    for (own, (n, &(target, score, want))) in (40..).zip(script.iter().enumerate()) {
        let id = 20 + n as u64;
        let got = det
            .add(kf(id, 0), &scripted(target, own, score))
            .expect("add");
        assert_eq!(
            got.len(),
            usize::from(want),
            "query {n} (match {target}, score {score})"
        );
        if let Some(c) = got.first() {
            assert_eq!(c.rule, CandidateRule::LoopClosure);
            assert_eq!(c.query.id, id);
            assert_eq!(c.matched.id, target as u64);
            assert!((c.score - score).abs() < 1e-6);
        }
    }
}

#[test]
fn recent_keyframes_are_excluded_only_within_the_same_world() {
    // The loop-closure rule alone (relocalisation off): it searches other worlds too.
    let mut closure_only = params(10);
    closure_only.reloc_candidates = 0;
    let mut det = LoopDetector::new(DIM, &closure_only);
    for i in 0..5 {
        det.add(kf(i, 0), &basis(i as usize)).expect("add");
    }
    // Keyframe 1 is among the latest 10: nothing is searchable from world 0 ...
    let q = scripted(1, 50, 0.95);
    assert_eq!(det.best_match(&kf(5, 0), &q).expect("search"), None);
    // ... but from world 1 (after a kidnap) it is, however recent.
    let hit = det
        .best_match(&kf(5, 1), &q)
        .expect("search")
        .expect("a match");
    assert_eq!((hit.row, (hit.score * 100.0).round()), (1, 95.0));
    // After more than T keyframes it is searchable from the same world too.
    for i in 5..12 {
        det.add(kf(i, 0), &basis(i as usize)).expect("add");
    }
    let hit = det
        .best_match(&kf(12, 0), &q)
        .expect("search")
        .expect("a match");
    assert_eq!(hit.row, 1);
    // A kidnap: three queries in world 1 revisiting world 0's keyframes 9..11 give a
    // loop-closure candidate at once, though those are the latest.
    let mut got = Vec::new();
    for (n, target) in [9usize, 10, 11].into_iter().enumerate() {
        got = det
            .add(kf(12 + n as u64, 1), &scripted(target, 50 + n, 0.9))
            .expect("add");
    }
    let c = got.first().expect("candidate across worlds");
    assert_eq!((c.query.world, c.matched.world, c.matched.id), (1, 0, 11));
    assert_eq!(c.rule, CandidateRule::LoopClosure);
}

#[test]
fn an_unjoined_world_sends_its_top_matches_in_other_worlds_at_once() {
    let mut p = params(150);
    p.reloc_candidates = 2;
    p.reloc_min_score = 0.5;
    let mut det = LoopDetector::new(DIM, &p);
    for i in 0..10 {
        det.add(kf(i, 0), &basis(i as usize)).expect("add");
    }
    // World 1 after a kidnap: the first query, 0.6 to keyframe 3 and 0.55 to keyframe 4 (far
    // below the 0.8 threshold, no agreement yet), sends both to the geometric check.
    let mut q = vec![0f32; DIM];
    (q[3], q[4], q[40]) = (0.6, 0.55, (1.0f32 - 0.36 - 0.3025).sqrt());
    let got = det.add(kf(10, 1), &q).expect("add");
    let matched: Vec<u64> = got.iter().map(|c| c.matched.id).collect();
    assert_eq!(matched, vec![3, 4]);
    assert!(got.iter().all(|c| c.rule == CandidateRule::Relocalisation));
    // Below the floor nothing goes.
    assert!(
        det.add(kf(11, 1), &scripted(5, 41, 0.45))
            .expect("add")
            .is_empty()
    );
    // Its own keyframes are not relocalisation candidates: the same descriptor again scores 1.0
    // with keyframe 11 (world 1) and only 0.45 with keyframe 5 (world 0).
    assert!(
        det.add(kf(12, 1), &scripted(5, 41, 0.45))
            .expect("add")
            .is_empty()
    );
    // Once the graph has joined world 1 to world 0, only the loop-closure rule is left: one
    // 0.6 query gives nothing.
    det.set_world_references([0, 0]);
    assert!(!det.is_alone(1));
    assert!(
        det.add(kf(13, 1), &scripted(6, 43, 0.6))
            .expect("add")
            .is_empty()
    );
    // A third world is alone again, and world 0 and 1 are both "other" to it.
    det.set_world_references([0, 0, 2]);
    assert!(det.is_alone(2));
    let got = det.add(kf(14, 2), &scripted(41, 44, 0.7)).expect("add");
    assert_eq!(got.len(), 2);
    assert!(got.iter().all(|c| c.matched.world == 1 && c.score > 0.6));
}

/// #18: a prior map's keyframes are searchable at once by a new flight's first query, and
/// their times (other flights' clocks, here later than the live ones) do not count for the
/// live flight's time order.
#[test]
fn a_prior_maps_keyframes_are_relocalisation_candidates_from_the_first_query() {
    let mut p = params(150);
    p.reloc_candidates = 1;
    p.reloc_min_score = 0.5;
    let mut det = LoopDetector::new(DIM, &p);
    for i in 0..10 {
        let r = KeyframeRef {
            id: (1 << 62) | i,
            world: 0,
            t_ns: 50_000_000_000 + i as i64,
        };
        det.add_prior(r, &basis(i as usize)).expect("prior");
    }
    assert!(matches!(
        det.add_prior(kf(99, 0), &[0.0; 3]),
        Err(PlaceError::Dimension { .. })
    ));
    // The live flight is world 1, its clock far behind the map's.
    let got = det.add(kf(1, 1), &scripted(7, 40, 0.6)).expect("add");
    assert_eq!(got.len(), 1);
    assert_eq!(got[0].matched.id, (1 << 62) | 7);
    assert_eq!(got[0].rule, CandidateRule::Relocalisation);
    assert!(det.add(kf(2, 1), &basis(41)).is_ok());
}

#[test]
fn bad_descriptors_and_time_order_are_errors() {
    let mut det = LoopDetector::new(DIM, &params(0));
    assert_eq!(
        det.add(kf(1, 0), &[0.0; 3]),
        Err(PlaceError::Dimension {
            expected: DIM,
            found: 3
        })
    );
    let mut nan = basis(0);
    nan[7] = f32::NAN;
    assert!(matches!(
        det.add(kf(1, 0), &nan),
        Err(PlaceError::NotFinite { index: 7, .. })
    ));
    det.add(kf(2, 0), &basis(0)).expect("add");
    assert!(matches!(
        det.add(kf(1, 0), &basis(1)),
        Err(PlaceError::TimeOrder { id: 1, .. })
    ));
}

/// A noisy unit copy of `centre` from the crate's synthetic descriptor source.
fn unit_near(rng: &mut SyntheticDescriptors, centre: &[f32], noise: f32) -> Vec<f32> {
    let mut v = Vec::with_capacity(centre.len());
    rng.unit_near(centre, noise, &mut v);
    v
}

fn brute_force(db: &[Vec<f32>], q: &[f32], k: usize) -> Vec<(usize, f32)> {
    let mut s: Vec<(usize, f32)> = db
        .iter()
        .enumerate()
        .map(|(i, r)| {
            (
                i,
                r.iter()
                    .zip(q)
                    .map(|(a, b)| (*a as f64 * *b as f64) as f32)
                    .sum(),
            )
        })
        .collect();
    s.sort_by(|a, b| b.1.total_cmp(&a.1));
    s.truncate(k);
    s
}

#[test]
fn index_modes_against_brute_force() {
    let dim = 512;
    let mut rng = SyntheticDescriptors::new(0x9E37_79B9_7F4A_7C15);
    let centres: Vec<Vec<f32>> = (0..200)
        .map(|_| unit_near(&mut rng, &vec![0.0; dim], 1.0))
        .collect();
    let db: Vec<Vec<f32>> = (0..4000)
        .map(|i| unit_near(&mut rng, &centres[i % 200], 0.06))
        .collect();
    let queries: Vec<Vec<f32>> = (0..100)
        .map(|i| unit_near(&mut rng, &db[i * 37], 0.04))
        .collect();
    let mut exact = DescriptorIndex::new(dim, IndexMode::Exact, 1);
    let mut compact = DescriptorIndex::new(dim, IndexMode::Compact, 1);
    let mut approx = DescriptorIndex::new(dim, IndexMode::Approximate, 64);
    for v in &db {
        exact.push(v).expect("push");
        compact.push(v).expect("push");
        approx.push(v).expect("push");
    }
    // int8 codes plus one f32 scale per row: a quarter of the f32 storage and a bit.
    assert_eq!(compact.memory_bytes(), 4000 * (512 + 4));
    assert_eq!(exact.memory_bytes(), 4000 * 512 * 4);
    let (mut compact_ok, mut approx_ok) = (0, 0);
    for q in &queries {
        let truth = brute_force(&db, q, 5);
        // Exact: the same five rows in the same order, scores to float rounding.
        let hits = exact.search(q, 5, |_| true).expect("search");
        assert_eq!(
            hits.iter().map(|h| h.row).collect::<Vec<_>>(),
            truth.iter().map(|t| t.0).collect::<Vec<_>>()
        );
        for (h, t) in hits.iter().zip(&truth) {
            assert!((h.score - t.1).abs() < 1e-5);
        }
        // A filter removes rows: the best remaining one is brute force's best allowed one.
        let banned = truth[0].0;
        let hit = exact.search(q, 1, |r| r != banned).expect("search")[0];
        assert_eq!(hit.row, truth[1].0);
        let a = approx.search(q, 1, |r| r != banned).expect("search")[0];
        assert_ne!(a.row, banned, "the approximate mode ignored the filter");
        let c = compact.search(q, 1, |_| true).expect("search")[0];
        assert!(
            (c.score - truth[0].1).abs() < 0.01,
            "int8 score {} vs {}",
            c.score,
            truth[0].1
        );
        compact_ok += usize::from(c.row == truth[0].0);
        approx_ok +=
            usize::from(approx.search(q, 1, |_| true).expect("search")[0].row == truth[0].0);
    }
    eprintln!("recall@1 vs exact: compact {compact_ok}/100, approximate {approx_ok}/100");
    assert!(compact_ok >= 98, "compact recall@1 {compact_ok}/100");
    assert!(approx_ok >= 95, "approximate recall@1 {approx_ok}/100");
    // With a shortlist as large as the index, the approximate mode is exact.
    let mut full = DescriptorIndex::new(dim, IndexMode::Approximate, 4000);
    db.iter().for_each(|v| {
        full.push(v).expect("push");
    });
    for q in queries.iter().take(10) {
        assert_eq!(
            full.search(q, 1, |_| true).expect("search")[0].row,
            brute_force(&db, q, 1)[0].0
        );
    }
}
