//! The image side of the daemon, as Kuse & Shen's producer-consumer threads:
//!
//! 1. accepted keyframes wait in a bounded [`StageQueue`] ([`super::queue`]); when it is full the
//!    oldest waiting keyframe is dropped and counted, so the VIO path that fills it never waits;
//! 2. the `describe` thread (`describe.rs`) computes the whole-image descriptor and the stereo
//!    ORB features of a keyframe side by side, frees its images and asks the loop detector for
//!    a candidate;
//! 3. the `verify` thread keeps every keyframe's features, checks candidates geometrically and
//!    feeds keyframes and verified loops to the pose-graph thread ([`GraphSolver`]), whose
//!    corrections the VIO path applies ([`super::verify`]).
//!
//! This file starts the group (and the map thread and the fleet link) and collects its figures
//! when it stops.

use std::collections::VecDeque;
use std::sync::mpsc::sync_channel;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use tokio::sync::watch;

use super::describe::{DescribeEnds, DescribeOutcome, describe_loop};
use super::map::{self, MapSession, MapStats, MapThread};
use super::queue::{Completion, StageItem, StageQueue, settled};
use super::stage_stats::StageStats;
use super::verify::{Verified, VerifyOutcome, VerifyProgress, verify_loop};
use crate::fc_link::EventSender;
use crate::fleet::{FleetLink, PeerEnds};
use crate::geometry::calibration::{CalibrationError, StereoCalibration};
use crate::geometry::{GeometryError, StereoFrontend};
use crate::place::descriptor::Descriptor;
use crate::pose_graph::{
    CorrectedKeyframe, Corrections, FleetAnchors, GraphSolver, PoseGraphError,
};
use relocd_core::params::{FleetOutputFrame, Params};

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("camera.calibration {path}: {source}")]
    Calibration {
        path: String,
        source: CalibrationError,
    },
    #[error("camera.calibration {path}: {source}")]
    Geometry { path: String, source: GeometryError },
    #[error("image stages: {0}")]
    OpenCv(GeometryError),
    #[error("cannot start the {stage} thread: {source}")]
    Thread {
        stage: &'static str,
        source: std::io::Error,
    },
    #[error(transparent)]
    Graph(#[from] PoseGraphError),
    #[error(transparent)]
    Place(#[from] crate::place::detector::PlaceError),
    #[error(transparent)]
    Map(#[from] map::MapError),
    #[error(transparent)]
    Fleet(#[from] crate::fleet::FleetError),
}

/// What the stages hand back when they stop.
pub struct StageOutcome {
    pub stats: StageStats,
    /// Every graph keyframe after the last solve, in the reference frame of its set.
    pub trajectory: Vec<CorrectedKeyframe>,
}

/// The running image stages.
pub struct ImageStages {
    queue: Arc<StageQueue>,
    completions: Arc<Mutex<VecDeque<Completion>>>,
    corrections: watch::Receiver<Arc<Corrections>>,
    describe: JoinHandle<DescribeOutcome>,
    verify: JoinHandle<VerifyOutcome>,
    map: Option<JoinHandle<MapStats>>,
    first_world: u32,
    cpu: super::metrics::StageCpu,
    fleet: Option<Arc<FleetLink>>,
}

/// Loads `camera.calibration`; `None` when it is empty (loop closure off).
pub fn load_calibration(params: &Params) -> Result<Option<StereoCalibration>, StageError> {
    let raw = params.camera.calibration.trim();
    if raw.is_empty() {
        return Ok(None);
    }
    // A parameters file's relative path was made absolute when it was loaded.
    let path = std::path::Path::new(raw);
    StereoCalibration::load(path)
        .map(Some)
        .map_err(|source| StageError::Calibration {
            path: path.display().to_string(),
            source,
        })
}

impl ImageStages {
    /// Starts the stages (and the map thread, with a map); fails when the calibration cannot
    /// be rectified or a thread cannot start. `fatal` gets an error found later that must stop
    /// the daemon.
    pub fn start(
        params: watch::Receiver<Params>,
        descriptor: Descriptor,
        calibration: &StereoCalibration,
        events: EventSender,
        map: Option<MapSession>,
        fatal: watch::Sender<Option<String>>,
        recorder: crate::record::Recorder,
    ) -> Result<ImageStages, StageError> {
        let p = params.borrow().clone();
        crate::geometry::single_threaded_opencv().map_err(StageError::OpenCv)?;
        let frontend = StereoFrontend::new(calibration, &p.geometry).map_err(|source| {
            StageError::Geometry {
                path: p.camera.calibration.clone(),
                source,
            }
        })?;
        let solver = GraphSolver::spawn(p.pose_graph.clone())?;
        let corrections = solver.corrections();
        let queue = Arc::new(StageQueue::new(p.camera.queue_keyframes as usize));
        let completions = Arc::new(Mutex::new(VecDeque::new()));
        let verified = Arc::new(Mutex::new(VerifyProgress::default()));
        let map_worlds = map.as_ref().map_or(0, MapSession::first_world);
        // With a fleet, the worlds after the map's are kept for peers' frames and this
        // flight's own worlds come after them.
        let (fleet, peers) = if p.fleet.enabled {
            let frames = (map_worlds, p.fleet.max_peer_frames);
            let (link, ends) = FleetLink::open(&p.fleet, frames)?;
            (Some(Arc::new(link)), Some(ends))
        } else {
            (None, None)
        };
        let fleet_anchors = fleet.as_ref().map(|l| FleetAnchors {
            vehicle: l.vehicle(),
            frames: p.fleet.max_peer_frames,
            peers_last: p.fleet.output_frame == FleetOutputFrame::Own,
        });
        let first_world = map_worlds + fleet_anchors.map_or(0, |f| f.frames);
        let (peer_descriptors, peer_poses) = match peers {
            // A vehicle takes peers' keyframes; the loops they verified are the station's.
            Some(PeerEnds {
                describe, verify, ..
            }) => (Some(describe), Some(verify)),
            None => (None, None),
        };
        let (map_thread, map_ends) = match map {
            Some(session) => {
                let (t, ends) = map::start(session, events.clone(), fatal)?;
                (Some(t), Some(ends))
            }
            None => (None, None),
        };
        let (map_handle, map_records) = match map_thread {
            Some(MapThread { handle, records }) => (Some(handle), records),
            None => (None, None),
        };
        let (prior_descriptors, prior_features) = match map_ends {
            Some(e) => (e.describe, e.verify),
            None => (None, None),
        };
        // The map file and the fleet's keyframe records carry the descriptor.
        let keep_descriptors = map_records.is_some() || fleet.is_some();
        let cpu = super::metrics::StageCpu::default();
        // Two keyframes in hand between the stages: enough to overlap them, little memory.
        let (to_verify, verify_rx) = sync_channel::<Verified>(2);
        let describe = {
            let queue = queue.clone();
            let params = params.clone();
            let worlds = corrections.clone();
            let verified = verified.clone();
            let cpu = cpu.clone();
            std::thread::Builder::new()
                .name("describe".to_string())
                .spawn(move || {
                    let ends = DescribeEnds {
                        prior: prior_descriptors,
                        peers: peer_descriptors,
                        keep_descriptors,
                        verified,
                        cpu,
                    };
                    describe_loop(
                        &queue, params, worlds, descriptor, frontend, to_verify, ends,
                    )
                })
                .map_err(|source| StageError::Thread {
                    stage: "describe",
                    source,
                })?
        };
        let verify = {
            let completions = completions.clone();
            let cpu = cpu.clone();
            let fleet = fleet.clone();
            std::thread::Builder::new()
                .name("verify".to_string())
                .spawn(move || {
                    let ends = super::verify::VerifyEnds {
                        events,
                        prior: prior_features,
                        map: map_records,
                        map_worlds,
                        first_world,
                        fleet: fleet.map(|link| super::verify::FleetEnds {
                            link,
                            peers: peer_poses,
                            anchors: fleet_anchors,
                        }),
                        recorder,
                        cpu,
                    };
                    verify_loop(verify_rx, params, solver, ends, &completions, &verified)
                })
                .map_err(|source| StageError::Thread {
                    stage: "verify",
                    source,
                })?
        };
        Ok(ImageStages {
            queue,
            completions,
            corrections,
            describe,
            verify,
            map: map_handle,
            first_world,
            cpu,
            fleet,
        })
    }

    /// This run's first world: the worlds before it are a loaded map's.
    pub fn first_world(&self) -> u32 {
        self.first_world
    }

    /// Queues an item for the stages without waiting; returns the `seq` of a keyframe dropped
    /// to make room.
    pub fn push(&self, item: StageItem) -> Option<u64> {
        self.queue.push(item)
    }

    /// Keyframes waiting now.
    pub fn depth(&self) -> usize {
        self.queue.depth()
    }

    /// A receiver of the pose graph's newest corrections.
    pub fn corrections(&self) -> watch::Receiver<Arc<Corrections>> {
        self.corrections.clone()
    }

    /// Keyframes the graph has caught up with (`graph_inputs` inputs taken), oldest first.
    pub fn settled(&self, graph_inputs: u64) -> Vec<Completion> {
        settled(&self.completions, graph_inputs)
    }

    /// Lets the stages finish what is queued, stops them and collects their figures.
    pub fn finish(self) -> StageOutcome {
        self.queue.close();
        let d = self.describe.join().ok();
        let v = self.verify.join().ok();
        // The verify stage hung up on the map thread: it commits what is pending and ends.
        let map = self.map.map(|h| {
            h.join().unwrap_or_else(|_| {
                tracing::error!("the map thread panicked; its figures are lost");
                MapStats::default()
            })
        });
        let (dropped, max_depth) = self.queue.figures();
        let Some(v) = v else {
            tracing::error!("the verify stage panicked; its figures are lost");
            return StageOutcome {
                stats: StageStats::default(),
                trajectory: Vec::new(),
            };
        };
        let mut stats = v.stats;
        stats.map = map.map(|mut m| {
            m.relocalized_t_ns = v.relocalized_t_ns;
            m
        });
        let mut latency = v.latency;
        stats.keyframes_dropped = dropped;
        stats.queue_max_depth = max_depth;
        let mut bytes = v.feature_bytes;
        if let Some(d) = d {
            latency.merge(&d.latency);
            stats.keyframes_failed = d.failed;
            stats.keyframes_queued = d.queued + dropped;
            stats.keyframes_stored = d.stored;
            stats.candidates_skipped = d.candidates_skipped;
            stats.growth = d.growth;
            bytes += d.descriptor_bytes;
        } else {
            tracing::error!("the describe stage panicked; its figures are lost");
        }
        stats.stage_cpu_s = self.cpu.seconds();
        // The verify stage has let go of its handle: the session closes here.
        stats.fleet = self.fleet.map(|l| match Arc::try_unwrap(l) {
            Ok(link) => link.close(),
            Err(shared) => shared.counts(),
        });
        // The stores also hold the prior map's keyframes.
        let held = stats.keyframes_stored + stats.map.as_ref().map_or(0, |m| m.loaded_keyframes);
        if held > 0 {
            stats.bytes_per_keyframe = bytes as f64 / held as f64;
        }
        stats.latency = latency.summaries();
        StageOutcome {
            stats,
            trajectory: v.trajectory,
        }
    }
}
