//! A flight recording (`relocd run --record`) replayed through a fresh daemon:
//! `relocd sitl --recording FILE.mcap --out DIR [--params P]`.
//!
//! Every VIO sample and keyframe the live daemon received goes, unchanged and in the order it
//! arrived, into a real `relocd run`, in lockstep. The parameters are the recording's own (or
//! `--params`, to try a change against a field failure); the stereo calibration comes from the
//! recording's attachments. The replayed daemon records too (`DIR/replay.mcap`), and its loop
//! verdicts and world merges are compared with the live run's: a flight that went wrong in the
//! field becomes a test case that reproduces here.
//!
//! The live daemon handled keyframes as fast as they came; this replay waits for each one. The
//! two agree when the live daemon dropped none (`keyframes_dropped_live` says), and when the
//! live run had no prior map (a replay never loads or writes a map).

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use serde::Serialize;

use super::error::{SitlError, io};
use super::harness::ReplayOptions;
use super::rig::{McapPass, Rig, mcap_pass};
use relocd_core::ipc::KeyframeHeader;
use relocd_core::params::Params;
use relocd_core::recorded::{self, KeyframeInfo, MergeRecord, Verdict};
use relocd_core::ros2_msg::cdr::CdrError;
use relocd_flight::daemon::RunSummary;
use relocd_flight::record::{
    self, CALIBRATION_ATTACHMENT, METADATA_START, METADATA_SUMMARY, Topic,
};

/// The largest keyframe payload a replay publishes (both images): a recording is untrusted
/// input, and this bounds what one header can make it allocate.
const MAX_PAYLOAD_BYTES: u64 = 64 << 20;

/// The decisions of one run, as its recording holds them.
#[derive(Debug, Default, Serialize)]
pub struct Decisions {
    pub candidates: u64,
    /// Accepted loops: (query keyframe, matched keyframe).
    pub loops_accepted: Vec<(u64, u64)>,
    pub loops_rejected: BTreeMap<String, u64>,
    pub merges: Vec<MergeRecord>,
}

impl Decisions {
    fn add_verdict(&mut self, v: Verdict) {
        self.candidates += 1;
        if v.accepted {
            self.loops_accepted
                .push((v.record.query_id, v.record.matched_id));
        } else {
            *self.loops_rejected.entry(v.reason).or_default() += 1;
        }
    }
}

/// What a recording replay produced.
#[derive(Debug, Serialize)]
pub struct RecordingReport {
    pub recording: String,
    pub messages: u64,
    /// Set when the file ended in damage (a daemon killed mid-flight): what the reader said.
    pub damaged: Option<String>,
    /// `the recording`, or the `--params` file used instead.
    pub params_from: String,
    pub model_identity_live: String,
    pub model_identity_replay: String,
    pub vio_samples: u64,
    pub keyframes: u64,
    /// Accepted keyframes whose images the recording lacks (sent black; their loops cannot
    /// come back).
    pub keyframes_without_images: u64,
    /// Messages that did not decode, or keyframes whose images did not fit their header.
    pub bad_messages: u64,
    /// Keyframes the live daemon's queue dropped (from its summary, when it stopped cleanly).
    pub keyframes_dropped_live: Option<u64>,
    pub live: Decisions,
    pub replay: Decisions,
    pub same_loops: bool,
    pub same_merges: bool,
    /// The first decision that differs, in words.
    pub first_difference: Option<String>,
    pub replay_recording: String,
    pub replay_s: f64,
    pub replay_summary: RunSummary,
}

fn rec_err(file: &Path, message: impl std::fmt::Display) -> SitlError {
    SitlError::Setup(format!("{}: {message}", file.display()))
}

/// What a recording holds outside its messages.
struct Header {
    params_yaml: Option<String>,
    model_identity: String,
    calibration_files: Vec<(String, Vec<u8>)>,
    live_summary: Option<RunSummary>,
}

/// Reads the metadata and attachments, up to any damage.
fn read_header(file: &Path, map: &[u8]) -> Result<Header, SitlError> {
    let reader = mcap::read::LinearReader::new(map)
        .map_err(|e| rec_err(file, format!("not an MCAP file: {e}")))?;
    let mut h = Header {
        params_yaml: None,
        model_identity: String::new(),
        calibration_files: Vec::new(),
        live_summary: None,
    };
    for (i, record) in reader.enumerate() {
        let record = match record {
            Ok(r) => r,
            Err(e) if i == 0 => return Err(rec_err(file, format!("not an MCAP file: {e}"))),
            Err(_) => break,
        };
        match record {
            mcap::records::Record::Metadata(m) if m.name == METADATA_START => {
                h.params_yaml = m.metadata.get("params").cloned();
                h.model_identity = m
                    .metadata
                    .get("model_identity")
                    .cloned()
                    .unwrap_or_default();
            }
            mcap::records::Record::Metadata(m) if m.name == METADATA_SUMMARY => {
                h.live_summary = m
                    .metadata
                    .get("run")
                    .and_then(|j| serde_json::from_str(j).ok());
            }
            mcap::records::Record::Attachment { header, data, .. } => {
                if let Some(name) = header.name.strip_prefix(CALIBRATION_ATTACHMENT) {
                    let safe = !name.is_empty()
                        && name.len() <= 128
                        && Path::new(name)
                            .components()
                            .all(|c| matches!(c, std::path::Component::Normal(_)));
                    if !safe {
                        return Err(rec_err(
                            file,
                            format!("calibration attachment {name:?} is not a plain relative path"),
                        ));
                    }
                    h.calibration_files
                        .push((name.to_string(), data.into_owned()));
                }
            }
            _ => {}
        }
    }
    Ok(h)
}

/// The loop verdicts and merges of a recording (up to any damage).
pub fn read_decisions(file: &Path) -> Result<Decisions, SitlError> {
    let f = std::fs::File::open(file).map_err(io("opening", file))?;
    // SAFETY: read only; a file changed underneath gives torn bytes, which the MCAP reader and
    // the CDR decoders treat as damaged input.
    let map = unsafe { memmap2::Mmap::map(&f) }.map_err(io("mapping", file))?;
    let stream = mcap::MessageStream::new(&map)
        .map_err(|e| rec_err(file, format!("not an MCAP file: {e}")))?;
    let mut d = Decisions::default();
    for m in stream {
        let Ok(m) = m else {
            break;
        };
        match Topic::from_name(&m.channel.topic) {
            Some(Topic::LoopVerdicts) => {
                if let Ok(v) = recorded::decode_loop_verdict(&m.data) {
                    d.add_verdict(v);
                }
            }
            Some(Topic::Merges) => {
                if let Ok(w) = recorded::decode_world_merge(&m.data) {
                    d.merges.push(w);
                }
            }
            _ => {}
        }
    }
    Ok(d)
}

/// A keyframe header waiting for its images.
struct Pending {
    header: KeyframeHeader,
    info: KeyframeInfo,
    sequence: u32,
    left: Option<Vec<u8>>,
}

/// Replays `recording`; `params` replaces the recorded parameters when given.
pub fn run_recording(
    recording: &Path,
    params_override: Option<&Path>,
    options: &ReplayOptions,
    print: &mut dyn FnMut(&str),
) -> Result<RecordingReport, SitlError> {
    let out = &options.out;
    std::fs::create_dir_all(out).map_err(io("creating", out))?;
    let f = std::fs::File::open(recording).map_err(io("opening", recording))?;
    // SAFETY: as in `read_decisions`.
    let map = unsafe { memmap2::Mmap::map(&f) }.map_err(io("mapping", recording))?;
    let header = read_header(recording, &map)?;
    let Some(yaml) = &header.params_yaml else {
        return Err(rec_err(
            recording,
            "no relocd metadata (not a relocd flight recording, or damaged at its start)",
        ));
    };
    let recorded = Params::from_yaml_str(
        yaml,
        &format!("{} (recorded parameters)", recording.display()),
    )
    .map_err(|e| SitlError::Params(e.to_string()))?;
    record::replayable(&recorded.record).map_err(|e| rec_err(recording, e))?;
    let (mut params, params_from) = match params_override {
        Some(p) => (
            Params::load(p).map_err(|e| SitlError::Params(e.to_string()))?,
            p.display().to_string(),
        ),
        None => (recorded.clone(), "the recording".to_string()),
    };
    // The calibration as recorded, laid out again under the output folder.
    if !recorded.camera.calibration.is_empty() {
        if header.calibration_files.is_empty() {
            return Err(rec_err(
                recording,
                "camera.calibration was set but the recording has no calibration attachment",
            ));
        }
        let dir = std::path::absolute(out.join("calibration")).map_err(io("resolving", out))?;
        for (name, data) in &header.calibration_files {
            let path = dir.join(name);
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(io("creating", parent))?;
            }
            std::fs::write(&path, data).map_err(io("writing", &path))?;
        }
        let single = header.calibration_files.len() == 1;
        params.camera.calibration = if single {
            dir.join(&header.calibration_files[0].0)
        } else {
            dir
        }
        .display()
        .to_string();
    }
    if !params.map.path.trim().is_empty() {
        tracing::warn!(map = %params.map.path, "the live run used a map; the replay runs without one, so loops into it cannot come back");
        params.map.path.clear();
    }
    let replay_mcap = std::path::absolute(out.join("replay.mcap")).map_err(io("resolving", out))?;
    params.record.path = replay_mcap.display().to_string();

    let stream = mcap::MessageStream::new(&map)
        .map_err(|e| rec_err(recording, format!("not an MCAP file: {e}")))?;
    let mut r = Replayer {
        rig: Rig::start(params, options, "recording")?,
        live: Decisions::default(),
        pending: None,
        vio_samples: 0,
        keyframes: 0,
        without_images: 0,
        bad: 0,
        layouts_checked: Default::default(),
    };
    let started = Instant::now();
    let McapPass { messages, damaged } = mcap_pass(
        recording,
        stream,
        &mut r,
        |r, m| match r.message(m) {
            Ok(()) => Ok(()),
            Err(MessageError::Decode(e)) => {
                tracing::debug!(topic = %m.channel.topic, error = %e, "recorded message dropped");
                r.bad += 1;
                Ok(())
            }
            Err(MessageError::Rig(e)) => Err(e),
        },
        |r, messages| {
            format!(
                "recording replay: {messages} messages, {} VIO samples and {} keyframes sent",
                r.vio_samples, r.keyframes
            )
        },
        print,
    )?;
    if let Some(p) = r.pending.take() {
        r.bad += 1;
        send_black(&mut r.rig, p.header, p.info.payload_bytes)?;
    }
    let Replayer {
        rig,
        live,
        vio_samples,
        keyframes,
        without_images,
        bad,
        ..
    } = r;
    let replay_s = started.elapsed().as_secs_f64();
    let replay_summary = rig.stop(options)?;
    let replay = read_decisions(&replay_mcap)?;
    let replay_header = {
        let f = std::fs::File::open(&replay_mcap).map_err(io("opening", &replay_mcap))?;
        // SAFETY: as in `read_decisions`; the file is this replay's own, now closed.
        let map = unsafe { memmap2::Mmap::map(&f) }.map_err(io("mapping", &replay_mcap))?;
        read_header(&replay_mcap, &map)?
    };
    let first_difference = first_difference(&live, &replay);
    Ok(RecordingReport {
        recording: recording.display().to_string(),
        messages,
        damaged,
        params_from,
        model_identity_live: header.model_identity,
        model_identity_replay: replay_header.model_identity,
        vio_samples,
        keyframes,
        keyframes_without_images: without_images,
        bad_messages: bad,
        keyframes_dropped_live: header
            .live_summary
            .and_then(|s| s.stages.map(|st| st.keyframes_dropped)),
        same_loops: live.loops_accepted == replay.loops_accepted,
        same_merges: live.merges == replay.merges,
        first_difference,
        live,
        replay,
        replay_recording: replay_mcap.display().to_string(),
        replay_s,
        replay_summary,
    })
}

/// Why one recorded message was not replayed: it did not decode (dropped and counted), or the
/// rig failed (the replay stops).
enum MessageError {
    Decode(CdrError),
    Rig(SitlError),
}

impl From<CdrError> for MessageError {
    fn from(e: CdrError) -> Self {
        MessageError::Decode(e)
    }
}

impl From<SitlError> for MessageError {
    fn from(e: SitlError) -> Self {
        MessageError::Rig(e)
    }
}

/// The replay between messages.
struct Replayer {
    rig: Rig,
    live: Decisions,
    pending: Option<Pending>,
    vio_samples: u64,
    keyframes: u64,
    without_images: u64,
    bad: u64,
    /// Channels whose schema text was checked against the layout read here.
    layouts_checked: std::collections::HashSet<u16>,
}

impl Replayer {
    fn message(&mut self, m: &mcap::Message<'_>) -> Result<(), MessageError> {
        let Some(topic) = Topic::from_name(&m.channel.topic) else {
            return Ok(());
        };
        if m.channel.schema.as_ref().map(|s| s.name.as_str()) != Some(topic.schema().name) {
            return Err(CdrError::Invalid {
                field: "schema",
                message: format!("{} does not carry {}", topic.name(), topic.schema().name),
            }
            .into());
        }
        if self.layouts_checked.insert(m.channel.id)
            && let Some(schema) = &m.channel.schema
        {
            let text = String::from_utf8_lossy(&schema.data);
            if !topic.schema().layout_matches(&text) {
                return Err(MessageError::Rig(SitlError::Setup(format!(
                    "topic {}: the recording's schema {} does not declare the layout this relocd \
                     reads (altered, or written by an incompatible version); expected:\n{}",
                    topic.name(),
                    schema.name,
                    topic.schema().text()
                ))));
            }
        }
        let data = &m.data;
        match topic {
            Topic::VioIn => {
                let s = recorded::decode_vio_sample(data)?;
                self.vio_samples += 1;
                self.rig.vio(s)?;
                self.rig.step("a recorded VIO sample")?;
            }
            Topic::KeyframeIn => {
                if let Some(p) = self.pending.take() {
                    // Its images never came (the file is damaged there): sent black.
                    self.bad += 1;
                    send_black(&mut self.rig, p.header, p.info.payload_bytes)?;
                }
                let (header, info) = recorded::decode_keyframe_in(data)?;
                self.keyframes += 1;
                if info.images_follow {
                    self.pending = Some(Pending {
                        header,
                        info,
                        sequence: m.sequence,
                        left: None,
                    });
                } else {
                    if info.accepted {
                        self.without_images += 1;
                    }
                    send_black(&mut self.rig, header, info.payload_bytes)?;
                }
            }
            Topic::ImageLeft => {
                if let Some(p) = self.pending.as_mut().filter(|p| p.sequence == m.sequence) {
                    p.left = Some(recorded::decode_raw_image(data)?.3.to_vec());
                }
            }
            Topic::ImageRight => {
                if let Some(p) = self.pending.take_if(|p| p.sequence == m.sequence) {
                    let right = recorded::decode_raw_image(data)?.3;
                    let left = p.left.unwrap_or_default();
                    let len = left.len() + right.len();
                    if len as u64 != p.info.payload_bytes {
                        self.bad += 1;
                        return Ok(send_black(&mut self.rig, p.header, p.info.payload_bytes)?);
                    }
                    let split = left.len();
                    self.rig.keyframe(p.header, len, |i| {
                        if i < split { left[i] } else { right[i - split] }
                    })?;
                    self.rig.step("a recorded keyframe")?;
                }
            }
            Topic::LoopVerdicts => self.live.add_verdict(recorded::decode_loop_verdict(data)?),
            Topic::Merges => self.live.merges.push(recorded::decode_world_merge(data)?),
            _ => {}
        }
        Ok(())
    }
}

/// A keyframe without its images: the header as received, with black pixels of the recorded
/// payload length, so that the daemon numbers and validates it as the live one did.
fn send_black(rig: &mut Rig, h: KeyframeHeader, payload_bytes: u64) -> Result<(), SitlError> {
    if payload_bytes > MAX_PAYLOAD_BYTES {
        return Err(SitlError::Setup(format!(
            "a recorded keyframe claims {payload_bytes} payload bytes (at most {MAX_PAYLOAD_BYTES})"
        )));
    }
    rig.keyframe(h, payload_bytes as usize, |_| 0)?;
    rig.step("a recorded keyframe")
}

/// The first loop or merge on which two runs disagree.
fn first_difference(live: &Decisions, replay: &Decisions) -> Option<String> {
    let n = live.loops_accepted.len().max(replay.loops_accepted.len());
    for i in 0..n {
        let (a, b) = (live.loops_accepted.get(i), replay.loops_accepted.get(i));
        if a != b {
            return Some(format!(
                "accepted loop {}: live {a:?}, replay {b:?} (query, matched keyframe)",
                i + 1
            ));
        }
    }
    let n = live.merges.len().max(replay.merges.len());
    for i in 0..n {
        let (a, b) = (live.merges.get(i), replay.merges.get(i));
        if a != b {
            let show = |m: Option<&MergeRecord>| {
                m.map_or("none".to_string(), |m| {
                    format!("world {} joined {} ({})", m.world, m.reference, m.link)
                })
            };
            return Some(format!(
                "merge {}: live {}, replay {}",
                i + 1,
                show(a),
                show(b)
            ));
        }
    }
    None
}
