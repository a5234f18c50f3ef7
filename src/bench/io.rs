//! `relocd bench io`: latency from a VIO sample published over iceoryx2 to its MAVLink pose
//! arriving at a UDP peer on loopback, through the real daemon path (validation, correction,
//! the link task). Each sample carries its index in `x`, so every received pose is matched to
//! the instant its sample was published.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::MavConnection;
use mavlink::dialects::ardupilotmega::MavMessage;

use crate::daemon::{self, DaemonConfig, PipelineError};
use crate::ipc::{self, IpcError, VioSample};
use crate::params::Params;
use crate::util::stats::percentile;

/// Sample `i` sits at y = i · 1 mm: slow enough to pass the absurd-jump check at any bench rate,
/// and exact enough in MAVLink's f32 to recover `i`.
const INDEX_STEP_M: f64 = 0.001;

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("bench set-up: {what}")]
    Setup {
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("a bench thread panicked while holding the {0} record")]
    Poisoned(&'static str),
    #[error("no pose came back: {0}")]
    NoData(String),
    #[error("the daemon under test failed")]
    Daemon(#[source] PipelineError),
    #[error("the daemon under test panicked")]
    DaemonPanicked(#[source] tokio::task::JoinError),
}

#[derive(Debug, serde::Serialize)]
pub struct IoLatency {
    pub samples_sent: usize,
    pub poses_matched: usize,
    pub latency_ms_p50: f64,
    pub latency_ms_p99: f64,
    pub latency_ms_max: f64,
    pub rate_hz: f64,
}

/// Publishes `count` samples at `rate_hz` into a daemon started in this process and measures.
pub fn run(count: usize, rate_hz: f64) -> Result<IoLatency, BenchError> {
    let setup =
        |what: &'static str| move |source: std::io::Error| BenchError::Setup { what, source };
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map_err(setup("binding a UDP port on 127.0.0.1"))?
        .port();
    let service = format!("relocd/bench/io/{}", std::process::id());
    let mut params = Params::default();
    params.ipc.vio_service = format!("{service}/vio");
    params.ipc.keyframe_service = format!("{service}/kf");
    params.mavlink.connection = format!("udpout:127.0.0.1:{port}");
    params.mavlink.pose_rate_hz = 200.0;

    let peer = mavlink::connect::<MavMessage>(&format!("udpin:127.0.0.1:{port}"))
        .map_err(setup("opening the UDP peer"))?;
    let published: Arc<Mutex<Vec<Option<Instant>>>> = Arc::new(Mutex::new(vec![None; count]));
    let arrivals: Arc<Mutex<Vec<(usize, Instant)>>> = Arc::new(Mutex::new(Vec::new()));
    {
        let arrivals = arrivals.clone();
        std::thread::spawn(move || {
            while let Ok((_, msg)) = peer.recv() {
                let at = Instant::now();
                if let MavMessage::VISION_POSITION_ESTIMATE(v) = msg {
                    // x_ned = y_enu carries the index.
                    if let Ok(mut a) = arrivals.lock() {
                        a.push(((f64::from(v.x) / INDEX_STEP_M).round() as usize, at));
                    }
                }
            }
        });
    }

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(setup("starting the tokio runtime"))?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let link = crate::fc_link::LinkConfig::from_params(
        &params.mavlink,
        None,
        crate::params::overrides::Overrides::default(),
    )
    .map_err(|e| BenchError::Setup {
        what: "the link's parameters",
        source: std::io::Error::other(e),
    })?;
    let daemon = runtime.spawn(daemon::run_daemon(
        DaemonConfig {
            params,
            link,
            image_stages: None,
            map: None,
            state_dir: None,
        },
        stop_rx,
    ));
    // Let the daemon open its services and link.
    std::thread::sleep(Duration::from_millis(500));

    let node = ipc::node()?;
    let vio_service = format!("{service}/vio");
    let publisher = ipc::vio_service(&node, &vio_service)?
        .publisher_builder()
        .create()
        .map_err(ipc::port_err("publisher creation", &vio_service))?;
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let start = Instant::now();
    for i in 0..count {
        let sample = VioSample {
            timestamp_ns: 1_000_000 + i as u64 * period.as_nanos() as u64,
            session_id: 1,
            tracked_features: 100,
            position_world_m: [0.0, i as f64 * INDEX_STEP_M, 1.0],
            orientation_world_body_xyzw: [0.0, 0.0, 0.0, 1.0],
            velocity_world_mps: [0.0; 3],
            pose_covariance_diag: [f32::NAN; 6],
        };
        let loaned = publisher
            .loan_uninit()
            .map_err(ipc::port_err("VIO loan", &vio_service))?;
        if let Ok(mut p) = published.lock() {
            p[i] = Some(Instant::now());
        }
        loaned
            .write_payload(sample)
            .send()
            .map_err(ipc::port_err("VIO send", &vio_service))?;
        if (i + 1) % (count / 5).max(1) == 0 {
            tracing::info!(sent = i + 1, of = count, "bench io");
        }
        let next = start + period * (i as u32 + 1);
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    std::thread::sleep(Duration::from_millis(300));
    let elapsed = start.elapsed().as_secs_f64();
    // The daemon holds the receiver until it has stopped, so this send cannot fail before.
    stop_tx.send_replace(true);
    runtime
        .block_on(daemon)
        .map_err(BenchError::DaemonPanicked)?
        .map_err(BenchError::Daemon)?;

    let published = published
        .lock()
        .map_err(|_| BenchError::Poisoned("published"))?;
    let arrivals = arrivals
        .lock()
        .map_err(|_| BenchError::Poisoned("arrivals"))?;
    let mut ms: Vec<f64> = arrivals
        .iter()
        .filter_map(|(i, at)| {
            published
                .get(*i)
                .copied()
                .flatten()
                .map(|p| at.duration_since(p).as_secs_f64() * 1e3)
        })
        .collect();
    if ms.is_empty() {
        return Err(BenchError::NoData(format!(
            "{count} samples published, nothing received on udp port {port}"
        )));
    }
    ms.sort_by(f64::total_cmp);
    Ok(IoLatency {
        samples_sent: count,
        poses_matched: ms.len(),
        latency_ms_p50: percentile(&ms, 0.5),
        latency_ms_p99: percentile(&ms, 0.99),
        latency_ms_max: ms[ms.len() - 1],
        rate_hz: count as f64 / elapsed,
    })
}
