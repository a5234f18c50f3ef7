//! The map file in a daemon run (`map.*`, docs/map_store.md). [`MapSession::open`] runs at
//! start-up and does the cheap checks (a relocd map, this format, this descriptor model), so a
//! wrong file is refused before the daemon reports running. The `map` thread then reads the
//! prior map (integrity check, every keyframe against its checksum) while the VIO path already
//! runs, hands its keyframes to the `describe` and `verify` stages, and from then on writes
//! what the `verify` stage sends, a transaction at a time.
//!
//! Ids: a new flight's worlds are numbered after the map's (the VIO path starts at
//! [`MapSession::first_world`]); its keyframe `seq` is stored as `seq + next_keyframe_id`.
//! The map's keyframes take part in the pose graph as [`prior_graph_id`]s in world 0.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, SyncSender};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavSeverity;
use nalgebra::Isometry3;
use tokio::sync::watch;

use super::metrics::LatencySummary;
use crate::fc_link::{EventKind, EventSender};
use crate::geometry::{KeyframeFeatures, RectifiedCamera};
use crate::map_store::{
    FlightTotals, MapCorrection, MapKeyframe, MapLoop, MapStore, MapStoreError, MapWorld,
    WorldCorrection, WriteBatch,
};
use crate::place::coverage::CoverRule;
use crate::pose_graph::worlds::{NewWorldCause, WorldId};
use crate::pose_graph::{CorrectedKeyframe, Corrections};
use relocd_core::params::{MapAdmission, MapKeep, MapOnCorrupt, MapParams, Params};

/// Graph ids of the map's keyframes carry this bit, apart from the live keyframes' `seq`.
const PRIOR_ID_BIT: u64 = 1 << 62;

/// The pose-graph and detector id of the map keyframe stored as `stored_id`.
pub fn prior_graph_id(stored_id: u64) -> u64 {
    stored_id | PRIOR_ID_BIT
}

#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error(transparent)]
    Store(#[from] MapStoreError),
    #[error(
        "{0}; map.on_corrupt is stop, so relocd does not run (set it to fresh to start a new map beside it)"
    )]
    Damaged(MapStoreError),
    #[error("cannot start the map thread: {0}")]
    Thread(std::io::Error),
}

/// The map file of this run, checked and open.
pub struct MapSession {
    store: Option<MapStore>,
    file: PathBuf,
    /// The file held a map at start-up: the `map` thread loads it.
    prior: bool,
    keep: MapKeep,
    on_corrupt: MapOnCorrupt,
    batch: Duration,
    model: String,
    camera: RectifiedCamera,
    first_world: u32,
    next_keyframe_id: u64,
    /// With `map.admission: coverage`, the rule that retires redundant keyframes when the
    /// flight ends: the narrow one (`map.pass_*`), which keeps a pass's views; and the loops
    /// per pair of worlds kept as join evidence (`pose_graph.merge_min_loops`).
    retire: Option<(CoverRule, usize)>,
}

/// `map.path` made absolute: relative paths are in the state folder.
pub fn map_file(params: &MapParams, state_dir: &Path) -> Option<PathBuf> {
    let raw = params.path.trim();
    if raw.is_empty() {
        return None;
    }
    let p = Path::new(raw);
    Some(if p.is_absolute() {
        p.to_path_buf()
    } else {
        state_dir.join(p)
    })
}

/// `NAME.fresh-UNIXSECONDS.relocd` beside a damaged `NAME.relocd`.
fn fresh_beside(file: &Path) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let stem = file
        .file_stem()
        .map_or_else(|| "map".into(), |s| s.to_string_lossy().into_owned());
    file.with_file_name(format!("{stem}.fresh-{secs}.relocd"))
}

impl MapSession {
    /// Opens `file` for a run whose descriptors come from `model` and whose rectified left
    /// camera is `camera`. Another model's map is refused; a damaged one is refused or set
    /// aside as `map.on_corrupt` says. `None` when there is nothing to load or keep.
    pub fn open(
        all: &Params,
        file: PathBuf,
        model: &str,
        camera: &RectifiedCamera,
    ) -> Result<Option<MapSession>, MapError> {
        let params = &all.map;
        let mut session = MapSession {
            store: None,
            file: file.clone(),
            prior: false,
            keep: params.keep,
            on_corrupt: params.on_corrupt,
            batch: Duration::from_secs_f64(params.batch_s),
            model: model.to_string(),
            camera: camera.clone(),
            first_world: 0,
            next_keyframe_id: 0,
            retire: (params.admission == MapAdmission::Coverage).then(|| {
                (
                    CoverRule::pass_from_params(params),
                    all.pose_graph.merge_min_loops as usize,
                )
            }),
        };
        if !file.exists() {
            if params.keep == MapKeep::None {
                tracing::warn!(file = %file.display(), "no map file, and map.keep is none: running without a map");
                return Ok(None);
            }
            session.store = Some(MapStore::create(&file, model, camera)?);
            tracing::info!(file = %file.display(), "new map file");
            return Ok(Some(session));
        }
        let opened = MapStore::open_header(&file, params.keep == MapKeep::All);
        let store = match opened.and_then(|s| s.require_model(model).map(|()| s)) {
            Ok(s) => s,
            Err(e) if e.is_damage() => return session.damaged(e).map(Some),
            Err(e) => return Err(e.into()),
        };
        let (next_world, next_keyframe_id) = store.next_ids()?;
        session.store = Some(store);
        session.prior = true;
        session.first_world = next_world;
        session.next_keyframe_id = next_keyframe_id;
        Ok(Some(session))
    }

    /// `map.on_corrupt` for a damaged file: refuse, or a fresh map beside it.
    fn damaged(mut self, e: MapStoreError) -> Result<MapSession, MapError> {
        match self.on_corrupt {
            MapOnCorrupt::Stop => Err(MapError::Damaged(e)),
            MapOnCorrupt::Fresh => {
                let fresh = fresh_beside(&self.file);
                tracing::error!(error = %e, fresh = %fresh.display(), "damaged map left untouched; starting a fresh map beside it");
                self.store = Some(MapStore::create(&fresh, &self.model, &self.camera)?);
                self.file = fresh;
                self.prior = false;
                self.first_world = 0;
                self.next_keyframe_id = 0;
                Ok(self)
            }
        }
    }

    /// The first world id of this run: the map's worlds come before it.
    pub fn first_world(&self) -> u32 {
        self.first_world
    }

    pub fn keeps(&self) -> bool {
        self.keep == MapKeep::All
    }
}

/// A record the `verify` stage sends to the map thread.
pub(super) enum MapRecord {
    Keyframe {
        seq: u64,
        t_ns: i64,
        world: WorldId,
        world_from_body: Isometry3<f64>,
        descriptor: Vec<f32>,
        features: KeyframeFeatures,
    },
    World {
        world: WorldId,
        t_ns: i64,
        cause: NewWorldCause,
    },
    Corrections(Arc<Corrections>),
    Loop {
        query: u64,
        matched: u64,
        query_from_matched: Isometry3<f64>,
        inliers: u32,
    },
    /// The run's final trajectory (its stored keyframes) and loop switches, and what it saw
    /// and spent, at shutdown.
    Final {
        trajectory: Vec<CorrectedKeyframe>,
        switches: Vec<(u64, u64, f64)>,
        totals: FlightTotals,
    },
}

/// A map keyframe for the `describe` stage's detector.
pub(super) struct PriorDescriptor {
    pub(super) graph_id: u64,
    pub(super) t_ns: i64,
    /// Map frame ← FLU body: the view it holds, for the admission rule.
    pub(super) map_from_body: Isometry3<f64>,
    pub(super) descriptor: Vec<f32>,
}

/// The map's keyframes for the `verify` stage: features and map poses.
pub(super) struct PriorFeatures {
    /// Worlds the map numbers (the live flight's come after).
    pub(super) worlds: u32,
    pub(super) keyframes: Vec<(u64, i64, Isometry3<f64>, KeyframeFeatures)>,
}

/// Figures of the map in the run's summary.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapStats {
    pub file: String,
    /// Map keyframes loaded for relocalization (in the map frame).
    pub loaded_keyframes: u64,
    /// Map keyframes of worlds that never joined the map frame (not loaded).
    pub unmerged_keyframes: u64,
    /// Reading, checking and handing over the prior map (s), while the VIO path runs.
    pub load_s: f64,
    pub keyframes_written: u64,
    /// Keyframes the end of the flight retired as redundant (`map.admission: coverage`).
    #[serde(default)]
    pub keyframes_retired: u64,
    pub transactions: u64,
    /// Transactions that failed; their records were kept and written with the next one.
    pub write_errors: u64,
    pub commit: LatencySummary,
    /// The file at shutdown: keyframes in it, and its size per keyframe (bytes).
    pub file_keyframes: u64,
    pub file_bytes_per_keyframe: Option<f64>,
    /// VIO time of the keyframe whose loop joined this flight to the map (relocalization).
    pub relocalized_t_ns: Option<i64>,
}

/// The running `map` thread and the ends the stages use.
pub(super) struct MapThread {
    pub(super) handle: JoinHandle<MapStats>,
    pub(super) records: Option<Sender<MapRecord>>,
}

/// What the stages get of a started map thread.
pub(super) struct MapEnds {
    pub(super) describe: Option<Receiver<Vec<PriorDescriptor>>>,
    pub(super) verify: Option<Receiver<PriorFeatures>>,
}

/// Starts the `map` thread. `fatal` gets the error that stops the daemon (a map found damaged
/// while loading, with `map.on_corrupt: stop`).
pub(super) fn start(
    session: MapSession,
    events: EventSender,
    fatal: watch::Sender<Option<String>>,
) -> Result<(MapThread, MapEnds), MapError> {
    let (describe_tx, describe_rx) = std::sync::mpsc::sync_channel(1);
    let (verify_tx, verify_rx) = std::sync::mpsc::sync_channel(1);
    let (records_tx, records_rx) = std::sync::mpsc::channel();
    let keeps = session.keeps();
    let handle = std::thread::Builder::new()
        .name("map".to_string())
        .spawn(move || {
            map_thread(
                session,
                (describe_tx, verify_tx),
                records_rx,
                &events,
                &fatal,
            )
        })
        .map_err(MapError::Thread)?;
    Ok((
        MapThread {
            handle,
            records: keeps.then_some(records_tx),
        },
        MapEnds {
            describe: Some(describe_rx),
            verify: Some(verify_rx),
        },
    ))
}

/// Loads the prior map, then writes records until the `verify` stage hangs up.
fn map_thread(
    mut session: MapSession,
    (describe_tx, verify_tx): (SyncSender<Vec<PriorDescriptor>>, SyncSender<PriorFeatures>),
    records: Receiver<MapRecord>,
    events: &EventSender,
    fatal: &watch::Sender<Option<String>>,
) -> MapStats {
    let started = Instant::now();
    let mut stats = MapStats {
        file: session.file.display().to_string(),
        ..MapStats::default()
    };
    let worlds = session.first_world;
    let mut prior = Vec::new();
    if session.prior {
        match load(&session) {
            Ok(p) => {
                stats.unmerged_keyframes = p.unmerged_keyframes as u64;
                prior = p.keyframes;
            }
            Err(e) => {
                tracing::error!(error = %e, "map not loaded");
                events.send(
                    EventKind::Map,
                    MavSeverity::MAV_SEVERITY_ERROR,
                    "relocd: map not loaded".to_string(),
                );
                session.store = None;
                if !e.is_damage() {
                    // Not the file's fault (an I/O error): this run flies without the map and
                    // writes nothing to it.
                } else if session.on_corrupt == MapOnCorrupt::Fresh {
                    let camera = session.camera.clone();
                    match session.damaged(e) {
                        Ok(s) => {
                            stats.file = s.file.display().to_string();
                            session = s;
                        }
                        Err(e) => {
                            let _ = fatal.send(Some(e.to_string()));
                            session = MapSession::closed(camera);
                        }
                    }
                } else {
                    let _ = fatal.send(Some(MapError::Damaged(e).to_string()));
                }
            }
        }
    }
    stats.loaded_keyframes = prior.len() as u64;
    let mut descriptors = Vec::with_capacity(prior.len());
    let mut features = PriorFeatures {
        worlds,
        keyframes: Vec::with_capacity(prior.len()),
    };
    for k in prior {
        let graph_id = prior_graph_id(k.id);
        descriptors.push(PriorDescriptor {
            graph_id,
            t_ns: k.t_ns,
            map_from_body: k.map_from_body,
            descriptor: k.descriptor,
        });
        features
            .keyframes
            .push((graph_id, k.t_ns, k.map_from_body, k.features));
    }
    // The stages wait for these before their first keyframe; either may have stopped.
    let _ = describe_tx.send(descriptors);
    let _ = verify_tx.send(features);
    stats.load_s = started.elapsed().as_secs_f64();
    if stats.loaded_keyframes > 0 {
        tracing::info!(
            file = %stats.file,
            keyframes = stats.loaded_keyframes,
            unmerged = stats.unmerged_keyframes,
            load_s = stats.load_s,
            "map loaded"
        );
    }
    let mut writer = Writer::new(session, worlds);
    writer.run(&records, &mut stats);
    stats
}

/// The checks and the read of the prior map.
fn load(session: &MapSession) -> Result<crate::map_store::PriorMap, MapStoreError> {
    let Some(store) = &session.store else {
        return Ok(crate::map_store::PriorMap::default());
    };
    store.check()?;
    store.prior_map()
}

impl MapSession {
    /// A session with no file: records are taken and dropped.
    fn closed(camera: RectifiedCamera) -> MapSession {
        MapSession {
            store: None,
            file: PathBuf::new(),
            prior: false,
            keep: MapKeep::None,
            on_corrupt: MapOnCorrupt::Stop,
            batch: Duration::ZERO,
            model: String::new(),
            camera,
            first_world: 0,
            next_keyframe_id: 0,
            retire: None,
        }
    }
}

/// Turns records into transactions.
struct Writer {
    store: Option<MapStore>,
    batch_wait: Duration,
    flight: u32,
    /// This flight's first world (daemon numbering); the worlds before it are the map's.
    first_live: u32,
    /// Daemon ids → stored ids: the map's worlds and keyframes keep theirs; in a fresh map
    /// beside a damaged one (after the VIO path numbered from the damaged map's worlds) the
    /// live worlds are shifted down to start at 0.
    world_shift: u32,
    keyframe_base: u64,
    pending: WriteBatch,
    retire: Option<(CoverRule, usize)>,
}

impl Writer {
    fn new(mut session: MapSession, first_live: u32) -> Writer {
        let mut store = if session.keeps() {
            session.store.take()
        } else {
            None
        };
        let flight = match store.as_mut().map(MapStore::begin_flight) {
            Some(Ok(f)) => f,
            Some(Err(e)) => {
                tracing::error!(error = %e, "map: cannot record the flight; nothing is written");
                store = None;
                0
            }
            None => 0,
        };
        Writer {
            store,
            batch_wait: session.batch,
            flight,
            first_live,
            world_shift: first_live.saturating_sub(session.first_world),
            keyframe_base: session.next_keyframe_id,
            pending: WriteBatch::default(),
            retire: session.retire,
        }
    }

    fn stored_world(&self, w: WorldId) -> u32 {
        w.0.saturating_sub(self.world_shift)
    }

    fn stored_keyframe(&self, graph_id: u64) -> u64 {
        if graph_id & PRIOR_ID_BIT != 0 {
            graph_id & !PRIOR_ID_BIT
        } else {
            graph_id + self.keyframe_base
        }
    }

    /// Commits what came within `map.batch_s` of the first pending record, until the `verify`
    /// stage hangs up; then folds the write-ahead log in.
    fn run(&mut self, records: &Receiver<MapRecord>, stats: &mut MapStats) {
        let mut latency = super::metrics::StageLatencies::default();
        let mut open = true;
        while open {
            let Ok(first) = records.recv() else { break };
            self.take(first);
            let deadline = Instant::now() + self.batch_wait;
            loop {
                let left = deadline.saturating_duration_since(Instant::now());
                match records.recv_timeout(left) {
                    Ok(r) => self.take(r),
                    Err(RecvTimeoutError::Timeout) => break,
                    Err(RecvTimeoutError::Disconnected) => {
                        open = false;
                        break;
                    }
                }
            }
            self.commit(stats, &mut latency);
        }
        self.commit(stats, &mut latency);
        if let (Some(store), Some((rule, join_loops))) = (&mut self.store, self.retire)
            && self.pending.is_empty()
        {
            match store.compact(rule, join_loops, false) {
                Ok(r) => {
                    stats.keyframes_retired = r.keyframes_before - r.keyframes_after;
                    tracing::info!(
                        retired = stats.keyframes_retired,
                        kept = r.keyframes_after,
                        "map: redundant keyframes retired"
                    );
                }
                Err(e) => tracing::warn!(error = %e, "map: redundant keyframes not retired"),
            }
        }
        if let Some(store) = &self.store {
            if let Err(e) = store.checkpoint() {
                tracing::warn!(error = %e, "map: write-ahead log not folded in (it is replayed at the next open)");
            }
            if let Ok(info) = store.info() {
                stats.file_keyframes = info.keyframes;
                stats.file_bytes_per_keyframe = info.bytes_per_keyframe;
            }
        }
        stats.commit = latency.summaries().remove("map_commit").unwrap_or_default();
    }

    fn commit(&mut self, stats: &mut MapStats, latency: &mut super::metrics::StageLatencies) {
        let Some(store) = &mut self.store else {
            self.pending = WriteBatch::default();
            return;
        };
        if self.pending.is_empty() {
            return;
        }
        let t = Instant::now();
        match store.write(&self.pending) {
            Ok(()) => {
                latency.record("map_commit", t.elapsed());
                stats.transactions += 1;
                stats.keyframes_written += self.pending.keyframes.len() as u64;
                self.pending = WriteBatch::default();
            }
            Err(e) => {
                // Kept for the next transaction (a full disk may free up): nothing is dropped.
                stats.write_errors += 1;
                tracing::error!(error = %e, pending = self.pending.keyframes.len(), "map: transaction failed; retried with the next");
            }
        }
    }

    fn take(&mut self, r: MapRecord) {
        match r {
            MapRecord::Keyframe {
                seq,
                t_ns,
                world,
                world_from_body,
                descriptor,
                features,
            } => {
                let k = MapKeyframe {
                    id: self.stored_keyframe(seq),
                    t_ns,
                    world: self.stored_world(world),
                    world_from_body,
                    descriptor,
                    features,
                };
                self.pending.keyframes.push(k);
            }
            MapRecord::World { world, t_ns, cause } if world.0 >= self.first_live => {
                let w = MapWorld {
                    id: self.stored_world(world),
                    flight: self.flight,
                    t_ns,
                    cause: cause_word(cause).to_string(),
                    reference: self.stored_world(world),
                    ref_from_world: Isometry3::identity(),
                };
                self.pending.worlds.push(w);
            }
            MapRecord::World { .. } => {}
            MapRecord::Corrections(c) => {
                for w in c.worlds.iter().filter(|w| w.world.0 >= self.first_live) {
                    let wc = WorldCorrection {
                        world: self.stored_world(w.world),
                        reference: self.stored_world(w.reference),
                        ref_from_world: w.ref_from_world,
                    };
                    self.pending.world_corrections.push(wc);
                }
            }
            MapRecord::Loop {
                query,
                matched,
                query_from_matched,
                inliers,
            } => {
                let l = MapLoop {
                    query: self.stored_keyframe(query),
                    matched: self.stored_keyframe(matched),
                    query_from_matched,
                    inliers,
                    switch: None,
                };
                self.pending.loops.push(l);
            }
            MapRecord::Final {
                trajectory,
                switches,
                totals,
            } => {
                self.pending.flight = totals;
                for k in trajectory.iter().filter(|k| k.id & PRIOR_ID_BIT == 0) {
                    let c = MapCorrection {
                        id: self.stored_keyframe(k.id),
                        reference: self.stored_world(k.reference),
                        ref_from_body: k.ref_from_body,
                    };
                    self.pending.corrections.push(c);
                }
                for (q, m, s) in switches {
                    let sw = (self.stored_keyframe(q), self.stored_keyframe(m), s);
                    self.pending.loop_switches.push(sw);
                }
            }
        }
    }
}

fn cause_word(c: NewWorldCause) -> &'static str {
    match c {
        NewWorldCause::Start => "start",
        NewWorldCause::FeatureCollapse { .. } => "feature_collapse",
        NewWorldCause::SessionChange { .. } => "session_change",
        NewWorldCause::PriorMap => "prior_map",
        NewWorldCause::FleetFrame => "fleet_frame",
    }
}
