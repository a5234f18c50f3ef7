//! `relocd bench bridge`: what `relocd bridge ros2` adds to the pose path. A RustDDS writer in
//! this process publishes `nav_msgs/Odometry` on loopback (with stereo `sensor_msgs/Image`
//! pairs beside it, as a camera does); the real bridge loop runs on its own thread, and an
//! iceoryx2 subscriber takes the VIO samples it publishes. The latency of a sample is from the
//! DDS write to its arrival on iceoryx2; without the bridge a VIO publishing on iceoryx2
//! directly has none of it, so all of it is added.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Vector3};
use rustdds::no_key::SerializerAdapter;
use rustdds::policy::{History, Reliability};
use rustdds::{DomainParticipantBuilder, QosPolicyBuilder, RepresentationIdentifier, TopicKind};

use crate::ipc;
use crate::params::Params;
use crate::ros2::messages::{self, IMAGE_TYPE, ODOMETRY_TYPE};
use crate::util::stats::percentile;

#[derive(Debug, thiserror::Error)]
pub enum BridgeBenchError {
    #[error("bench set-up: {0}")]
    Setup(String),
    #[error(transparent)]
    Ipc(#[from] ipc::IpcError),
    #[error("the bridge failed: {0}")]
    Bridge(String),
}

fn setup<E: std::fmt::Debug>(what: &'static str) -> impl Fn(E) -> BridgeBenchError {
    move |e| BridgeBenchError::Setup(format!("{what}: {e:?}"))
}

#[derive(Debug, serde::Serialize)]
pub struct BridgeLatency {
    pub samples_sent: usize,
    pub samples_received: usize,
    pub rate_hz: f64,
    pub image_pairs_sent: usize,
    pub image_width: u32,
    pub image_height: u32,
    pub keyframes_received: usize,
    pub latency_ms_p50: f64,
    pub latency_ms_p99: f64,
    pub latency_ms_max: f64,
    /// The bridge's own share: from the DDS reader's receipt to the iceoryx2 send.
    pub bridge_ms_p50: f64,
    pub bridge_ms_p99: f64,
    pub bridge_ms_max: f64,
}

/// Already-serialized CDR bodies, written as they are.
struct RawCdr;

impl SerializerAdapter<Vec<u8>> for RawCdr {
    type Error = std::convert::Infallible;
    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }
    fn to_bytes(value: &Vec<u8>) -> Result<rustdds::bytes::Bytes, Self::Error> {
        Ok(rustdds::bytes::Bytes::copy_from_slice(value))
    }
}

/// Publishes `count` odometry samples at `rate_hz`, and a `width`×`height` stereo pair with
/// every `image_every`-th (0: none), through the bridge; measures each sample's latency.
pub fn run(
    count: usize,
    rate_hz: f64,
    image_every: usize,
    (width, height): (u32, u32),
) -> Result<BridgeLatency, BridgeBenchError> {
    let id = std::process::id();
    let mut p = Params::default();
    p.ipc.vio_service = format!("relocd/bench/bridge/{id}/vio");
    p.ipc.keyframe_service = format!("relocd/bench/bridge/{id}/kf");
    p.ros2.domain_id = 1 + (id + 50) % 200;
    p.ros2.odometry_topic = format!("/bench{id}/odom");
    p.ros2.left_image_topic = format!("/bench{id}/left");
    p.ros2.right_image_topic = format!("/bench{id}/right");
    // A keyframe for every pair, so the image path does its full work.
    p.ros2.keyframe_min_interval_s = 0.0;
    p.ros2.keyframe_interval_s = 0.01;

    let node = ipc::node()?;
    let vio_sub = ipc::vio_service(&node, &p.ipc.vio_service)?
        .subscriber_builder()
        .create()
        .map_err(ipc::port_err("VIO subscriber", &p.ipc.vio_service))?;
    let kf_sub = ipc::keyframe_service(&node, &p.ipc.keyframe_service)?
        .subscriber_builder()
        .create()
        .map_err(ipc::port_err(
            "keyframe subscriber",
            &p.ipc.keyframe_service,
        ))?;

    let stop = Arc::new(AtomicBool::new(false));
    let bridge = {
        let (p, stop) = (p.clone(), stop.clone());
        std::thread::Builder::new()
            .name("bridge".into())
            .spawn(move || crate::ros2::dds::run(&p, &stop).map_err(|e| e.to_string()))
            .map_err(setup("bridge thread"))?
    };

    let dp = DomainParticipantBuilder::new(p.ros2.domain_id as u16)
        .with_only_networks([std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST)])
        .build()
        .map_err(setup("participant"))?;
    let qos = |reliable: bool| {
        QosPolicyBuilder::new()
            .reliability(if reliable {
                Reliability::Reliable {
                    max_blocking_time: rustdds::Duration::from_millis(100),
                }
            } else {
                Reliability::BestEffort
            })
            .history(History::KeepLast { depth: 10 })
            .build()
    };
    let publisher = dp
        .create_publisher(&qos(false))
        .map_err(setup("publisher"))?;
    let writer = |topic: &str, ty: &str, reliable: bool| {
        let t = dp
            .create_topic(
                messages::dds_topic(topic),
                ty.to_string(),
                &qos(reliable),
                TopicKind::NoKey,
            )
            .map_err(setup("topic"))?;
        publisher
            .create_datawriter_no_key::<Vec<u8>, RawCdr>(&t, Some(qos(reliable)))
            .map_err(setup("writer"))
    };
    let odometry = writer(&p.ros2.odometry_topic, ODOMETRY_TYPE, true)?;
    let left = writer(&p.ros2.left_image_topic, IMAGE_TYPE, false)?;
    let right = writer(&p.ros2.right_image_topic, IMAGE_TYPE, false)?;

    let t0_ns: u64 = 1_700_000_000_000_000_000;
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let stamp = |i: usize| t0_ns + (i as f64 * period.as_nanos() as f64) as u64;
    // Sample i sits at x = i mm: slow enough for the bridge's jump check at any rate.
    let odo = |i: usize| {
        messages::encode_odometry(
            stamp(i),
            &Isometry3::translation(i as f64 * 1e-3, 0.0, 1.0),
            Vector3::new(1e-3 / period.as_secs_f64(), 0.0, 0.0),
        )
    };
    // Discovery: publish warm-up samples until one comes through.
    let since = Instant::now();
    let mut warm = 0usize;
    'warm: loop {
        odometry
            .write(odo(warm), None)
            .map_err(setup("odometry write"))?;
        warm += 1;
        let until = Instant::now() + Duration::from_millis(50);
        while Instant::now() < until {
            if let Ok(Some(_)) = vio_sub.receive() {
                break 'warm;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        if since.elapsed() > Duration::from_secs(30) {
            return Err(BridgeBenchError::Setup(
                "no sample came through the bridge within 30 s (discovery)".into(),
            ));
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    while let Ok(Some(_)) = vio_sub.receive() {}

    let pixels: Vec<u8> = (0..width as usize * height as usize)
        .map(|k| (k % 251) as u8)
        .collect();
    let mut sent_at: HashMap<u64, Instant> = HashMap::with_capacity(count);
    let mut latencies_ms = Vec::with_capacity(count);
    let (mut pairs, mut keyframes) = (0usize, 0usize);
    let start = Instant::now();
    let mut receive = |sent_at: &HashMap<u64, Instant>, latencies_ms: &mut Vec<f64>| {
        while let Ok(Some(s)) = vio_sub.receive() {
            if let Some(t) = sent_at.get(&s.payload().timestamp_ns) {
                latencies_ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        while let Ok(Some(_)) = kf_sub.receive() {
            keyframes += 1;
        }
    };
    for k in 0..count {
        let i = warm + k;
        let due = start + period * k as u32;
        // Short sleeps, not a spin: on a small board the bridge and RustDDS's own threads need
        // the cores. A sample's latency is over-stated by at most one sleep (~0.06 ms).
        while Instant::now() < due {
            receive(&sent_at, &mut latencies_ms);
            std::thread::sleep(Duration::from_micros(10));
        }
        let body = odo(i);
        sent_at.insert(stamp(i), Instant::now());
        odometry
            .write(body, None)
            .map_err(setup("odometry write"))?;
        if image_every > 0 && k % image_every == 0 {
            for w in [&left, &right] {
                let im = messages::encode_image(stamp(i), width, height, "mono8", width, &pixels);
                w.write(im, None).map_err(setup("image write"))?;
            }
            pairs += 1;
        }
    }
    let drain = Instant::now();
    while drain.elapsed() < Duration::from_millis(500) {
        receive(&sent_at, &mut latencies_ms);
        std::thread::sleep(Duration::from_micros(10));
    }
    stop.store(true, Ordering::Relaxed);
    let counters = bridge
        .join()
        .map_err(|_| BridgeBenchError::Bridge("the bridge thread panicked".into()))?
        .map_err(BridgeBenchError::Bridge)?;
    if latencies_ms.is_empty() {
        return Err(BridgeBenchError::Bridge("no sample came through".into()));
    }
    let received = latencies_ms.len();
    latencies_ms.sort_by(f64::total_cmp);
    Ok(BridgeLatency {
        samples_sent: count,
        samples_received: received,
        rate_hz,
        image_pairs_sent: pairs,
        image_width: width,
        image_height: height,
        keyframes_received: keyframes,
        latency_ms_p50: percentile(&latencies_ms, 0.5),
        latency_ms_p99: percentile(&latencies_ms, 0.99),
        latency_ms_max: latencies_ms[received - 1],
        bridge_ms_p50: counters.pose_latency_ms_p50,
        bridge_ms_p99: counters.pose_latency_ms_p99,
        bridge_ms_max: counters.pose_latency_ms_max,
    })
}
