//! Flight recording (`relocd run --record FILE.mcap`, the `record` parameters): what the daemon
//! received and decided, as an MCAP file that Foxglove opens with no plugin and that
//! `relocd sitl --recording` replays through a fresh daemon.
//!
//! The stages hand items to a [`Recorder`], which never waits: an item that finds the queue
//! full (by count or by `record.queue_mb` of bytes) is dropped and counted per topic, so a slow
//! disk costs the recording, never the VIO path. Encoding and compression happen on the
//! recorder's own thread. The file is chunked: a daemon killed mid-flight leaves every chunk
//! written before the kill readable, and `relocd sitl --recording` replays up to the damage.
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/relocd/vio_in` | `relocd_msgs/msg/VioSample` | each VIO sample as received |
//! | `/relocd/keyframe_in` | `relocd_msgs/msg/KeyframeIn` | each keyframe header as received |
//! | `/relocd/keyframe/left`, `/right` | `foxglove_msgs/msg/RawImage` | its images (`record.image_*`) |
//! | `/relocd/pose` | `foxglove_msgs/msg/PoseInFrame` | the corrected pose handed to the link |
//! | `/relocd/loop_verdicts` | `relocd_msgs/msg/LoopVerdict` | every geometric check |
//! | `/relocd/loop_edges` | `foxglove_msgs/msg/SceneUpdate` | accepted loops as lines |
//! | `/relocd/merges` | `relocd_msgs/msg/WorldMerge` | world merges |
//! | `/relocd/world_transforms` | `foxglove_msgs/msg/FrameTransforms` | `world_R` ← `world_N` after each graph update |
//! | `/relocd/log` | `foxglove_msgs/msg/Log` | the pilot's events (`STATUSTEXT`) |
//! | `/relocd/mavlink_out` | `relocd_msgs/msg/MavlinkFrame` | every MAVLink frame sent |
//!
//! The file's `relocd` metadata holds the parameters in effect at start-up and the descriptor
//! model's identity; the stereo calibration's files are attachments; `relocd.summary` (written
//! at a clean stop) holds the run's summary and the recorder's own counters.

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};

use crate::pose_graph::Corrections;
use relocd_core::ipc::{KeyframeHeader, VioSample};
use relocd_core::params::{Params, RecordCompression, RecordParams};
use relocd_core::recorded::{KeyframeInfo, MergeRecord, Schema, Verdict};

/// The topics of a recording, in the order their channels are declared.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Topic {
    VioIn,
    KeyframeIn,
    ImageLeft,
    ImageRight,
    Pose,
    LoopVerdicts,
    LoopEdges,
    Merges,
    WorldTransforms,
    Log,
    MavlinkOut,
}

impl Topic {
    pub const ALL: [Topic; 11] = [
        Topic::VioIn,
        Topic::KeyframeIn,
        Topic::ImageLeft,
        Topic::ImageRight,
        Topic::Pose,
        Topic::LoopVerdicts,
        Topic::LoopEdges,
        Topic::Merges,
        Topic::WorldTransforms,
        Topic::Log,
        Topic::MavlinkOut,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Topic::VioIn => "/relocd/vio_in",
            Topic::KeyframeIn => "/relocd/keyframe_in",
            Topic::ImageLeft => "/relocd/keyframe/left",
            Topic::ImageRight => "/relocd/keyframe/right",
            Topic::Pose => "/relocd/pose",
            Topic::LoopVerdicts => "/relocd/loop_verdicts",
            Topic::LoopEdges => "/relocd/loop_edges",
            Topic::Merges => "/relocd/merges",
            Topic::WorldTransforms => "/relocd/world_transforms",
            Topic::Log => "/relocd/log",
            Topic::MavlinkOut => "/relocd/mavlink_out",
        }
    }

    pub fn schema(self) -> &'static Schema {
        match self {
            Topic::VioIn => &relocd_core::recorded::VIO_SAMPLE,
            Topic::KeyframeIn => &relocd_core::recorded::KEYFRAME_IN,
            Topic::ImageLeft | Topic::ImageRight => &relocd_core::recorded::RAW_IMAGE,
            Topic::Pose => &relocd_core::recorded::POSE_IN_FRAME,
            Topic::LoopVerdicts => &relocd_core::recorded::LOOP_VERDICT,
            Topic::LoopEdges => &relocd_core::recorded::SCENE_UPDATE,
            Topic::Merges => &relocd_core::recorded::WORLD_MERGE,
            Topic::WorldTransforms => &relocd_core::recorded::FRAME_TRANSFORMS,
            Topic::Log => &relocd_core::recorded::LOG,
            Topic::MavlinkOut => &relocd_core::recorded::MAVLINK_FRAME,
        }
    }

    pub fn from_name(name: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|t| t.name() == name)
    }
}

/// Names of the MCAP metadata records.
pub const METADATA_START: &str = "relocd";
pub const METADATA_SUMMARY: &str = "relocd.summary";
/// Attachment names of the calibration's files start with this, then their path relative to
/// the calibration (the file's own name, or `cam0/sensor.yaml` in an EuRoC folder).
pub const CALIBRATION_ATTACHMENT: &str = "calibration/";

/// Something the daemon received or decided.
#[derive(Debug)]
pub enum Item {
    VioIn(VioSample),
    KeyframeIn {
        header: KeyframeHeader,
        info: KeyframeInfo,
        /// Both images as received (rows of `stride_bytes`), when recorded.
        payload: Option<Vec<u8>>,
    },
    Pose {
        t_ns: i64,
        reference_world: u32,
        position_m: [f64; 3],
        orientation_xyzw: [f64; 4],
    },
    Verdict {
        verdict: Verdict,
        /// Accepted loops: both keyframes in the matched keyframe's world (ENU, m).
        edge: Option<([f64; 3], [f64; 3])>,
    },
    Merge(MergeRecord),
    Corrections {
        t_ns: i64,
        corrections: Arc<Corrections>,
    },
    Log {
        /// Foxglove's levels: 1 debug .. 5 fatal.
        level: u8,
        text: String,
    },
    Mavlink(Vec<u8>),
}

impl Item {
    /// The topic an item goes to first (a keyframe's images follow on their own topics).
    fn topic(&self) -> Topic {
        match self {
            Item::VioIn(_) => Topic::VioIn,
            Item::KeyframeIn { .. } => Topic::KeyframeIn,
            Item::Pose { .. } => Topic::Pose,
            Item::Verdict { .. } => Topic::LoopVerdicts,
            Item::Merge(_) => Topic::Merges,
            Item::Corrections { .. } => Topic::WorldTransforms,
            Item::Log { .. } => Topic::Log,
            Item::Mavlink(_) => Topic::MavlinkOut,
        }
    }

    /// Bytes it holds, for the queue's budget.
    fn bytes(&self) -> usize {
        let heap = match self {
            Item::KeyframeIn { payload, .. } => payload.as_ref().map_or(0, Vec::len),
            Item::Log { text, .. } => text.len(),
            Item::Mavlink(f) => f.len(),
            Item::Corrections { corrections, .. } => corrections.worlds.len() * 72,
            _ => 0,
        };
        size_of::<Item>() + heap
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("record.path {path}: {source}")]
    Create {
        path: String,
        source: std::io::Error,
    },
    #[error("record.path {path}: {message}")]
    Mcap { path: String, message: String },
    #[error("cannot start the recorder thread: {0}")]
    Thread(std::io::Error),
}

/// What the recorder did, in the run's summary.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct RecordStats {
    pub path: String,
    /// Messages written per topic.
    pub written: BTreeMap<String, u64>,
    /// Items dropped per topic because the queue was full (or the file had failed).
    pub dropped: BTreeMap<String, u64>,
    pub bytes_written: u64,
    /// Set when writing failed; everything after it was dropped.
    pub error: Option<String>,
}

/// Items that may wait for the recorder thread, whatever their size.
const QUEUE_ITEMS: usize = 16_384;

struct Shared {
    tx: SyncSender<Queued>,
    /// Bytes queued and not yet written.
    in_flight: AtomicUsize,
    budget: usize,
    dropped: [AtomicU64; Topic::ALL.len()],
    /// Keyframes offered so far, for `record.image_every`.
    keyframes: AtomicU64,
    image_every: u64,
}

struct Queued {
    log_time_ns: u64,
    bytes: usize,
    item: Item,
}

/// The stages' end of the recording; cheap to clone, and a no-op when recording is off.
#[derive(Clone, Default)]
pub struct Recorder(Option<Arc<Shared>>);

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "Recorder(on)"
        } else {
            "Recorder(off)"
        })
    }
}

fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Recorder {
    pub fn is_on(&self) -> bool {
        self.0.is_some()
    }

    /// Queues an item, or drops and counts it when the queue is full; never blocks.
    pub fn record(&self, item: Item) {
        let Some(s) = &self.0 else {
            return;
        };
        let topic = item.topic() as usize;
        let bytes = item.bytes();
        if !s.reserve(bytes) {
            s.dropped[topic].fetch_add(1, Ordering::Relaxed);
            return;
        }
        let q = Queued {
            log_time_ns: now_ns(),
            bytes,
            item,
        };
        if let Err(TrySendError::Full(q) | TrySendError::Disconnected(q)) = s.tx.try_send(q) {
            s.in_flight.fetch_sub(q.bytes, Ordering::Relaxed);
            s.dropped[topic].fetch_add(1, Ordering::Relaxed);
        }
    }

    /// A keyframe as received: its header always, its images when `record.image_every` picks
    /// it and the queue has room for them (else it goes without, counted on the image topic).
    /// `payload` is copied only then.
    pub fn keyframe(&self, header: &KeyframeHeader, payload: &[u8], accepted: bool) {
        let Some(s) = &self.0 else {
            return;
        };
        let n = s.keyframes.fetch_add(1, Ordering::Relaxed);
        let wanted = accepted && s.image_every > 0 && n.is_multiple_of(s.image_every);
        let images = if wanted && s.reserve(payload.len()) {
            // Released again by `record` below, which counts the whole item.
            s.in_flight.fetch_sub(payload.len(), Ordering::Relaxed);
            Some(payload.to_vec())
        } else {
            if wanted {
                s.dropped[Topic::ImageLeft as usize].fetch_add(1, Ordering::Relaxed);
            }
            None
        };
        let info = KeyframeInfo {
            payload_bytes: payload.len() as u64,
            accepted,
            images_follow: images.is_some(),
        };
        self.record(Item::KeyframeIn {
            header: *header,
            info,
            payload: images,
        });
    }
}

impl Shared {
    fn reserve(&self, bytes: usize) -> bool {
        let mut cur = self.in_flight.load(Ordering::Relaxed);
        loop {
            if cur + bytes > self.budget {
                return false;
            }
            match self.in_flight.compare_exchange_weak(
                cur,
                cur + bytes,
                Ordering::Relaxed,
                Ordering::Relaxed,
            ) {
                Ok(_) => return true,
                Err(now) => cur = now,
            }
        }
    }
}

/// The recorder's thread and file; [`RecordSession::finish`] closes the file.
pub struct RecordSession {
    recorder: Recorder,
    thread: std::thread::JoinHandle<RecordStats>,
    summary_tx: std::sync::mpsc::Sender<String>,
}

/// The recording's file name: `record.path` with `{start}` replaced by the start time (UNIX
/// seconds), relative paths in the state folder.
pub fn recording_path(path: &str, state_dir: &Path) -> PathBuf {
    let name = path.replace("{start}", &(now_ns() / 1_000_000_000).to_string());
    let p = PathBuf::from(name);
    if p.is_relative() {
        state_dir.join(p)
    } else {
        p
    }
}

/// What goes into the file's start: the parameters, the model's identity, the calibration.
#[derive(Debug)]
pub struct StartInfo<'a> {
    pub params: &'a Params,
    pub model_identity: String,
    /// The calibration's files: (name relative to the calibration, bytes).
    pub calibration_files: Vec<(String, Vec<u8>)>,
}

impl RecordSession {
    /// Creates the file and starts the thread. Fails, naming `record.path`, when the file
    /// cannot be created.
    pub fn start(file: &Path, start: StartInfo<'_>) -> Result<RecordSession, RecordError> {
        let r = &start.params.record;
        let path = file.display().to_string();
        let create = |source| RecordError::Create {
            path: path.clone(),
            source,
        };
        if let Some(dir) = file.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(create)?;
        }
        let f = std::fs::File::create(file).map_err(create)?;
        let mcap_err = |e: mcap::McapError| RecordError::Mcap {
            path: path.clone(),
            message: e.to_string(),
        };
        let compression = match r.compression {
            RecordCompression::None => None,
            RecordCompression::Lz4 => Some(mcap::Compression::Lz4),
            RecordCompression::Zstd => Some(mcap::Compression::Zstd),
        };
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("relocd ", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .create(BufWriter::with_capacity(1 << 20, f))
            .map_err(mcap_err)?;
        let mut channels = [0u16; Topic::ALL.len()];
        for t in Topic::ALL {
            let schema = t.schema();
            let sid = w
                .add_schema(schema.name, "ros2msg", schema.text().as_bytes())
                .map_err(mcap_err)?;
            channels[t as usize] = w
                .add_channel(sid, t.name(), "cdr", &BTreeMap::new())
                .map_err(mcap_err)?;
        }
        let meta = BTreeMap::from([
            ("version".to_string(), env!("CARGO_PKG_VERSION").to_string()),
            ("params".to_string(), start.params.to_documented_yaml()),
            ("model_identity".to_string(), start.model_identity.clone()),
            (
                "calibration".to_string(),
                start.params.camera.calibration.clone(),
            ),
        ]);
        w.write_metadata(&mcap::records::Metadata {
            name: METADATA_START.to_string(),
            metadata: meta,
        })
        .map_err(mcap_err)?;
        let t0 = now_ns();
        for (name, data) in &start.calibration_files {
            w.attach(&mcap::Attachment {
                log_time: t0,
                create_time: t0,
                name: format!("{CALIBRATION_ATTACHMENT}{name}"),
                media_type: "application/yaml".to_string(),
                data: std::borrow::Cow::Borrowed(data),
            })
            .map_err(mcap_err)?;
        }
        let (tx, rx) = sync_channel(QUEUE_ITEMS);
        let shared = Arc::new(Shared {
            tx,
            in_flight: AtomicUsize::new(0),
            budget: r.queue_mb as usize * (1 << 20),
            dropped: std::array::from_fn(|_| AtomicU64::new(0)),
            keyframes: AtomicU64::new(0),
            image_every: u64::from(r.image_every),
        });
        let (summary_tx, summary_rx) = std::sync::mpsc::channel();
        let writer = Writer {
            w: Some(w),
            channels,
            sequence: 0,
            downscale: r.image_downscale.max(1),
            transforms_nonempty: false,
            stats: RecordStats {
                path: path.clone(),
                ..RecordStats::default()
            },
            shared: shared.clone(),
        };
        let thread = std::thread::Builder::new()
            .name("recorder".to_string())
            .spawn(move || writer.run(rx, summary_rx))
            .map_err(RecordError::Thread)?;
        tracing::info!(file = %path, "recording the flight");
        Ok(RecordSession {
            recorder: Recorder(Some(shared)),
            thread,
            summary_tx,
        })
    }

    pub fn recorder(&self) -> Recorder {
        self.recorder.clone()
    }

    /// Writes what is queued, then `run_summary` (the run's summary as JSON) and the
    /// recorder's counters as metadata, and closes the file. Items recorded after this are
    /// dropped.
    pub fn finish(self, run_summary: String) -> RecordStats {
        let _ = self.summary_tx.send(run_summary);
        drop(self.recorder);
        self.thread.join().unwrap_or_else(|_| RecordStats {
            error: Some("the recorder thread panicked; the file may be incomplete".into()),
            ..RecordStats::default()
        })
    }
}

/// The recorder thread's state.
struct Writer<W: Write + Seek> {
    w: Option<mcap::Writer<W>>,
    channels: [u16; Topic::ALL.len()],
    /// Keyframes written, the sequence number that links a header to its images.
    sequence: u32,
    downscale: u32,
    /// The last `world_transforms` message written held at least one transform.
    transforms_nonempty: bool,
    stats: RecordStats,
    shared: Arc<Shared>,
}

impl<W: Write + Seek> Writer<W> {
    fn run(mut self, rx: Receiver<Queued>, summary: Receiver<String>) -> RecordStats {
        loop {
            match rx.recv_timeout(std::time::Duration::from_millis(50)) {
                Ok(q) => {
                    self.shared.in_flight.fetch_sub(q.bytes, Ordering::Relaxed);
                    self.write(q.log_time_ns, q.item);
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
            }
            if let Ok(run) = summary.try_recv() {
                // Finish asked: write what is still queued, then close.
                while let Ok(q) = rx.try_recv() {
                    self.shared.in_flight.fetch_sub(q.bytes, Ordering::Relaxed);
                    self.write(q.log_time_ns, q.item);
                }
                self.close(run);
                return self.stats;
            }
        }
        self.close(String::new());
        self.stats
    }

    fn close(&mut self, run_summary: String) {
        for t in Topic::ALL {
            let n = self.shared.dropped[t as usize].load(Ordering::Relaxed);
            if n > 0 {
                *self.stats.dropped.entry(t.name().to_string()).or_default() += n;
            }
        }
        if let Some(mut w) = self.w.take() {
            let summary = serde_json::to_string(&self.stats).unwrap_or_default();
            let res = w
                .write_metadata(&mcap::records::Metadata {
                    name: METADATA_SUMMARY.to_string(),
                    metadata: BTreeMap::from([
                        ("recorder".to_string(), summary),
                        ("run".to_string(), run_summary),
                    ]),
                })
                .and_then(|()| w.finish().map(|_| ()));
            if let Err(e) = res {
                self.fail(&e.to_string());
            }
            let mut inner = w.into_inner();
            if let Err(e) = inner.flush() {
                self.fail(&e.to_string());
            }
        }
        tracing::info!(
            file = %self.stats.path,
            bytes = self.stats.bytes_written,
            dropped = self.stats.dropped.values().sum::<u64>(),
            "recording closed"
        );
    }

    fn fail(&mut self, message: &str) {
        if self.stats.error.is_none() {
            tracing::error!(file = %self.stats.path, error = message, "recording failed; the rest of the flight is not recorded");
            self.stats.error = Some(message.to_string());
        }
    }

    fn put(&mut self, topic: Topic, log_time: u64, sequence: u32, data: &[u8]) {
        let Some(w) = &mut self.w else {
            *self
                .stats
                .dropped
                .entry(topic.name().to_string())
                .or_default() += 1;
            return;
        };
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[topic as usize],
            sequence,
            log_time,
            publish_time: log_time,
        };
        match w.write_to_known_channel(&header, data) {
            Ok(()) => {
                *self
                    .stats
                    .written
                    .entry(topic.name().to_string())
                    .or_default() += 1;
                self.stats.bytes_written += data.len() as u64;
            }
            Err(e) => {
                self.fail(&e.to_string());
                self.w = None;
            }
        }
    }

    fn write(&mut self, log_time: u64, item: Item) {
        match item {
            Item::VioIn(s) => self.put(
                Topic::VioIn,
                log_time,
                0,
                &relocd_core::recorded::vio_sample(&s),
            ),
            Item::KeyframeIn {
                header,
                info,
                payload,
            } => {
                self.sequence = self.sequence.wrapping_add(1);
                let seq = self.sequence;
                let full = self.downscale == 1;
                let info = KeyframeInfo {
                    images_follow: payload.is_some() && full,
                    ..info
                };
                self.put(
                    Topic::KeyframeIn,
                    log_time,
                    seq,
                    &relocd_core::recorded::keyframe_in(&header, info),
                );
                if let Some(p) = payload {
                    let t = header.timestamp_ns as i64;
                    let half = p.len() / 2;
                    let (left, right) = p.split_at(half);
                    for (topic, frame, image) in [
                        (Topic::ImageLeft, "camera_left", left),
                        (Topic::ImageRight, "camera_right", right),
                    ] {
                        let m = self.image(t, frame, &header, image);
                        self.put(topic, log_time, seq, &m);
                    }
                }
            }
            Item::Pose {
                t_ns,
                reference_world,
                position_m,
                orientation_xyzw,
            } => {
                let frame = world_frame(reference_world);
                let m = relocd_core::recorded::pose_in_frame(
                    t_ns,
                    &frame,
                    position_m,
                    orientation_xyzw,
                );
                self.put(Topic::Pose, log_time, 0, &m);
            }
            Item::Verdict { verdict, edge } => {
                self.put(
                    Topic::LoopVerdicts,
                    log_time,
                    0,
                    &relocd_core::recorded::loop_verdict(&verdict),
                );
                if let Some(points) = edge {
                    let v = &verdict.record;
                    let m = relocd_core::recorded::loop_edge(
                        v.query_t_ns,
                        &world_frame(v.matched_world),
                        &format!("loop/{}-{}", v.query_id, v.matched_id),
                        points,
                        &[
                            ("score", format!("{:.3}", v.score)),
                            ("pnp_inliers", v.pnp_inliers.to_string()),
                            ("turned_yaw_deg", v.turned_yaw_deg.to_string()),
                        ],
                    );
                    self.put(Topic::LoopEdges, log_time, 0, &m);
                }
            }
            Item::Merge(m) => self.put(
                Topic::Merges,
                log_time,
                0,
                &relocd_core::recorded::world_merge(&m),
            ),
            Item::Corrections { t_ns, corrections } => {
                let list: Vec<relocd_core::recorded::Transform> = corrections
                    .worlds
                    .iter()
                    .filter(|c| c.reference != c.world)
                    .map(|c| {
                        let t = c.ref_from_world.translation.vector;
                        let q = c.ref_from_world.rotation.coords;
                        (
                            world_frame(c.reference.0),
                            world_frame(c.world.0),
                            [t.x, t.y, t.z],
                            [q.x, q.y, q.z, q.w],
                        )
                    })
                    .collect();
                // Nothing to say while every world is its own reference; an empty message
                // only follows a non-empty one (a merge undone).
                if list.is_empty() && !self.transforms_nonempty {
                    return;
                }
                self.transforms_nonempty = !list.is_empty();
                let m = relocd_core::recorded::frame_transforms(t_ns, &list);
                self.put(Topic::WorldTransforms, log_time, 0, &m);
            }
            Item::Log { level, text } => {
                let m = relocd_core::recorded::log(log_time as i64, level, &text);
                self.put(Topic::Log, log_time, 0, &m);
            }
            Item::Mavlink(frame) => {
                let m = relocd_core::recorded::mavlink_frame(log_time as i64, &frame);
                self.put(Topic::MavlinkOut, log_time, 0, &m);
            }
        }
    }

    /// One image of a keyframe, reduced by `record.image_downscale` (box average).
    fn image(&self, t_ns: i64, frame: &str, h: &KeyframeHeader, image: &[u8]) -> Vec<u8> {
        let (w, ht, stride) = (h.width as usize, h.height as usize, h.stride_bytes as usize);
        let d = self.downscale as usize;
        if d == 1 || stride < w || image.len() < stride * ht {
            let rows = (image.len() / stride.max(1)) as u32;
            return relocd_core::recorded::raw_image(
                t_ns,
                frame,
                (h.width, rows, h.stride_bytes),
                |out| out.copy_from_slice(&image[..out.len()]),
            );
        }
        let (ow, oh) = (w / d, ht / d);
        relocd_core::recorded::raw_image(t_ns, frame, (ow as u32, oh as u32, ow as u32), |out| {
            for (y, row) in out.chunks_exact_mut(ow.max(1)).enumerate() {
                for (x, px) in row.iter_mut().enumerate() {
                    let mut sum = 0u32;
                    for dy in 0..d {
                        let line = &image[(y * d + dy) * stride..];
                        sum += line[x * d..x * d + d]
                            .iter()
                            .map(|&v| u32::from(v))
                            .sum::<u32>();
                    }
                    *px = (sum / (d * d) as u32) as u8;
                }
            }
        })
    }
}

/// The Foxglove frame of VIO world `n` (ENU).
pub fn world_frame(n: u32) -> String {
    format!("world_{n}")
}

/// Foxglove's log level for a MAVLink severity (0 emergency .. 7 debug).
pub fn log_level(mav_severity: u8) -> u8 {
    match mav_severity {
        0 | 1 => 5,
        2 | 3 => 4,
        4 => 3,
        5 | 6 => 2,
        _ => 1,
    }
}

/// The recording settings a replay needs to see every keyframe's images at full size.
pub fn replayable(r: &RecordParams) -> Result<(), String> {
    if r.image_every == 1 && r.image_downscale == 1 {
        Ok(())
    } else {
        Err(format!(
            "recorded with record.image_every {} and record.image_downscale {}: a replay needs every keyframe's images at full size (record.image_every 1, record.image_downscale 1)",
            r.image_every, r.image_downscale
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(width: u32, height: u32) -> KeyframeHeader {
        KeyframeHeader {
            timestamp_ns: 5,
            width,
            height,
            stride_bytes: width,
            tracked_features: 50,
            orientation_world_body_xyzw: [0.0, 0.0, 0.0, 1.0],
            ..KeyframeHeader::default()
        }
    }

    /// The messages of `file` per topic, decoded as keyframe headers where they are some.
    fn read_back(file: &Path) -> (BTreeMap<String, Vec<Vec<u8>>>, Vec<KeyframeInfo>) {
        let bytes = std::fs::read(file).unwrap();
        let mut by_topic: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
        let mut infos = Vec::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            if m.channel.topic == Topic::KeyframeIn.name() {
                infos.push(
                    relocd_core::recorded::decode_keyframe_in(&m.data)
                        .unwrap()
                        .1,
                );
            }
            by_topic
                .entry(m.channel.topic.clone())
                .or_default()
                .push(m.data.to_vec());
        }
        (by_topic, infos)
    }

    fn session(file: &Path, params: &Params) -> RecordSession {
        RecordSession::start(
            file,
            StartInfo {
                params,
                model_identity: "test-model".to_string(),
                calibration_files: vec![("cam0/sensor.yaml".to_string(), b"x: 1\n".to_vec())],
            },
        )
        .unwrap()
    }

    #[test]
    fn images_that_do_not_fit_the_queue_are_dropped_and_counted_and_the_header_kept() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("f.mcap");
        let mut p = Params::default();
        p.record.queue_mb = 1;
        let s = session(&file, &p);
        let r = s.recorder();
        // 2 MiB of images against a 1 MiB queue: they can never be queued.
        let (w, h) = (1024, 1024);
        r.keyframe(&header(w, h), &vec![7u8; 2 * (w * h) as usize], true);
        // A small one fits.
        r.keyframe(&header(4, 2), &[1u8; 16], true);
        r.record(Item::Log {
            level: 2,
            text: "hello".to_string(),
        });
        drop(r);
        let stats = s.finish("{}".to_string());
        assert_eq!(
            stats.dropped.get("/relocd/keyframe/left"),
            Some(&1),
            "{stats:?}"
        );
        assert_eq!(stats.written.get("/relocd/keyframe_in"), Some(&2));
        assert_eq!(stats.written.get("/relocd/keyframe/left"), Some(&1));
        assert_eq!(stats.written.get("/relocd/log"), Some(&1));
        assert_eq!(stats.error, None);
        let (by_topic, infos) = read_back(&file);
        assert_eq!(
            infos.iter().map(|i| i.images_follow).collect::<Vec<_>>(),
            [false, true]
        );
        assert_eq!(infos[0].payload_bytes, 2 * 1024 * 1024);
        let (_, _, _, left) =
            relocd_core::recorded::decode_raw_image(&by_topic["/relocd/keyframe/left"][0]).unwrap();
        assert_eq!(left, &[1u8; 8]);
    }

    #[test]
    fn downscaled_images_are_box_averaged_and_marked_as_not_for_replay() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("f.mcap");
        let mut p = Params::default();
        p.record.image_downscale = 2;
        let s = session(&file, &p);
        // Left 4x2: columns pairs average to 15 and 35; right all 100.
        let left = [10u8, 20, 30, 40, 10, 20, 30, 40];
        let mut payload = left.to_vec();
        payload.extend([100u8; 8]);
        s.recorder().keyframe(&header(4, 2), &payload, true);
        s.finish(String::new());
        let (by_topic, infos) = read_back(&file);
        assert!(!infos[0].images_follow, "a reduced image cannot replay");
        let (w, h, step, px) =
            relocd_core::recorded::decode_raw_image(&by_topic["/relocd/keyframe/left"][0]).unwrap();
        assert_eq!((w, h, step, px), (2, 1, 2, [15u8, 35].as_slice()));
        assert!(replayable(&p.record).is_err());
    }

    #[test]
    fn every_topic_is_declared_with_its_schema_and_the_start_metadata_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("f.mcap");
        let p = Params::default();
        session(&file, &p).finish("{\"run\":1}".to_string());
        let bytes = std::fs::read(&file).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        for t in Topic::ALL {
            let c = summary
                .channels
                .values()
                .find(|c| c.topic == t.name())
                .unwrap_or_else(|| panic!("{} declared", t.name()));
            let schema = c.schema.as_ref().unwrap();
            assert_eq!(schema.name, t.schema().name);
            assert_eq!(schema.encoding, "ros2msg");
            assert_eq!(c.message_encoding, "cdr");
        }
        let mut names = Vec::new();
        for r in mcap::read::LinearReader::new(&bytes).unwrap() {
            match r.unwrap() {
                mcap::records::Record::Metadata(m) => {
                    if m.name == METADATA_START {
                        let back = Params::from_yaml_str(&m.metadata["params"], "meta").unwrap();
                        assert_eq!(back, p);
                        assert_eq!(m.metadata["model_identity"], "test-model");
                    } else {
                        assert_eq!(m.metadata["run"], "{\"run\":1}");
                    }
                    names.push(m.name);
                }
                mcap::records::Record::Attachment { header, .. } => names.push(header.name),
                _ => {}
            }
        }
        assert_eq!(
            names,
            [
                METADATA_START,
                "calibration/cam0/sensor.yaml",
                METADATA_SUMMARY
            ]
        );
    }

    #[test]
    fn relative_recordings_go_to_the_state_folder_with_the_start_time() {
        let p = recording_path("flights/{start}.mcap", Path::new("/var/lib/relocd"));
        let name = p
            .strip_prefix("/var/lib/relocd/flights")
            .unwrap()
            .to_string_lossy();
        let secs: u64 = name.strip_suffix(".mcap").unwrap().parse().unwrap();
        assert!(secs > 1_700_000_000, "{name}");
        assert_eq!(
            recording_path("/tmp/f.mcap", Path::new("/x")),
            Path::new("/tmp/f.mcap")
        );
    }

    #[test]
    fn a_file_that_cannot_be_created_names_record_path() {
        let p = Params::default();
        let e = RecordSession::start(
            Path::new("/proc/relocd-test/flight.mcap"),
            StartInfo {
                params: &p,
                model_identity: String::new(),
                calibration_files: Vec::new(),
            },
        )
        .err()
        .unwrap();
        assert!(
            e.to_string()
                .starts_with("record.path /proc/relocd-test/flight.mcap"),
            "{e}"
        );
    }
}
