//! `relocd bench bridge`: what `relocd bridge ros2` adds to the pose path. RustDDS writers in
//! this process publish `nav_msgs/Odometry` on loopback, and stereo `sensor_msgs/Image` pairs
//! beside it from a second participant, as a camera driver does; the real bridge loop runs on
//! its own thread, and an iceoryx2 subscriber on a third thread takes the VIO samples it
//! publishes, woken as the daemon is. The latency of a sample is from the DDS write to its
//! arrival on iceoryx2; without the bridge a VIO publishing on iceoryx2 directly has none of
//! it, so all of it is added.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Vector3};
use rustdds::no_key::SerializerAdapter;
use rustdds::policy::{History, Reliability};
use rustdds::{
    DomainParticipant, DomainParticipantBuilder, QosPolicyBuilder, RepresentationIdentifier,
    TopicKind,
};

use relocd_core::ipc;
use relocd_core::params::Params;
use relocd_core::ros2_msg::messages::{self, IMAGE_TYPE, ODOMETRY_TYPE};
use relocd_core::util::stats::percentile;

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
    /// `ipc.pose_priority` of the bridge and the receiver (0: ordinary scheduling).
    pub pose_priority: u32,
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
/// every `image_every`-th (0: none), through the bridge; measures each sample's latency. The
/// bridge and the bench's receiver (the daemon's input thread) run the pose path at
/// `pose_priority` (`ipc.pose_priority`); the bench's writers, which stand for the VIO and the
/// camera driver, keep the ordinary scheduling.
pub fn run(
    count: usize,
    rate_hz: f64,
    image_every: usize,
    (width, height): (u32, u32),
    pose_priority: u32,
) -> Result<BridgeLatency, BridgeBenchError> {
    let id = std::process::id();
    let mut p = Params::default();
    p.ipc.pose_priority = pose_priority;
    p.ipc.vio_service = format!("relocd/bench/bridge/{id}/vio");
    p.ipc.keyframe_service = format!("relocd/bench/bridge/{id}/kf");
    p.ros2.domain_id = 1 + (id + 50) % 200;
    p.ros2.odometry_topic = format!("/bench{id}/odom");
    p.ros2.left_image_topic = format!("/bench{id}/left");
    p.ros2.right_image_topic = format!("/bench{id}/right");
    // A keyframe for every pair, so the image path does its full work.
    p.ros2.keyframe_min_interval_s = 0.0;
    p.ros2.keyframe_interval_s = 0.01;

    let (arrivals, arrived) = mpsc::channel();
    let receiving = Arc::new(AtomicBool::new(true));
    let (ready_tx, ready) = mpsc::channel();
    let receiver = {
        let (p, receiving) = (p.clone(), receiving.clone());
        std::thread::Builder::new()
            .name("bench-receive".into())
            .spawn(move || receive(&p, &receiving, &arrivals, &ready_tx))
            .map_err(setup("receiver thread"))?
    };
    ready.recv().map_err(|_| {
        BridgeBenchError::Setup("the receiver thread ended before it was ready".into())
    })??;

    let stop = Arc::new(AtomicBool::new(false));
    let bridge = {
        let (p, stop) = (p.clone(), stop.clone());
        std::thread::Builder::new()
            .name("bridge".into())
            .spawn(move || relocd_flight::ros2::dds::run(&p, &stop).map_err(|e| e.to_string()))
            .map_err(setup("bridge thread"))?
    };

    // Odometry and images from two participants, as a VIO and a camera driver in processes of
    // their own send them: each has its own sockets and sending thread.
    let participant = || {
        DomainParticipantBuilder::new(p.ros2.domain_id as u16)
            .with_only_networks([std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST)])
            .build()
            .map_err(setup("participant"))
    };
    let (vio_dp, camera_dp) = (participant()?, participant()?);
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
    let writer = |dp: &DomainParticipant, topic: &str, ty: &str, reliable: bool| {
        let publisher = dp
            .create_publisher(&qos(false))
            .map_err(setup("publisher"))?;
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
    let odometry = writer(&vio_dp, &p.ros2.odometry_topic, ODOMETRY_TYPE, true)?;
    let left = writer(&camera_dp, &p.ros2.left_image_topic, IMAGE_TYPE, false)?;
    let right = writer(&camera_dp, &p.ros2.right_image_topic, IMAGE_TYPE, false)?;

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
        if arrived.recv_timeout(Duration::from_millis(50)).is_ok() {
            break 'warm;
        }
        if since.elapsed() > Duration::from_secs(30) {
            return Err(BridgeBenchError::Setup(
                "no sample came through the bridge within 30 s (discovery)".into(),
            ));
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    while arrived.try_recv().is_ok() {}

    let pixels: Vec<u8> = (0..width as usize * height as usize)
        .map(|k| (k % 251) as u8)
        .collect();
    let mut sent_at: HashMap<u64, Instant> = HashMap::with_capacity(count);
    let mut pairs = 0usize;
    let start = Instant::now();
    for k in 0..count {
        let i = warm + k;
        let due = start + period * k as u32;
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let body = odo(i);
        let images = (image_every > 0 && k % image_every == 0).then(|| {
            [(); 2]
                .map(|()| messages::encode_image(stamp(i), width, height, "mono8", width, &pixels))
        });
        sent_at.insert(stamp(i), Instant::now());
        odometry
            .write(body, None)
            .map_err(setup("odometry write"))?;
        if let Some(images) = images {
            for (w, im) in [&left, &right].into_iter().zip(images) {
                w.write(im, None).map_err(setup("image write"))?;
            }
            pairs += 1;
        }
    }
    std::thread::sleep(Duration::from_millis(500));
    receiving.store(false, Ordering::Relaxed);
    let keyframes = receiver
        .join()
        .map_err(|_| BridgeBenchError::Bridge("the receiver thread panicked".into()))??;
    let mut latencies_ms: Vec<f64> = arrived
        .try_iter()
        .filter_map(|(stamp_ns, at)| {
            let sent = sent_at.get(&stamp_ns)?;
            Some(at.saturating_duration_since(*sent).as_secs_f64() * 1e3)
        })
        .collect();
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
        pose_priority,
        latency_ms_p50: percentile(&latencies_ms, 0.5),
        latency_ms_p99: percentile(&latencies_ms, 0.99),
        latency_ms_max: latencies_ms[received - 1],
        bridge_ms_p50: counters.pose_latency_ms_p50,
        bridge_ms_p99: counters.pose_latency_ms_p99,
        bridge_ms_max: counters.pose_latency_ms_max,
    })
}

/// The bench's iceoryx2 side, on its own thread so that the writer's image encoding never
/// delays the reading: it sleeps on the bridge's wake-ups (`ipc::Waker`) as the daemon does,
/// and sends each VIO sample's stamp with its arrival time. Returns the keyframes it took.
fn receive(
    p: &Params,
    receiving: &AtomicBool,
    arrivals: &mpsc::Sender<(u64, Instant)>,
    ready: &mpsc::Sender<Result<(), BridgeBenchError>>,
) -> Result<usize, BridgeBenchError> {
    let ports = (|| {
        relocd_core::util::process::set_pose_priority(p.ipc.pose_priority, "bench-receive")?;
        let node = ipc::node()?;
        let vio = ipc::vio_service(&node, &p.ipc.vio_service)?
            .subscriber_builder()
            .create()
            .map_err(ipc::port_err("VIO subscriber", &p.ipc.vio_service))?;
        let keyframes = ipc::keyframe_service(&node, &p.ipc.keyframe_service)?
            .subscriber_builder()
            .create()
            .map_err(ipc::port_err(
                "keyframe subscriber",
                &p.ipc.keyframe_service,
            ))?;
        let woken = ipc::wake_service(&node, &p.ipc.vio_service)?
            .listener_builder()
            .create()
            .map_err(ipc::port_err("VIO listener", &p.ipc.vio_service))?;
        Ok::<_, ipc::IpcError>((node, vio, keyframes, woken))
    })();
    let (_node, vio, keyframes, woken) = match ports {
        Ok(ports) => {
            let _ = ready.send(Ok(()));
            ports
        }
        Err(e) => {
            let _ = ready.send(Err(e.into()));
            return Ok(0);
        }
    };
    let mut taken = 0;
    while receiving.load(Ordering::Relaxed) {
        woken
            .timed_wait(|_| {}, Duration::from_millis(20))
            .map_err(setup("waiting for a wake-up"))?;
        while let Ok(Some(s)) = vio.receive() {
            let _ = arrivals.send((s.payload().timestamp_ns, Instant::now()));
        }
        while let Ok(Some(_)) = keyframes.receive() {
            taken += 1;
        }
    }
    Ok(taken)
}
