//! `relocd station`: the fleet's map, gathered on the ground. No camera and no autopilot: it
//! takes every accepted vehicle's keyframes (with their features, fetched on request) and the
//! loops the vehicles verified, joins the vehicles' frames with the pose graph's own rule
//! (`pose_graph.merge_min_loops` agreeing loops), and writes one map file in the format a
//! vehicle loads as its prior map (docs/map_store.md), its world 0 the fleet's anchor frame.
//!
//! It takes a vehicle's loop only when its own geometric check of the two keyframes' features
//! agrees with it (`Station::check_loop`).
//!
//! Its state is what the vehicles announced: a station that starts (or starts again) asks each
//! vehicle for its history ([`super::FleetLink`]), so it catches up on what it missed without
//! copies, and it rewrites the whole file from that state (a new file renamed over the old).

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use nalgebra::Isometry3;

use super::link::{FleetLink, PeerEnds, PeerKeyframe};
use super::{FleetCounts, FleetError, peer_graph_id};
use crate::geometry::{KeyframeFeatures, RectifiedCamera};
use crate::map_store::{MapCorrection, MapKeyframe, MapLoop, MapStore, MapWorld, WriteBatch};
use crate::pose_graph::worlds::WorldId;
use crate::pose_graph::{FleetAnchors, Keyframe, LoopMeasurement, PoseGraph};
use relocd_core::fleet::{KeyframeIdentity, LoopRecord, WorldIdentity};
use relocd_core::params::Params;

/// What the station needs besides its parameters.
pub struct StationConfig {
    pub params: Params,
    /// The map file it writes.
    pub file: PathBuf,
    /// The descriptor model's identity (`sha256:HEX@WxH`), recorded in the file.
    pub model: String,
    /// The fleet's rectified left camera, in its calibration body: the map holds one camera.
    pub camera: RectifiedCamera,
    /// `T_calibration_body←FLU`, which moves fetched features into that body.
    pub calibration_from_vio: Isometry3<f64>,
    /// How often the file is rewritten while keyframes come.
    pub write_period: Duration,
}

/// What a station run did, printed when it stops.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StationSummary {
    pub keyframes: u64,
    pub loops: u64,
    /// Vehicles' loops its own check of the two keyframes did not confirm.
    pub loops_rejected: u64,
    /// Loops still waiting for a keyframe the station never held when it stopped.
    pub loops_unplaced: u64,
    /// Vehicles' frames, and the frame each ended up in (the anchor of its joined group).
    pub frames: BTreeMap<String, String>,
    pub writes: u64,
    pub write_errors: u64,
    /// Keyframes whose features never came, or came in another camera than the map's.
    pub keyframes_unfetched: u64,
    pub keyframes_other_camera: u64,
    pub link: FleetCounts,
}

/// A keyframe the station holds.
struct Held {
    id: KeyframeIdentity,
    world: WorldId,
    t_ns: i64,
    frame_from_body: Isometry3<f64>,
    descriptor: Vec<f32>,
    features: KeyframeFeatures,
}

/// Tries per keyframe to fetch its features, a tick apart.
const FETCH_TRIES: u32 = 5;
/// Loops whose keyframes have not come yet are kept, up to this many.
const MAX_PENDING_LOOPS: usize = 100_000;

/// Whether two cameras measure alike (features of one are valid in the other).
fn same_camera(a: &RectifiedCamera, b: &RectifiedCamera) -> bool {
    a.width_px == b.width_px
        && a.height_px == b.height_px
        && (a.f_px - b.f_px).abs() < 1e-6
        && (a.cx_px - b.cx_px).abs() < 1e-6
        && (a.cy_px - b.cy_px).abs() < 1e-6
        && (a.baseline_m - b.baseline_m).abs() < 1e-9
        && (a.body_from_cam.translation.vector - b.body_from_cam.translation.vector).norm() < 1e-6
        && a.body_from_cam.rotation.angle_to(&b.body_from_cam.rotation) < 1e-6
}

/// The station's state between ticks.
struct Station {
    config: StationConfig,
    link: FleetLink,
    ends: PeerEnds,
    graph: PoseGraph,
    held: HashMap<u64, Held>,
    waiting: VecDeque<(PeerKeyframe, u32)>,
    loops: Vec<LoopRecord>,
    pending_loops: Vec<LoopRecord>,
    frames: HashMap<WorldId, WorldIdentity>,
    summary: StationSummary,
    dirty: bool,
}

/// Runs the station until `stop` is set, then takes what still waits and writes the file a
/// last time.
pub fn run_station(config: StationConfig, stop: &AtomicBool) -> Result<StationSummary, FleetError> {
    let p = &config.params;
    let frames = p.fleet.max_peer_frames;
    let (link, ends) = FleetLink::open(&p.fleet, (0, frames))?;
    let mut graph = PoseGraph::new(p.pose_graph.clone());
    let anchors = FleetAnchors {
        vehicle: u16::from(p.fleet.vehicle_id),
        frames,
        peers_last: false,
    };
    graph
        .load_prior(0, Vec::new(), Some(anchors))
        .map_err(|e| FleetError::Zenoh(format!("station graph: {e}")))?;
    let mut s = Station {
        config,
        link,
        ends,
        graph,
        held: HashMap::new(),
        waiting: VecDeque::new(),
        loops: Vec::new(),
        pending_loops: Vec::new(),
        frames: HashMap::new(),
        summary: StationSummary::default(),
        dirty: false,
    };
    let mut last_write = Instant::now();
    let mut last_line = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        s.tick();
        if s.dirty && last_write.elapsed() >= s.config.write_period {
            s.write();
            last_write = Instant::now();
        }
        if last_line.elapsed() >= Duration::from_secs(5) {
            last_line = Instant::now();
            tracing::info!(
                keyframes = s.held.len(),
                loops = s.loops.len(),
                waiting = s.waiting.len(),
                "station"
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // Stopping: what still waits gets its remaining tries while the vehicles answer, and what
    // never came is counted, not lost without a word.
    loop {
        let before = s.waiting.len();
        s.tick();
        if s.waiting.is_empty() || s.waiting.len() >= before {
            break;
        }
    }
    if !s.waiting.is_empty() {
        tracing::warn!(
            keyframes = s.waiting.len(),
            "station: stopped before these keyframes' features came; left out"
        );
        s.summary.keyframes_unfetched += s.waiting.len() as u64;
    }
    if s.dirty {
        s.write();
    }
    s.summary.keyframes = s.held.len() as u64;
    s.summary.loops = s.loops.len() as u64;
    s.summary.loops_unplaced = s.pending_loops.len() as u64;
    let corrections = s.graph.corrections();
    for (world, id) in &s.frames {
        let reference = corrections
            .get(*world)
            .and_then(|c| s.frames.get(&c.reference))
            .unwrap_or(id);
        s.summary.frames.insert(
            format!("{}/{}", id.vehicle, id.world),
            format!("{}/{}", reference.vehicle, reference.world),
        );
    }
    let Station { link, summary, .. } = s;
    Ok(StationSummary {
        link: link.close(),
        ..summary
    })
}

impl Station {
    /// Takes what came: keyframes (their features fetched), then the loops they allow.
    fn tick(&mut self) {
        for k in self.ends.verify.try_iter() {
            self.waiting.push_back((k, 0));
        }
        // The describe end is a vehicle's; the station's detector is the vehicles' own.
        while self.ends.describe.try_recv().is_ok() {}
        let mut retry = VecDeque::new();
        while let Some((k, tries)) = self.waiting.pop_front() {
            match self
                .link
                .fetch_features(k.id, &self.config.calibration_from_vio)
            {
                Ok(f) if same_camera(f.camera(), &self.config.camera) => self.hold(k, f),
                Ok(_) => {
                    self.summary.keyframes_other_camera += 1;
                    tracing::warn!(
                        vehicle = k.id.vehicle,
                        keyframe = k.id.keyframe,
                        "station: features in another camera than the map's; keyframe left out"
                    );
                }
                Err(e) if tries + 1 < FETCH_TRIES => {
                    tracing::debug!(error = %e, "station: features not fetched yet");
                    retry.push_back((k, tries + 1));
                }
                Err(e) => {
                    self.summary.keyframes_unfetched += 1;
                    tracing::warn!(error = %e, "station: keyframe left out");
                }
            }
        }
        self.waiting = retry;
        self.pending_loops.extend(self.ends.loops.try_iter());
        let pending = std::mem::take(&mut self.pending_loops);
        for l in pending {
            let (q, m) = (peer_graph_id(l.query), peer_graph_id(l.matched));
            if !(self.held.contains_key(&q) && self.held.contains_key(&m)) {
                if self.pending_loops.len() < MAX_PENDING_LOOPS {
                    self.pending_loops.push(l);
                }
                continue;
            }
            let Some(measurement) = self.check_loop(&l) else {
                self.summary.loops_rejected += 1;
                continue;
            };
            match self.graph.add_loop(&measurement) {
                Ok(_) => {
                    self.loops.push(l);
                    self.dirty = true;
                }
                Err(e) => tracing::debug!(error = %e, "station: loop not taken"),
            }
        }
    }

    /// A vehicle's loop, checked again on the two keyframes' features: taken (with the
    /// station's own measurement) only when the check passes and agrees with the record
    /// within `pose_graph.merge_agree_*`. A forged loop, or one whose pose was altered, does
    /// not pass; nor does one a vehicle found only from a turned view of its query.
    fn check_loop(&self, l: &LoopRecord) -> Option<LoopMeasurement> {
        let (q, m) = (peer_graph_id(l.query), peer_graph_id(l.matched));
        let (hq, hm) = (self.held.get(&q)?, self.held.get(&m)?);
        let p = &self.config.params;
        let verdict =
            crate::geometry::relative_pose_turned(&hq.features, &[], &hm.features, &p.geometry);
        let Ok(crate::geometry::LoopVerdict::Accepted {
            a_from_b,
            pnp,
            support,
            ..
        }) = verdict
        else {
            tracing::info!(query = ?l.query, matched = ?l.matched, "station: loop not confirmed by its own check");
            return None;
        };
        let vio_from_calibration = self.config.calibration_from_vio.inverse();
        let measured = vio_from_calibration * a_from_b * self.config.calibration_from_vio;
        let apart = measured.inverse() * l.query_from_matched;
        let (m_off, deg_off) = (
            apart.translation.vector.norm(),
            apart.rotation.angle().to_degrees(),
        );
        if m_off > p.pose_graph.merge_agree_m || deg_off > p.pose_graph.merge_agree_deg {
            tracing::warn!(query = ?l.query, matched = ?l.matched, m_off, deg_off, "station: a loop whose pose its own check contradicts");
            return None;
        }
        Some(LoopMeasurement {
            query: q,
            matched: m,
            query_from_matched: measured,
            inliers: pnp.inliers as u32,
            support: support.transformed(&vio_from_calibration),
        })
    }

    fn hold(&mut self, k: PeerKeyframe, features: KeyframeFeatures) {
        let kf = Keyframe {
            id: k.graph_id,
            t_ns: k.t_ns,
            vio_session: u64::MAX,
            world_from_body: k.frame_from_body,
        };
        if let Err(e) = self.graph.add_peer_keyframe(k.world, k.frame, kf) {
            tracing::warn!(error = %e, "station: keyframe not taken");
            return;
        }
        self.frames.insert(k.world, k.frame);
        self.held.insert(
            k.graph_id,
            Held {
                id: k.id,
                world: k.world,
                t_ns: k.t_ns,
                frame_from_body: k.frame_from_body,
                descriptor: k.descriptor,
                features,
            },
        );
        self.dirty = true;
    }

    /// Solves the graph and writes the whole map file anew.
    fn write(&mut self) {
        if let Err(e) = self.graph.solve() {
            tracing::warn!(error = %e, "station: graph not solved; the file waits");
            self.summary.write_errors += 1;
            return;
        }
        match self.write_file() {
            Ok(()) => {
                self.summary.writes += 1;
                self.dirty = false;
            }
            Err(e) => {
                self.summary.write_errors += 1;
                tracing::error!(error = %e, file = %self.config.file.display(), "station: map not written");
            }
        }
    }

    fn write_file(&self) -> Result<(), crate::map_store::MapStoreError> {
        // Stored worlds by fleet identity: the lowest, the fleet's anchor, is world 0.
        let mut frames: Vec<(WorldIdentity, WorldId)> =
            self.frames.iter().map(|(w, id)| (*id, *w)).collect();
        frames.sort();
        let stored: HashMap<WorldId, u32> = frames
            .iter()
            .enumerate()
            .map(|(i, (_, w))| (*w, i as u32))
            .collect();
        let stored_world = |w: WorldId| stored.get(&w).copied().unwrap_or(0);
        let stored_id = |k: KeyframeIdentity| (u64::from(k.vehicle) << 44) | k.keyframe;
        let corrections = self.graph.corrections();
        let mut batch = WriteBatch::default();
        for (id, w) in &frames {
            let c = corrections.get(*w);
            batch.worlds.push(MapWorld {
                id: stored_world(*w),
                flight: 0,
                t_ns: 0,
                cause: format!("fleet_frame {}/{}", id.vehicle, id.world),
                reference: c.map_or(stored_world(*w), |c| stored_world(c.reference)),
                ref_from_world: c.map_or(Isometry3::identity(), |c| c.ref_from_world),
            });
        }
        let mut held: Vec<&Held> = self.held.values().collect();
        held.sort_by_key(|h| (h.id.vehicle, h.id.keyframe));
        for h in &held {
            batch.keyframes.push(MapKeyframe {
                id: stored_id(h.id),
                t_ns: h.t_ns,
                world: stored_world(h.world),
                world_from_body: h.frame_from_body,
                descriptor: h.descriptor.clone(),
                features: h.features.clone(),
            });
        }
        let by_graph: HashMap<u64, KeyframeIdentity> =
            self.held.iter().map(|(g, h)| (*g, h.id)).collect();
        for k in self.graph.corrected_keyframes() {
            if let Some(id) = by_graph.get(&k.id) {
                batch.corrections.push(MapCorrection {
                    id: stored_id(*id),
                    reference: stored_world(k.reference),
                    ref_from_body: k.ref_from_body,
                });
            }
        }
        let switches: HashMap<(u64, u64), f64> = self
            .graph
            .loop_switches()
            .into_iter()
            .map(|(q, m, s)| ((q, m), s))
            .collect();
        for l in &self.loops {
            batch.loops.push(MapLoop {
                query: stored_id(l.query),
                matched: stored_id(l.matched),
                query_from_matched: l.query_from_matched,
                inliers: l.inliers,
                switch: switches
                    .get(&(peer_graph_id(l.query), peer_graph_id(l.matched)))
                    .copied(),
            });
        }
        let file = &self.config.file;
        let tmp = PathBuf::from(format!("{}.tmp-{}", file.display(), std::process::id()));
        remove_files(&tmp, &["", "-wal", "-shm"]);
        let mut store = MapStore::create(&tmp, &self.config.model, &self.config.camera)?;
        store.begin_flight()?;
        store.write(&batch)?;
        store.checkpoint()?;
        drop(store);
        // The old file's companions would be replayed into the new one.
        remove_files(file, &["-wal", "-shm"]);
        std::fs::rename(&tmp, file).map_err(|source| crate::map_store::MapStoreError::Stat {
            file: file.clone(),
            source,
        })?;
        tracing::info!(file = %file.display(), keyframes = held.len(), loops = self.loops.len(), "station: map written");
        Ok(())
    }
}

/// Removes `file` with each suffix (a map file and its SQLite companions), where there.
fn remove_files(file: &Path, suffixes: &[&str]) {
    for suffix in suffixes {
        let f = PathBuf::from(format!("{}{suffix}", file.display()));
        if f.exists()
            && let Err(e) = std::fs::remove_file(&f)
        {
            tracing::warn!(file = %f.display(), error = %e, "station: cannot remove");
        }
    }
}
