//! The `verify` thread: it keeps every keyframe's features, checks loop candidates
//! geometrically and sends each keyframe's pose-graph inputs (the world starts before it, the
//! keyframe, its verified loop) to the solver thread as one batch, so the solves do not depend
//! on how the threads were scheduled.
//!
//! Frames: the VIO's body is FLU; the calibration's body (often the IMU) sits in it at
//! `camera.body_*`, and loop poses are moved into the VIO body before they reach the graph.

use std::collections::{HashMap, VecDeque};
use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavSeverity;
use nalgebra::Isometry3;
use tokio::sync::watch;

use super::map::{MapRecord, PriorFeatures};
use super::metrics::{StageCpu, StageLatencies};
use super::queue::Completion;
use super::stage_stats::StageStats;
use crate::fc_link::{EventKind, EventSender};
use crate::fleet::{FleetLink, PeerKeyframe};
use crate::geometry::calibration::vio_body_from_calibration;
use crate::geometry::{KeyframeFeatures, LoopVerdict, TurnedView, relative_pose_turned};
use crate::place::detector::LoopCandidate;
use crate::pose_graph::worlds::{Merge, MergeLink, NewWorldCause, WorldId};
use crate::pose_graph::{
    CorrectedKeyframe, Event, FleetAnchors, GraphInput, GraphSolver, Keyframe, LoopMeasurement,
};
use crate::record::{Item, Recorder};
use relocd_core::fleet::KeyframeIdentity;
use relocd_core::params::Params;
use relocd_core::recorded::{LoopRecord, MergeRecord, Verdict};

/// The last keyframe the `verify` stage finished, and the graph inputs it had sent by then.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct VerifyProgress {
    pub(super) seq: u64,
    pub(super) graph_inputs: u64,
}

/// A keyframe after the `describe` stage: its images are gone, its features (when stored or
/// checked) and loop candidates come with it.
pub(super) struct Described {
    /// `false` when the keyframe could not be processed (logged and counted): it is not in the
    /// pose graph.
    pub(super) processed: bool,
    /// The map admitted it: its features are kept, and it goes to the map file.
    pub(super) stored: bool,
    pub(super) seq: u64,
    pub(super) t_ns: i64,
    pub(super) world: WorldId,
    pub(super) vio_session: u64,
    pub(super) world_from_body: Isometry3<f64>,
    pub(super) enqueued: Instant,
    /// `None` for an unstored keyframe with no candidate to check, or when they failed.
    pub(super) features: Option<KeyframeFeatures>,
    pub(super) candidates: Vec<LoopCandidate>,
    /// Turned views of this keyframe's left image, for its relocalisation candidates.
    pub(super) turned: Vec<TurnedView>,
    /// The whole-image descriptor, when the map file keeps it (else empty).
    pub(super) descriptor: Vec<f32>,
}

impl Described {
    /// A keyframe the `describe` stage could not process.
    pub(super) fn failed(job: &super::queue::KeyframeJob) -> Described {
        Described {
            processed: false,
            stored: false,
            seq: job.seq,
            t_ns: job.t_ns,
            world: job.world,
            vio_session: job.vio_session,
            world_from_body: job.world_from_body,
            enqueued: job.enqueued,
            features: None,
            candidates: Vec::new(),
            turned: Vec::new(),
            descriptor: Vec::new(),
        }
    }
}

/// What the `describe` stage hands on, in order.
pub(super) enum Verified {
    Keyframe(Box<Described>),
    NewWorld { t_ns: i64, cause: NewWorldCause },
}

/// One stored keyframe: its features for later checks, and where it came from for the records.
struct StoredKeyframe {
    features: KeyframeFeatures,
    t_ns: i64,
    world: WorldId,
    /// FLU body in its VIO world (ENU), for the recording's loop edges.
    world_from_body: Isometry3<f64>,
}

/// The keyframes a long flight accumulates in the `verify` stage, by keyframe id.
#[derive(Default)]
pub struct KeyframeStore {
    keyframes: HashMap<u64, StoredKeyframe>,
    feature_bytes: usize,
}

impl KeyframeStore {
    pub fn insert(
        &mut self,
        id: u64,
        features: KeyframeFeatures,
        (t_ns, world, world_from_body): (i64, WorldId, Isometry3<f64>),
    ) {
        self.feature_bytes += features.stored_bytes();
        self.keyframes.insert(
            id,
            StoredKeyframe {
                features,
                t_ns,
                world,
                world_from_body,
            },
        );
    }

    /// What the stored features hold, in bytes.
    pub fn stored_bytes(&self) -> usize {
        self.feature_bytes
    }

    fn get(&self, id: u64) -> Option<&StoredKeyframe> {
        self.keyframes.get(&id)
    }

    fn contains(&self, id: u64) -> bool {
        self.keyframes.contains_key(&id)
    }
}

/// What the `verify` stage hands back when it stops.
pub(super) struct VerifyOutcome {
    pub(super) stats: StageStats,
    pub(super) latency: StageLatencies,
    pub(super) trajectory: Vec<CorrectedKeyframe>,
    pub(super) feature_bytes: usize,
    /// VIO time of the keyframe whose loop joined this flight to the prior map.
    pub(super) relocalized_t_ns: Option<i64>,
}

/// The `verify` stage's ends: the pilot's events and the map thread.
pub(super) struct VerifyEnds {
    pub(super) events: EventSender,
    /// The prior map's features, sent once by the map thread.
    pub(super) prior: Option<Receiver<PriorFeatures>>,
    /// Records for the map file (`None`: nothing is kept).
    pub(super) map: Option<Sender<MapRecord>>,
    /// Worlds of the prior map (the first ones).
    pub(super) map_worlds: u32,
    /// This flight's first world: the worlds before it are the map's and the fleet's.
    pub(super) first_world: u32,
    pub(super) fleet: Option<FleetEnds>,
    /// Verdicts, merges and world corrections are recorded here (when on).
    pub(super) recorder: Recorder,
    /// The stages' CPU time, shared with `describe`.
    pub(super) cpu: StageCpu,
}

/// The `verify` stage's side of the fleet link.
pub(super) struct FleetEnds {
    pub(super) link: Arc<FleetLink>,
    pub(super) peers: Option<Receiver<PeerKeyframe>>,
    pub(super) anchors: Option<FleetAnchors>,
}

/// A peer's keyframe as the checks need it.
struct PeerPose {
    id: KeyframeIdentity,
    world: WorldId,
    t_ns: i64,
    frame_from_body: Isometry3<f64>,
}

/// World corrections go to the map file at most this often (and at every merge).
const MAP_CORRECTIONS_PERIOD: Duration = Duration::from_secs(1);

/// The `verify` stage between keyframes.
struct Verifier {
    params: watch::Receiver<Params>,
    solver: GraphSolver,
    /// `T_vio_body←calibration_body`: loop poses come in the calibration's body.
    vio_from_calibration: Isometry3<f64>,
    store: KeyframeStore,
    records: Records,
    latency: StageLatencies,
    /// Graph inputs sent so far.
    sent: u64,
    /// Inputs of the keyframe being handled (and the world starts before it).
    batch: Vec<GraphInput>,
    map: Option<Sender<MapRecord>>,
    /// Version of the corrections last sent to the map file, and when.
    map_corrections: (u64, Instant),
    /// Version of the corrections last recorded.
    recorded_corrections: u64,
    cpu: StageCpu,
    /// VIO times of the first and the latest keyframe.
    flown_ns: Option<(i64, i64)>,
    fleet: Option<FleetEnds>,
    /// Peers' keyframes taken so far, by graph id.
    peers: HashMap<u64, PeerPose>,
}

/// Runs the `verify` stage until the `describe` stage hangs up.
pub(super) fn verify_loop(
    rx: Receiver<Verified>,
    params: watch::Receiver<Params>,
    solver: GraphSolver,
    ends: VerifyEnds,
    completions: &Mutex<VecDeque<Completion>>,
    verified: &Mutex<VerifyProgress>,
) -> VerifyOutcome {
    let vio_from_calibration = vio_body_from_calibration(&params.borrow().camera);
    let mut v = Verifier {
        params,
        solver,
        vio_from_calibration,
        store: KeyframeStore::default(),
        records: Records {
            stats: StageStats::default(),
            events: ends.events,
            first_world: ends.first_world,
            map_keyframes: 0,
            relocalized_t_ns: None,
            recorder: ends.recorder,
            fleet: ends.fleet.as_ref().map(|f| f.link.clone()),
        },
        latency: StageLatencies::default(),
        sent: 0,
        batch: Vec::new(),
        map: ends.map,
        map_corrections: (0, Instant::now()),
        recorded_corrections: 0,
        cpu: ends.cpu,
        flown_ns: None,
        fleet: ends.fleet,
        peers: HashMap::new(),
    };
    v.load_prior(ends.prior.as_ref(), ends.map_worlds);
    while let Ok(item) = rx.recv() {
        match item {
            Verified::NewWorld { t_ns, cause } => {
                v.batch.push(GraphInput::NewWorld { t_ns, cause });
            }
            Verified::Keyframe(kf) => {
                let done = v.keyframe(*kf);
                *verified.lock().unwrap_or_else(|p| p.into_inner()) = VerifyProgress {
                    seq: done.seq,
                    graph_inputs: done.graph_inputs,
                };
                completions
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .push_back(done);
            }
        }
    }
    v.finish()
}

impl Verifier {
    /// The map's keyframes: their features into the store, their poses into world 0 of the
    /// graph (before any live input), the map's other worlds as empty ones; and with a fleet,
    /// the worlds kept for peers' frames.
    fn load_prior(&mut self, prior: Option<&Receiver<PriorFeatures>>, map_worlds: u32) {
        let mut keyframes = Vec::new();
        let mut worlds = map_worlds;
        if let Some(p) = prior.and_then(|rx| rx.recv().ok()) {
            worlds = p.worlds;
            keyframes.reserve(p.keyframes.len());
            for (id, t_ns, map_from_body, features) in p.keyframes {
                keyframes.push(Keyframe {
                    id,
                    t_ns,
                    vio_session: u64::MAX,
                    world_from_body: map_from_body,
                });
                self.store
                    .insert(id, features, (t_ns, WorldId(0), map_from_body));
            }
        }
        let fleet = self.fleet.as_ref().and_then(|f| f.anchors);
        if worlds == 0 && fleet.is_none() {
            return;
        }
        self.records.map_keyframes = keyframes.len();
        let input = GraphInput::PriorMap {
            worlds,
            keyframes,
            fleet,
        };
        match self.solver.send_batch(vec![input]) {
            Ok(()) => self.sent += 1,
            Err(e) => tracing::error!(error = %e, "pose graph gone; the map is not loaded"),
        }
    }

    /// Peers' keyframes that came since the last call: into the graph, in their frames' worlds.
    fn take_peers(&mut self) {
        let Some(rx) = self.fleet.as_ref().and_then(|f| f.peers.as_ref()) else {
            return;
        };
        for p in rx.try_iter() {
            self.batch.push(GraphInput::PeerKeyframe {
                world: p.world,
                frame: p.frame,
                keyframe: Keyframe {
                    id: p.graph_id,
                    t_ns: p.t_ns,
                    vio_session: u64::MAX,
                    world_from_body: p.frame_from_body,
                },
            });
            self.peers.insert(
                p.graph_id,
                PeerPose {
                    id: p.id,
                    world: p.world,
                    t_ns: p.t_ns,
                    frame_from_body: p.frame_from_body,
                },
            );
        }
    }

    /// Announces a keyframe the map stored, in this vehicle's output frame as it stands.
    fn announce(&self, kf: &Described, features: &KeyframeFeatures) {
        let Some(f) = &self.fleet else { return };
        let c = self.solver.corrections().borrow().clone();
        let (reference, ref_from_world) = c
            .get(kf.world)
            .map_or((kf.world, Isometry3::identity()), |w| {
                (w.reference, w.ref_from_world)
            });
        let record = relocd_core::fleet::KeyframeRecord {
            keyframe: kf.seq,
            t_ns: kf.t_ns,
            world: kf.world.0,
            frame: f.link.identity_of(reference),
            frame_from_body: ref_from_world * kf.world_from_body,
            descriptor: kf.descriptor.clone(),
        };
        f.link
            .announce_keyframe(record, features, &self.vio_from_calibration);
    }

    /// The fleet identity of a keyframe of this graph: a peer's, or one this vehicle announced.
    fn fleet_identity(&self, id: u64) -> Option<KeyframeIdentity> {
        let f = self.fleet.as_ref()?;
        if let Some(p) = self.peers.get(&id) {
            return Some(p.id);
        }
        (id < relocd_core::fleet::MAX_KEYFRAME_ID && self.store.contains(id)).then(|| {
            KeyframeIdentity {
                vehicle: f.link.vehicle(),
                keyframe: id,
            }
        })
    }

    /// A peer keyframe's features, fetched within the request budget and kept for later
    /// checks; `None` (counted) when the budget is spent or the peer did not answer.
    fn fetch_peer(&mut self, id: u64) -> Option<()> {
        if self.store.contains(id) {
            return Some(());
        }
        if !self.peers.contains_key(&id) {
            self.take_peers();
        }
        let (f, p) = (self.fleet.as_ref()?, self.peers.get(&id)?);
        if !f.link.may_request() {
            self.records.reject_reason("fleet_budget");
            return None;
        }
        match f
            .link
            .fetch_features(p.id, &self.vio_from_calibration.inverse())
        {
            Ok(features) => {
                let at = (p.t_ns, p.world, p.frame_from_body);
                self.store.insert(id, features, at);
                Some(())
            }
            Err(e) => {
                tracing::warn!(error = %e, "fleet: candidate not checked");
                None
            }
        }
    }

    /// Sends a record to the map thread; a map thread that ended is reported once.
    fn send_to_map(&mut self, r: MapRecord) {
        if let Some(tx) = &self.map
            && tx.send(r).is_err()
        {
            tracing::error!("the map thread ended; nothing more is written to the map");
            self.map = None;
        }
    }

    /// Adds a keyframe to the graph, stores it when the map admitted it, checks its candidates
    /// and sends its batch to the graph.
    fn keyframe(&mut self, mut kf: Described) -> Completion {
        self.take_peers();
        let first = self.flown_ns.map_or(kf.t_ns, |(a, _)| a);
        self.flown_ns = Some((first, kf.t_ns));
        if kf.processed {
            self.batch.push(GraphInput::Keyframe(Keyframe {
                id: kf.seq,
                t_ns: kf.t_ns,
                vio_session: kf.vio_session,
                world_from_body: kf.world_from_body,
            }));
            self.records.stats.keyframes_in_graph += 1;
            // An unstored keyframe's features serve its own checks and go with it.
            let mut unstored = None;
            if let Some(features) = kf.features.take() {
                if kf.stored {
                    self.announce(&kf, &features);
                    if self.map.is_some() {
                        self.send_to_map(MapRecord::Keyframe {
                            seq: kf.seq,
                            t_ns: kf.t_ns,
                            world: kf.world,
                            world_from_body: kf.world_from_body,
                            descriptor: kf.descriptor.clone(),
                            features: features.clone(),
                        });
                    }
                    self.store
                        .insert(kf.seq, features, (kf.t_ns, kf.world, kf.world_from_body));
                } else {
                    unstored = Some(StoredKeyframe {
                        features,
                        t_ns: kf.t_ns,
                        world: kf.world,
                        world_from_body: kf.world_from_body,
                    });
                }
            }
            for c in &kf.candidates {
                let turned = if c.query.id == kf.seq {
                    kf.turned.as_slice()
                } else {
                    &[]
                };
                self.check(c, turned, unstored.as_ref());
            }
        }
        if !self.batch.is_empty() {
            let n = self.batch.len() as u64;
            match self.solver.send_batch(std::mem::take(&mut self.batch)) {
                Ok(()) => self.sent += n,
                Err(e) => {
                    tracing::error!(error = %e, "pose graph gone; keyframes are no longer fused")
                }
            }
        }
        let events = self.solver.drain_events();
        self.map_events(&events);
        self.records.graph_events(events, &self.store);
        if self.records.recorder.is_on() {
            let c = self.solver.corrections().borrow().clone();
            if c.version != self.recorded_corrections {
                self.recorded_corrections = c.version;
                self.records.recorder.record(Item::Corrections {
                    t_ns: kf.t_ns,
                    corrections: c,
                });
            }
        }
        Completion {
            seq: kf.seq,
            graph_inputs: self.sent,
            enqueued: kf.enqueued,
        }
    }

    /// Checks a loop candidate geometrically; a verified loop joins the batch. `unstored` is
    /// the query when the map did not store it.
    fn check(
        &mut self,
        c: &LoopCandidate,
        query_turned: &[TurnedView],
        unstored: Option<&StoredKeyframe>,
    ) {
        self.records.stats.candidates += 1;
        let t = Instant::now();
        if super::super::fleet::peer_of_graph_id(c.matched.id).is_some() {
            self.fetch_peer(c.matched.id);
        }
        let query = unstored.or_else(|| self.store.get(c.query.id));
        let (Some(q), Some(m)) = (query, self.store.get(c.matched.id)) else {
            self.latency.record("geometry", t.elapsed());
            self.reject(c, "features_missing");
            return;
        };
        let verdict = self.cpu.measure("geometry", || {
            relative_pose_turned(
                &q.features,
                query_turned,
                &m.features,
                &self.params.borrow().geometry,
            )
        });
        let (matched_world, world_from_matched) = (m.world.0, m.world_from_body);
        self.latency.record("geometry", t.elapsed());
        match verdict {
            Ok(LoopVerdict::Accepted {
                a_from_b,
                pnp,
                counts,
                support,
                ..
            }) => {
                self.records.stats.loops_accepted += 1;
                let query_from_matched =
                    self.vio_from_calibration * a_from_b * self.vio_from_calibration.inverse();
                let record = LoopRecord {
                    query_id: c.query.id,
                    matched_id: c.matched.id,
                    query_t_ns: c.query.t_ns,
                    matched_t_ns: c.matched.t_ns,
                    query_world: c.query.world,
                    matched_world,
                    score: c.score,
                    pnp_inliers: pnp.inliers as u32,
                    view_agreement: counts.view_confirmed as f64
                        / counts.view_predicted.max(1) as f64,
                    support_m: support.main_axis_std(),
                    turned_yaw_deg: counts.turned_yaw_deg,
                    query_from_matched_m: query_from_matched.translation.vector.into(),
                    query_from_matched_xyzw: query_from_matched.rotation.coords.into(),
                };
                if self.records.recorder.is_on() {
                    // The loop as a line in the matched keyframe's world: from it to where the
                    // measured pose puts the query.
                    let query_there = world_from_matched * query_from_matched.inverse();
                    self.records.recorder.record(Item::Verdict {
                        verdict: Verdict {
                            record: record.clone(),
                            accepted: true,
                            reason: String::new(),
                        },
                        edge: Some((
                            world_from_matched.translation.vector.into(),
                            query_there.translation.vector.into(),
                        )),
                    });
                }
                self.records.stats.loops.push(record);
                // The map file keeps loops between its own keyframes only; an unstored query's
                // loop corrects this flight's drift and is not kept.
                if self.map.is_some() && unstored.is_none() {
                    self.send_to_map(MapRecord::Loop {
                        query: c.query.id,
                        matched: c.matched.id,
                        query_from_matched,
                        inliers: pnp.inliers as u32,
                    });
                }
                let measurement = LoopMeasurement {
                    query: c.query.id,
                    matched: c.matched.id,
                    query_from_matched,
                    inliers: pnp.inliers as u32,
                    support: support.transformed(&self.vio_from_calibration),
                };
                if unstored.is_none() {
                    self.announce_loop(&measurement);
                }
                self.batch.push(GraphInput::Loop(measurement));
            }
            Ok(LoopVerdict::Rejected { reason, counts }) => {
                tracing::debug!(
                    query = c.query.id,
                    matched = c.matched.id,
                    score = c.score,
                    reason = reason.code(),
                    ?counts,
                    "loop candidate rejected"
                );
                self.reject(c, reason.code());
            }
            Err(e) => {
                tracing::warn!(error = %e, "geometric check failed");
                self.reject(c, "error");
            }
        }
    }

    /// Tells the fleet of a verified loop between keyframes it knows.
    fn announce_loop(&self, l: &LoopMeasurement) {
        let (Some(f), Some(query), Some(matched)) = (
            &self.fleet,
            self.fleet_identity(l.query),
            self.fleet_identity(l.matched),
        ) else {
            return;
        };
        f.link.announce_loop(relocd_core::fleet::LoopRecord {
            query,
            matched,
            query_from_matched: l.query_from_matched,
            inliers: l.inliers,
            support: l.support,
        });
    }

    /// New worlds, and the newest world corrections (at a merge, else at most once per
    /// [`MAP_CORRECTIONS_PERIOD`]), for the map file.
    fn map_events(&mut self, events: &[Event]) {
        if self.map.is_none() {
            return;
        }
        let mut merged = false;
        for e in events {
            match e {
                Event::WorldCreated { world, t_ns, cause } => self.send_to_map(MapRecord::World {
                    world: *world,
                    t_ns: *t_ns,
                    cause: *cause,
                }),
                Event::WorldsMerged(_) => merged = true,
                _ => {}
            }
        }
        let c = self.solver.corrections().borrow().clone();
        let (version, at) = self.map_corrections;
        if c.version != version && (merged || at.elapsed() >= MAP_CORRECTIONS_PERIOD) {
            self.map_corrections = (c.version, Instant::now());
            self.send_to_map(MapRecord::Corrections(c));
        }
    }

    /// Applies everything sent, then hands back the figures and the final trajectory (and
    /// sends both to the map file).
    fn finish(mut self) -> VerifyOutcome {
        let map = self.map.take();
        let Verifier {
            solver,
            store,
            mut records,
            latency,
            cpu,
            flown_ns: flown_s,
            ..
        } = self;
        let (trajectory, switches, corrections) = match solver.finish() {
            Ok((graph, events)) => {
                records.graph_events(events, &store);
                (
                    graph.corrected_keyframes(),
                    graph.loop_switches(),
                    graph.corrections(),
                )
            }
            Err(e) => {
                tracing::error!(error = %e, "pose graph lost; no final trajectory");
                (Vec::new(), Vec::new(), Default::default())
            }
        };
        if let Some(tx) = map {
            let _ = tx.send(MapRecord::Corrections(Arc::new(corrections)));
            // The file holds the stored keyframes' corrected poses (and the prior map's).
            let stored = trajectory
                .iter()
                .filter(|k| store.contains(k.id))
                .cloned()
                .collect();
            let _ = tx.send(MapRecord::Final {
                trajectory: stored,
                switches,
                totals: crate::map_store::FlightTotals {
                    keyframes_seen: records.stats.keyframes_in_graph,
                    flown_s: flown_s.map_or(0.0, |(a, b)| (b - a) as f64 * 1e-9),
                    cpu_s: cpu.seconds(),
                },
            });
        }
        VerifyOutcome {
            stats: records.stats,
            latency,
            trajectory,
            feature_bytes: store.stored_bytes(),
            relocalized_t_ns: records.relocalized_t_ns,
        }
    }

    fn reject(&mut self, c: &LoopCandidate, reason: &str) {
        *self
            .records
            .stats
            .loops_rejected
            .entry(reason.to_string())
            .or_default() += 1;
        if self.records.recorder.is_on() {
            let record = LoopRecord {
                query_id: c.query.id,
                matched_id: c.matched.id,
                query_t_ns: c.query.t_ns,
                matched_t_ns: c.matched.t_ns,
                query_world: c.query.world,
                matched_world: c.matched.world,
                score: c.score,
                pnp_inliers: 0,
                view_agreement: 0.0,
                support_m: 0.0,
                turned_yaw_deg: 0,
                query_from_matched_m: [0.0; 3],
                query_from_matched_xyzw: [0.0, 0.0, 0.0, 1.0],
            };
            self.records.recorder.record(Item::Verdict {
                verdict: Verdict {
                    record,
                    accepted: false,
                    reason: reason.to_string(),
                },
                edge: None,
            });
        }
    }
}

/// The figures the `verify` stage keeps and the events it tells the pilot.
struct Records {
    stats: StageStats,
    events: EventSender,
    /// This flight's first world; the worlds before it are the prior map's.
    first_world: u32,
    /// Keyframes of the prior map (0: no map loaded).
    map_keyframes: usize,
    relocalized_t_ns: Option<i64>,
    recorder: Recorder,
    fleet: Option<Arc<FleetLink>>,
}

impl Records {
    /// Counts a candidate left unchecked for `reason`.
    fn reject_reason(&mut self, reason: &str) {
        *self
            .stats
            .loops_rejected
            .entry(reason.to_string())
            .or_default() += 1;
    }

    /// Records what the graph reported and tells the pilot about merges and switched-off loops.
    fn graph_events(&mut self, list: Vec<Event>, store: &KeyframeStore) {
        for e in list {
            match e {
                Event::WorldsMerged(m) => self.merged(&m, store),
                Event::LoopSwitchedOff {
                    query,
                    matched,
                    switch,
                } => {
                    self.stats.loops_switched_off += 1;
                    self.events.send(
                        EventKind::Loop,
                        MavSeverity::MAV_SEVERITY_WARNING,
                        format!("relocd: loop {query}-{matched} switched off ({switch:.2})"),
                    );
                }
                Event::LoopHeld {
                    query,
                    matched,
                    agreeing,
                    support_m,
                } => {
                    self.stats.loops_held += 1;
                    tracing::debug!(
                        query,
                        matched,
                        agreeing,
                        support_m,
                        "loop held until enough others agree"
                    );
                }
                Event::InputRejected { reason } => {
                    self.stats.loops_refused_by_graph += 1;
                    tracing::debug!(%reason, "graph refused an input");
                }
                Event::WorldCreated { world, .. } => {
                    self.stats.worlds = self.stats.worlds.max(world.0 + 1)
                }
                Event::KidnapDetected { .. } => {}
            }
        }
    }

    fn merged(&mut self, m: &Merge, store: &KeyframeStore) {
        // The loop's query may be a keyframe the map did not store.
        let t_ns = store.get(m.via_loop.0).map(|k| k.t_ns).or_else(|| {
            self.stats
                .loops
                .iter()
                .rev()
                .find(|l| l.query_id == m.via_loop.0)
                .map(|l| l.query_t_ns)
        });
        let t_ns = t_ns.unwrap_or(0);
        let link = match m.link {
            MergeLink::Direct => "direct",
            MergeLink::Indirect => "chained",
        };
        let text = format!(
            "relocd: world {} joined world {} ({link})",
            m.world.0, m.reference.0
        );
        tracing::info!(%text, query = m.via_loop.0, matched = m.via_loop.1, "merge");
        self.events
            .send(EventKind::Merge, MavSeverity::MAV_SEVERITY_NOTICE, text);
        // The flight's output is in the map's frame from now on: waypoints of earlier flights
        // hold again.
        if self.map_keyframes > 0
            && m.reference.0 == 0
            && m.world.0 >= self.first_world
            && self.relocalized_t_ns.is_none()
        {
            self.relocalized_t_ns = Some(t_ns);
            let text = format!("relocd: relocalized in map (world {})", m.world.0);
            tracing::info!(%text, keyframes = self.map_keyframes, "relocalized in the prior map");
            self.events
                .send(EventKind::Merge, MavSeverity::MAV_SEVERITY_NOTICE, text);
        }
        // This flight's world now outputs in a peer's frame.
        if let Some(link) = &self.fleet
            && m.world.0 >= self.first_world
        {
            let frame = link.identity_of(m.reference);
            if frame.vehicle != link.vehicle() {
                let text = format!(
                    "relocd: world {} in vehicle {}'s frame {}",
                    m.world.0, frame.vehicle, frame.world
                );
                tracing::info!(%text, "joined a fleet peer's frame");
                self.events
                    .send(EventKind::Merge, MavSeverity::MAV_SEVERITY_NOTICE, text);
                self.stats
                    .fleet_joins
                    .push(crate::daemon::stage_stats::FleetJoin {
                        world: m.world.0,
                        frame_vehicle: frame.vehicle,
                        frame_world: frame.world,
                        t_ns,
                    });
            }
        }
        let record = MergeRecord {
            world: m.world.0,
            previous_reference: m.previous_reference.0,
            reference: m.reference.0,
            t_ns,
            query_id: m.via_loop.0,
            matched_id: m.via_loop.1,
            link: link.to_string(),
        };
        self.recorder.record(Item::Merge(record.clone()));
        self.stats.merges.push(record);
    }
}
