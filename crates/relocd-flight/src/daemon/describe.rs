//! The `describe` stage: for each queued keyframe, brought to the world joins the pose graph
//! stands at ([`sync_world_joins`]), the admission decision (`map.admission`: does the map
//! lack this view?), then the whole-image descriptor, with the stereo ORB features beside it
//! for a keyframe the map stores, and the loop detector's candidates; its images are freed.
//!
//! A keyframe the map does not store is a query only: its features are computed after the
//! query, and only for a candidate to check (at most one per `map.unstored_check_s` of VIO
//! time in its world). Its features are never needed later, since only stored keyframes can
//! be matched.

use std::sync::mpsc::SyncSender;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use opencv::core::{Mat, MatTraitConst};
use tokio::sync::watch;

use super::map::PriorDescriptor;
use super::metrics::{GrowthSample, StageCpu, StageLatencies};
use super::queue::{KeyframeJob, StageItem, StageQueue};
use super::verify::{Described, Verified, VerifyProgress};
use crate::fleet::PeerKeyframe;
use crate::geometry::{GeometryError, KeyframeFeatures, StereoFrontend, TurnedView};
use crate::place::coverage::{Coverage, EARLIER_FLIGHT};
use crate::place::descriptor::Descriptor;
use crate::place::detector::{CandidateRule, KeyframeRef, LoopCandidate, LoopDetector};
use crate::pose_graph::Corrections;
use crate::pose_graph::worlds::WorldId;
use relocd_core::params::{MapAdmission, Params};

pub(super) struct DescribeOutcome {
    pub(super) latency: StageLatencies,
    pub(super) failed: u64,
    pub(super) queued: u64,
    pub(super) descriptor_bytes: usize,
    /// Live keyframes the map stored (admitted).
    pub(super) stored: u64,
    /// Candidates of unstored keyframes dropped by `map.unstored_check_s`.
    pub(super) candidates_skipped: u64,
    pub(super) growth: Vec<GrowthSample>,
}

/// The map's growth is sampled this often (VIO time).
const GROWTH_PERIOD_NS: i64 = 10_000_000_000;

/// The `describe` stage's ends to the map thread.
pub(super) struct DescribeEnds {
    /// The prior map's descriptors, sent once.
    pub(super) prior: Option<std::sync::mpsc::Receiver<Vec<PriorDescriptor>>>,
    /// Fleet peers' keyframes, as the fleet link takes them.
    pub(super) peers: Option<std::sync::mpsc::Receiver<PeerKeyframe>>,
    /// Hand each keyframe's descriptor on, for the map file.
    pub(super) keep_descriptors: bool,
    /// How far the `verify` stage got.
    pub(super) verified: Arc<Mutex<VerifyProgress>>,
    /// The stages' CPU time, shared with `verify`.
    pub(super) cpu: StageCpu,
}

/// The admission decision's state: the stored views, and when each world last checked a
/// candidate of an unstored keyframe.
struct Admission {
    mode: MapAdmission,
    coverage: Coverage,
    /// The reference of every world when the views were last rebased.
    references: Vec<u32>,
    last_unstored_check_ns: std::collections::HashMap<u32, i64>,
    check_period_ns: i64,
}

impl Admission {
    fn new(p: &Params) -> Admission {
        Admission {
            mode: p.map.admission,
            coverage: Coverage::from_params(&p.map),
            references: Vec::new(),
            last_unstored_check_ns: std::collections::HashMap::new(),
            check_period_ns: (p.map.unstored_check_s * 1e9) as i64,
        }
    }

    /// Moves the views of worlds that joined another since the last call into their new
    /// reference's frame.
    fn follow_joins(&mut self, c: &Corrections) {
        let now: Vec<u32> = c.worlds.iter().map(|w| w.reference.0).collect();
        if now == self.references {
            return;
        }
        self.coverage.rebase(|set| {
            let w = c.get(WorldId(set))?;
            (w.reference.0 != set).then_some((w.reference.0, w.ref_from_world))
        });
        self.references = now;
    }

    /// The keyframe's set (its world's reference) and corrected body pose in that frame.
    fn placed(c: &Corrections, job: &KeyframeJob) -> (u32, nalgebra::Isometry3<f64>) {
        match c.get(job.world) {
            Some(w) => (w.reference.0, w.ref_from_world * job.world_from_body),
            None => (job.world.0, job.world_from_body),
        }
    }

    /// Whether the map stores this keyframe: with `coverage`, when no stored view of its set
    /// covers it, or while its world is alone and other sets exist (a kidnapped world's
    /// keyframes are the evidence of its first join).
    fn admits(&self, set: u32, pose: &nalgebra::Isometry3<f64>, t_ns: i64, alone: bool) -> bool {
        match self.mode {
            MapAdmission::All => true,
            MapAdmission::Coverage => {
                (alone && self.coverage.has_other_sets(set))
                    || !self.coverage.covers(set, pose, t_ns)
            }
        }
    }

    /// Whether an unstored keyframe of `world` at `t_ns` may check its candidates now.
    fn may_check(&mut self, world: u32, t_ns: i64) -> bool {
        let ok = self
            .last_unstored_check_ns
            .get(&world)
            .is_none_or(|&last| t_ns - last >= self.check_period_ns);
        if ok {
            self.last_unstored_check_ns.insert(world, t_ns);
        }
        ok
    }
}

/// How long the `describe` stage waits for the graph to apply the previous keyframe before it
/// goes on with the joins it has (a stage that stopped must not stall the others).
const JOIN_WAIT_LIMIT: Duration = Duration::from_secs(2);

/// Brings the detector's world joins to where the pose graph stands once the keyframe sent
/// before has been verified and applied, so that the candidates of a keyframe do not depend on
/// how the threads were scheduled: a flight and its lockstep replay (`relocd sitl
/// --recording`) propose the same ones, and the admission decision, made before any image
/// work, is the same too. Returns how long it waited.
fn sync_world_joins(
    detector: &mut LoopDetector,
    worlds: &mut watch::Receiver<Arc<Corrections>>,
    verified: &Mutex<VerifyProgress>,
    last_sent: Option<u64>,
) -> Duration {
    let start = Instant::now();
    if let Some(prev) = last_sent {
        loop {
            let v = *verified.lock().unwrap_or_else(|p| p.into_inner());
            if v.seq >= prev && worlds.borrow().inputs >= v.graph_inputs {
                break;
            }
            if start.elapsed() > JOIN_WAIT_LIMIT {
                tracing::warn!(
                    keyframe = prev,
                    "the pose graph did not catch up; candidates use the joins known so far"
                );
                break;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    if worlds.has_changed().unwrap_or(false) {
        let c = worlds.borrow_and_update();
        detector.set_world_references(c.worlds.iter().map(|w| w.reference.0));
    }
    start.elapsed()
}

/// Peers' keyframes that came since the last keyframe: searchable like a prior map's, in
/// the worlds kept for their frames.
fn take_peers(rx: &std::sync::mpsc::Receiver<PeerKeyframe>, detector: &mut LoopDetector) {
    for p in rx.try_iter() {
        let r = KeyframeRef {
            id: p.graph_id,
            world: p.world.0,
            t_ns: p.t_ns,
        };
        if let Err(e) = detector.add_prior(r, &p.descriptor) {
            tracing::warn!(vehicle = p.id.vehicle, keyframe = p.id.keyframe, error = %e, "peer keyframe not searchable");
        }
    }
}

/// The `describe` stage; `worlds` tells it which worlds the pose graph has joined.
pub(super) fn describe_loop(
    queue: &StageQueue,
    mut params: watch::Receiver<Params>,
    mut worlds: watch::Receiver<Arc<Corrections>>,
    mut descriptor: Descriptor,
    mut frontend: StereoFrontend,
    out: SyncSender<Verified>,
    ends: DescribeEnds,
) -> DescribeOutcome {
    let mut detector = LoopDetector::new(descriptor.dim(), &params.borrow().place_recognition);
    let mut admission = Admission::new(&params.borrow());
    // The map's keyframes are searchable before the first live keyframe is described; until
    // the map thread has them, keyframes wait in the queue (the VIO path does not).
    if let Some(prior) = ends.prior.and_then(|rx| rx.recv().ok()) {
        let mut refused = 0usize;
        for p in prior {
            let r = KeyframeRef {
                id: p.graph_id,
                world: 0,
                t_ns: p.t_ns,
            };
            match detector.add_prior(r, &p.descriptor) {
                // The map's keyframes are world 0's set, in the map frame.
                Ok(()) => admission
                    .coverage
                    .insert(0, p.map_from_body, EARLIER_FLIGHT),
                Err(e) => {
                    refused += 1;
                    tracing::debug!(keyframe = p.graph_id, error = %e, "map keyframe not searchable");
                }
            }
        }
        if refused > 0 {
            tracing::warn!(
                refused,
                "map keyframes whose descriptor does not fit the model are not searchable"
            );
        }
    }
    let mut latency = StageLatencies::default();
    let (mut failed, mut queued, mut stored, mut skipped) = (0, 0, 0, 0);
    let mut last_sent = None;
    let mut growth = Vec::new();
    let mut first_t_ns = None;
    while let Some(item) = queue.pop() {
        let job = match item {
            StageItem::NewWorld { t_ns, cause, .. } => {
                if out.send(Verified::NewWorld { t_ns, cause }).is_err() {
                    break;
                }
                continue;
            }
            StageItem::Keyframe(job) => job,
        };
        queued += 1;
        latency.record("queue_wait", job.enqueued.elapsed());
        if params.has_changed().unwrap_or(false) {
            let p = params.borrow_and_update();
            detector.set_params(&p.place_recognition);
            if let Err(e) = frontend.set_params(&p.geometry) {
                tracing::warn!(error = %e, "new geometry parameters not applied");
            }
        }
        // Each turn set (0: off) gives a left and a right view.
        let turn_yaws_deg: Vec<f64> = {
            let g = &params.borrow().geometry;
            [g.turn_yaw_deg, g.turn_yaw_inner_deg]
                .into_iter()
                .filter(|y| *y > 0.0)
                .flat_map(|y| [y, -y])
                .collect()
        };
        // Sampled before this keyframe: what the flight had stored up to here.
        let t0 = *first_t_ns.get_or_insert(job.t_ns);
        let due = growth.len() as i64 * GROWTH_PERIOD_NS;
        if job.t_ns - t0 >= due {
            growth.push(GrowthSample {
                t_s: (job.t_ns - t0) as f64 * 1e-9,
                keyframes_seen: queued - 1 - failed,
                keyframes_stored: stored,
                process_cpu_s: relocd_core::util::process::process_cpu_seconds().unwrap_or(0.0),
                stage_cpu_s: ends.cpu.seconds(),
            });
        }
        latency.record(
            "join_wait",
            sync_world_joins(&mut detector, &mut worlds, &ends.verified, last_sent),
        );
        if let Some(rx) = &ends.peers {
            take_peers(rx, &mut detector);
        }
        let (set, pose) = Admission::placed(&worlds.borrow(), &job);
        admission.follow_joins(&worlds.borrow());
        let admit = admission.admits(set, &pose, job.t_ns, detector.is_alone(job.world.0));
        let result = describe_one(
            &job,
            (&mut descriptor, &mut frontend, &mut detector),
            (&mut latency, &ends.cpu),
            &turn_yaws_deg,
            admit,
        );
        let DescribeResult {
            mut features,
            mut candidates,
            turned,
            descriptor: whole_image,
        } = match result {
            Ok(x) => x,
            Err(e) => {
                failed += 1;
                tracing::warn!(keyframe = job.seq, error = %e, "keyframe not processed");
                let described = Described::failed(&job);
                drop(job);
                last_sent = Some(described.seq);
                if out.send(Verified::Keyframe(Box::new(described))).is_err() {
                    break;
                }
                continue;
            }
        };
        if admit {
            stored += 1;
            admission.coverage.insert(set, pose, job.t_ns);
        } else if !candidates.is_empty() {
            if admission.may_check(job.world.0, job.t_ns) {
                let t = Instant::now();
                match ends.cpu.measure("features", || {
                    frontend.keyframe_features(&job.left, &job.right, job.width, job.height)
                }) {
                    Ok(f) => features = Some(f),
                    Err(e) => {
                        tracing::warn!(keyframe = job.seq, error = %e, "no features for the check")
                    }
                }
                latency.record("features", t.elapsed());
            } else {
                skipped += candidates.len() as u64;
                candidates.clear();
            }
        }
        let described = Described {
            processed: true,
            stored: admit,
            seq: job.seq,
            t_ns: job.t_ns,
            world: job.world,
            vio_session: job.vio_session,
            world_from_body: job.world_from_body,
            enqueued: job.enqueued,
            features,
            candidates,
            turned,
            descriptor: if ends.keep_descriptors {
                whole_image
            } else {
                Vec::new()
            },
        };
        // The images go with the job here.
        drop(job);
        last_sent = Some(described.seq);
        if out.send(Verified::Keyframe(Box::new(described))).is_err() {
            break;
        }
    }
    DescribeOutcome {
        latency,
        failed,
        queued,
        descriptor_bytes: detector.memory_bytes(),
        stored,
        candidates_skipped: skipped,
        growth,
    }
}

#[derive(Debug, thiserror::Error)]
enum DescribeError {
    #[error("descriptor: {0}")]
    Descriptor(#[from] crate::place::descriptor::DescriptorError),
    #[error("features: {0}")]
    Geometry(#[from] GeometryError),
    #[error("loop detector: {0}")]
    Place(#[from] crate::place::detector::PlaceError),
    #[error("image as OpenCV matrix: {0}")]
    OpenCv(#[from] opencv::Error),
}

struct DescribeResult {
    features: Option<KeyframeFeatures>,
    candidates: Vec<LoopCandidate>,
    turned: Vec<TurnedView>,
    descriptor: Vec<f32>,
}

/// One keyframe through the `describe` stage, the detector already at the graph's joins: its
/// descriptor, its features too when the map stores it (`admit`, side by side), its
/// candidates, and turned views for a relocalisation candidate.
fn describe_one(
    job: &KeyframeJob,
    (descriptor, frontend, detector): (&mut Descriptor, &mut StereoFrontend, &mut LoopDetector),
    (latency, cpu): (&mut StageLatencies, &StageCpu),
    turn_yaws_deg: &[f64],
    admit: bool,
) -> Result<DescribeResult, DescribeError> {
    let left = Mat::new_rows_cols_with_data(job.height as i32, job.width as i32, &job.left)?
        .try_clone()?;
    let describe = |descriptor: &mut Descriptor| {
        let t = Instant::now();
        cpu.measure("descriptor", || descriptor.describe(&left))
            .map(|d| (d, t.elapsed()))
    };
    let (d, features) = if admit {
        // The descriptor network and ORB/stereo are independent: run them on both cores.
        let (d, f) = rayon::join(
            || describe(descriptor),
            || {
                let t = Instant::now();
                cpu.measure("features", || {
                    frontend.keyframe_features(&job.left, &job.right, job.width, job.height)
                })
                .map(|f| (f, t.elapsed()))
            },
        );
        let (features, features_time) = f?;
        latency.record("features", features_time);
        (d, Some(features))
    } else {
        (describe(descriptor), None)
    };
    let (d, describe_time) = d?;
    latency.record("descriptor", describe_time);
    let t = Instant::now();
    let r = KeyframeRef {
        id: job.seq,
        world: job.world.0,
        t_ns: job.t_ns,
    };
    let candidates = cpu.measure("detect", || -> Result<_, DescribeError> {
        let c = detector.query(r, &d)?;
        if admit {
            detector.insert(r, &d)?;
        }
        Ok(c)
    })?;
    latency.record("detect", t.elapsed());
    // A kidnapped world's queries may see the old place from a large heading change.
    let mut turned = Vec::new();
    if !turn_yaws_deg.is_empty()
        && candidates
            .iter()
            .any(|c| c.rule == CandidateRule::Relocalisation)
    {
        let t = Instant::now();
        // Optional: without them the candidates still get the plain check.
        match cpu.measure("turned_views", || {
            frontend.turned_views(&job.left, &job.right, job.width, job.height, turn_yaws_deg)
        }) {
            Ok(views) => turned = views,
            Err(e) => tracing::warn!(keyframe = job.seq, error = %e, "no turned views"),
        }
        latency.record("turned_views", t.elapsed());
    }
    Ok(DescribeResult {
        features,
        candidates,
        turned,
        descriptor: d,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose_graph::WorldCorrection;
    use nalgebra::{Isometry3, Vector3};

    fn at(x: f64) -> Isometry3<f64> {
        Isometry3::translation(x, 0.0, 1.0)
    }

    #[test]
    fn a_covered_view_is_not_stored_unless_its_world_is_kidnapped_and_alone() {
        let p = Params::default();
        let mut a = Admission::new(&p);
        let s = 1_000_000_000;
        // Nothing stored: the first view is new.
        assert!(a.admits(0, &at(0.0), 0, true));
        a.coverage.insert(0, at(0.0), 0);
        assert!(
            !a.admits(0, &at(0.005), s, true),
            "world 0 alone, but no other world"
        );
        assert!(
            a.admits(0, &at(0.2), s, false),
            "the same pass, 0.2 m on: a new view"
        );
        assert!(
            !a.admits(0, &at(0.2), 20 * s, false),
            "a revisit 20 s later"
        );
        // World 1 (a kidnap) is alone while world 0's set exists: it stores everything.
        assert!(a.admits(1, &at(0.1), 21 * s, true));
        a.coverage.insert(1, at(0.1), 21 * s);
        // Once world 1 has joined world 0, its views move into world 0's frame and cover.
        let c = Corrections {
            version: 1,
            worlds: vec![
                WorldCorrection {
                    world: WorldId(0),
                    reference: WorldId(0),
                    ref_from_world: Isometry3::identity(),
                },
                WorldCorrection {
                    world: WorldId(1),
                    reference: WorldId(0),
                    ref_from_world: Isometry3::new(Vector3::x() * 2.0, Vector3::zeros()),
                },
            ],
            ..Corrections::default()
        };
        a.follow_joins(&c);
        assert!(
            !a.admits(0, &at(2.15), 40 * s, false),
            "world 1's view, now at x = 2.1 m"
        );
        assert!(a.admits(0, &at(1.0), 40 * s, false));
        let all = Admission {
            mode: MapAdmission::All,
            ..Admission::new(&p)
        };
        assert!(all.admits(0, &at(0.0), 0, false));
    }

    #[test]
    fn an_unstored_keyframe_checks_at_most_once_per_period_in_its_world() {
        let mut a = Admission::new(&Params::default());
        let s = 1_000_000_000;
        assert!(a.may_check(0, 10 * s));
        assert!(!a.may_check(0, 10 * s + s / 2));
        assert!(
            a.may_check(1, 10 * s + s / 2),
            "another world has its own budget"
        );
        assert!(a.may_check(0, 11 * s));
    }
}
