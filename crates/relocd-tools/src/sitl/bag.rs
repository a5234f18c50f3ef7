//! A rosbag2 MCAP file as SITL input (`relocd sitl --bag FILE.mcap --params P`): a recorded
//! ROS 2 flight replayed through the production path. The bag's odometry and stereo images (the
//! topics of the `ros2` parameters) go through the bridge's own decisions ([`Bridge`]: sessions,
//! stereo pairs, interpolated poses, keyframes) and then over iceoryx2 into a real `relocd run`,
//! in lockstep like the deterministic replay, with a pymavlink stand-in as the flight
//! controller. Ground truth is optional (a TUM file of the FLU body).
//!
//! The bag is read in file order (rosbag2 writes in receive order). Messages of other topics
//! are counted and skipped. A message that does not decode is dropped and counted. A damaged
//! file (a truncated chunk, a bad record) ends the replay at the damage, with a warning naming
//! the file and the offset reached; what came before still counts.

use std::collections::BTreeMap;
use std::mem::MaybeUninit;
use std::path::Path;
use std::time::Instant;

use nalgebra::Vector3;
use serde::Serialize;

use super::error::{SitlError, io};
use super::harness::ReplayOptions;
use super::rig::{McapPass, Rig, mcap_pass};
use crate::dataset::GroundTruth;
use relocd_core::params::{Params, Ros2Params};
use relocd_core::ros2_msg::cdr::Encoding;
use relocd_core::ros2_msg::messages::{self, IMAGE_SCHEMA, ODOMETRY_SCHEMA};
use relocd_core::trajectory;
use relocd_flight::ros2::bridge::{Bridge, BridgeConfig, BridgeCounters, Output, Side};

type Slot = Vec<MaybeUninit<u8>>;

/// What a bag replay produced.
#[derive(Debug, Serialize)]
pub struct BagReport {
    pub bag: String,
    pub messages: u64,
    /// Messages per topic not read by the bridge.
    pub other_topics: BTreeMap<String, u64>,
    /// Set when the file ended in damage: what the reader said.
    pub damaged: Option<String>,
    pub bridge: BridgeCounters,
    pub worlds_created: u64,
    pub worlds_unmerged: u64,
    pub loops_accepted: u64,
    pub merges: Vec<String>,
    pub reset_steps: u64,
    /// Corrected keyframes of world 0's set against the ground truth, when given.
    pub keyframes_compared: usize,
    pub ate_corrected_m: Option<f64>,
    pub replay_s: f64,
}

fn bag_err(file: &Path, message: impl std::fmt::Display) -> SitlError {
    SitlError::Setup(format!("{}: {message}", file.display()))
}

/// Publishes the bridge's outputs and waits until the daemon has handled them.
fn send(rig: &mut Rig, out: Vec<Output<Slot>>) -> Result<(), SitlError> {
    for o in out {
        match o {
            Output::Vio(s) => rig.vio(s)?,
            // SAFETY: the slot was created initialised (zeros) and then overwritten by
            // `Image::write_mono8` with initialised bytes only.
            Output::Keyframe(header, slot) => {
                rig.keyframe(header, slot.len(), |i| unsafe { slot[i].assume_init() })?
            }
        }
    }
    rig.step("a bag message")
}

/// What one bag message gives the bridge; a message on another topic is counted by topic.
fn feed(
    bridge: &mut Bridge<Slot>,
    other_topics: &mut BTreeMap<String, u64>,
    r: &Ros2Params,
    m: &mcap::Message<'_>,
) -> Vec<Output<Slot>> {
    let max_pixels = u64::from(r.max_image_pixels);
    let topic = m.channel.topic.as_str();
    let schema = m.channel.schema.as_ref().map(|s| s.name.as_str());
    let cdr = m.channel.message_encoding == "cdr";
    let side = if topic == r.left_image_topic {
        Some(Side::Left)
    } else if topic == r.right_image_topic {
        Some(Side::Right)
    } else {
        None
    };
    if topic == r.odometry_topic {
        match Encoding::split_encapsulated(&m.data)
            .and_then(|(e, body)| messages::decode_odometry(body, e))
        {
            Ok(o) if cdr && schema == Some(ODOMETRY_SCHEMA) => bridge.on_odometry(&o),
            Ok(_) | Err(_) => {
                bridge.odometry_bad();
                Vec::new()
            }
        }
    } else if let Some(side) = side {
        let decoded = Encoding::split_encapsulated(&m.data)
            .and_then(|(e, body)| messages::decode_image(body, e, max_pixels));
        match decoded {
            Ok(im) if cdr && schema == Some(IMAGE_SCHEMA) => {
                let pixels = im.width as usize * im.height as usize;
                match bridge.slot_for(side, im.stamp_ns, im.width, im.height, || {
                    Ok::<_, std::convert::Infallible>(vec![MaybeUninit::new(0u8); 2 * pixels])
                }) {
                    Ok(Ok(slot)) => {
                        let half = match side {
                            Side::Left => 0..pixels,
                            Side::Right => pixels..2 * pixels,
                        };
                        im.write_mono8(&mut slot[half]);
                        bridge.image_written(side, im.stamp_ns)
                    }
                    _ => Vec::new(),
                }
            }
            Ok(_) | Err(_) => {
                bridge.image_bad();
                Vec::new()
            }
        }
    } else {
        *other_topics.entry(topic.to_string()).or_insert(0u64) += 1;
        Vec::new()
    }
}

/// Replays `bag` with the parameters of `params_file` (its `ros2` topics and extrinsic, its
/// calibration); `options.out` gets the daemon's log, the `.tlog` and the keyframe trajectory.
pub fn run_bag(
    bag: &Path,
    params_file: &Path,
    ground_truth: Option<&Path>,
    options: &ReplayOptions,
    print: &mut dyn FnMut(&str),
) -> Result<BagReport, SitlError> {
    let out = &options.out;
    std::fs::create_dir_all(out).map_err(io("creating", out))?;
    let params = Params::load(params_file).map_err(|e| SitlError::Params(e.to_string()))?;
    let truth = ground_truth
        .map(|f| trajectory::read_tum(f).map(|poses| GroundTruth { poses }))
        .transpose()?;
    let file = std::fs::File::open(bag).map_err(io("opening", bag))?;
    // SAFETY: the map is read only; a bag changed underneath by another process could give
    // torn bytes, which the MCAP reader and the CDR decoders treat as any damaged input.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io("mapping", bag))?;
    let stream = mcap::MessageStream::new(&map)
        .map_err(|e| bag_err(bag, format!("not an MCAP file: {e}")))?;

    let rig = Rig::start(params.clone(), options, "bag")?;

    let r = &params.ros2;
    let bridge: Bridge<Slot> = Bridge::new(BridgeConfig::from_params(r));
    let started = Instant::now();
    // What the bag declares on the topics the bridge reads: schema name and message encoding.
    let declared: BTreeMap<String, std::collections::BTreeSet<String>> = BTreeMap::new();
    let mut state = (rig, bridge, BTreeMap::new(), declared);
    let McapPass { messages, damaged } = mcap_pass(
        bag,
        stream,
        &mut state,
        |(rig, bridge, other_topics, declared), m| {
            let topic = &m.channel.topic;
            if [&r.odometry_topic, &r.left_image_topic, &r.right_image_topic].contains(&topic) {
                let schema = m
                    .channel
                    .schema
                    .as_ref()
                    .map_or("(none)", |s| s.name.as_str());
                let entry = declared.entry(topic.clone()).or_default();
                if entry.len() < 8 {
                    entry.insert(format!("{schema} ({})", m.channel.message_encoding));
                }
            }
            send(rig, feed(bridge, other_topics, r, m))
        },
        |(_, bridge, _, _), messages| {
            let c = &bridge.counters;
            format!(
                "bag replay: {messages} messages, {} VIO samples and {} keyframes sent",
                c.vio_samples_published, c.keyframes_published
            )
        },
        print,
    )?;
    let (rig, bridge, other_topics, declared) = state;
    let replay_s = started.elapsed().as_secs_f64();
    let trajectory_csv = rig.trajectory_csv.clone();
    let summary = rig.stop(options)?;
    let c = bridge.counters;
    for (topic, n) in [
        (&r.odometry_topic, c.odometry_received),
        (&r.left_image_topic, c.images_received),
    ] {
        if n == 0 {
            let seen: Vec<&String> = other_topics.keys().collect();
            return Err(bag_err(
                bag,
                format!(
                    "no message on topic {topic} (ros2 parameters of {}); topics in the bag: {seen:?}",
                    params_file.display()
                ),
            ));
        }
    }

    // A bag whose every message on a topic was refused replayed nothing usable there.
    for (topic, received, bad, schema) in [
        (
            &r.odometry_topic,
            c.odometry_received,
            c.odometry_bad,
            ODOMETRY_SCHEMA,
        ),
        (
            &r.left_image_topic,
            c.images_received,
            c.images_bad,
            IMAGE_SCHEMA,
        ),
    ] {
        if bad == received {
            let found: Vec<&String> = declared.get(topic).into_iter().flatten().collect();
            return Err(bag_err(
                bag,
                format!(
                    "all {received} messages on topic {topic} were refused: expected schema \
                     {schema} with cdr encoding, found {found:?}"
                ),
            ));
        }
    }

    let rows = trajectory::read_keyframes_csv(&trajectory_csv)?;
    let (reference0, worlds_unmerged) = trajectory::first_set(&rows);
    let (mut est, mut gt): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = (Vec::new(), Vec::new());
    if let Some(truth) = &truth {
        for k in rows.iter().filter(|k| k.reference == reference0) {
            if let Some(t) = truth.at(k.t_ns) {
                est.push(k.ref_from_body.translation.vector);
                gt.push(t.translation.vector);
            }
        }
    }
    let ate_corrected_m = if est.len() >= 3 {
        Some(trajectory::ate_rmse_m(&est, &gt)?)
    } else {
        None
    };
    let stages = summary.stages.as_ref();
    Ok(BagReport {
        bag: bag.display().to_string(),
        messages,
        other_topics,
        damaged,
        bridge: c,
        worlds_created: summary.input.worlds_started,
        worlds_unmerged,
        loops_accepted: stages.map_or(0, |s| s.loops_accepted),
        merges: stages.map_or_else(Vec::new, |s| {
            s.merges
                .iter()
                .map(|m| format!("world {} {}", m.world, m.link))
                .collect()
        }),
        reset_steps: summary.input.reset_steps_vio + summary.input.reset_steps_correction,
        keyframes_compared: est.len(),
        ate_corrected_m,
        replay_s,
    })
}
