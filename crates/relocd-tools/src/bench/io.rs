//! `relocd bench io`: latency from a VIO sample published over iceoryx2 to its MAVLink pose
//! arriving at a UDP peer on loopback, through the real daemon path (validation, correction,
//! the link task). Each sample carries its index in `x`, so every received pose is matched to
//! the instant its sample was published.
//!
//! With a [`KeyframeLoad`], real stereo keyframes are published beside the samples, so the
//! image stages (and, with a map file, the map thread) compete for the cores while the VIO
//! path is timed: the difference between a run with the map and one without is what writing
//! the map adds to the latency.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::MavConnection;
use mavlink::dialects::ardupilotmega::MavMessage;

use relocd_core::ipc::{self, IpcError, VioSample};
use relocd_core::params::Params;
use relocd_core::util::stats::percentile;
use relocd_flight::daemon::{self, DaemonConfig, PipelineError};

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
    #[error("keyframe load: {0}")]
    Keyframes(String),
}

/// Keyframes published beside the samples, so that the image stages run during the bench.
pub struct KeyframeLoad {
    /// A EuRoC `mav0` folder: its calibration, and its stereo frames (cycled) as keyframes.
    pub mav0: PathBuf,
    /// A keyframe with every n-th sample.
    pub every: usize,
    /// The map file to write (a new one); `None`: the image stages without a map.
    pub map: Option<PathBuf>,
}

/// A decoded stereo pair: left and right mono8 pixels, width and height.
pub type StereoFrame = (Vec<u8>, Vec<u8>, u32, u32);

/// The stereo frames of a EuRoC `mav0` folder (`cam0/data`, `cam1/data`), decoded.
pub fn stereo_frames(mav0: &Path) -> Result<Vec<StereoFrame>, BenchError> {
    let bad = |e: String| BenchError::Keyframes(format!("{}: {e}", mav0.display()));
    let mut left: Vec<PathBuf> = std::fs::read_dir(mav0.join("cam0/data"))
        .map_err(|e| bad(e.to_string()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    left.sort();
    let mut out = Vec::new();
    for l in left {
        let Some(name) = l.file_name() else { continue };
        let r = mav0.join("cam1/data").join(name);
        let a = crate::image::read_mono8(&l).map_err(|e| bad(e.to_string()))?;
        let b = crate::image::read_mono8(&r).map_err(|e| bad(e.to_string()))?;
        if (a.width, a.height) != (b.width, b.height) {
            return Err(bad(format!(
                "{} and its right image differ in size",
                l.display()
            )));
        }
        out.push((a.data, b.data, a.width, a.height));
    }
    if out.is_empty() {
        return Err(bad("no stereo frames in cam0/data".to_string()));
    }
    Ok(out)
}

#[derive(Debug, serde::Serialize)]
pub struct IoLatency {
    pub samples_sent: usize,
    pub poses_matched: usize,
    pub latency_ms_p50: f64,
    pub latency_ms_p99: f64,
    pub latency_ms_max: f64,
    pub rate_hz: f64,
    pub keyframes_sent: usize,
    /// Keyframes the map thread wrote (with a map file).
    pub map_keyframes_written: Option<u64>,
}

/// Publishes `count` samples at `rate_hz` (and keyframes, with `load`) into a daemon started
/// in this process and measures.
pub fn run(
    count: usize,
    rate_hz: f64,
    load: Option<&KeyframeLoad>,
) -> Result<IoLatency, BenchError> {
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
    let stages_err =
        |what: &str, e: &dyn std::fmt::Display| BenchError::Keyframes(format!("{what}: {e}"));
    let (image_stages, map, frames) = match load {
        None => (None, None, Vec::new()),
        Some(l) => {
            params.camera.calibration = l.mav0.display().to_string();
            let descriptor = relocd_flight::place::descriptor::Descriptor::load(&params.descriptor)
                .map_err(|e| stages_err("descriptor model", &e))?;
            let calibration = daemon::image_stages::load_calibration(&params)
                .map_err(|e| stages_err("calibration", &e))?
                .ok_or_else(|| BenchError::Keyframes("no calibration".to_string()))?;
            let map = match &l.map {
                None => None,
                Some(file) => {
                    params.map.path = file.display().to_string();
                    let camera = calibration
                        .rectification()
                        .map_err(|e| stages_err("rectification", &e))?
                        .camera;
                    daemon::map::MapSession::open(
                        &params,
                        file.clone(),
                        descriptor.identity(),
                        &camera,
                    )
                    .map_err(|e| stages_err("map file", &e))?
                }
            };
            (
                Some((descriptor, calibration)),
                map,
                stereo_frames(&l.mav0)?,
            )
        }
    };
    let every = load.map_or(usize::MAX, |l| l.every.max(1));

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
    let link = relocd_flight::fc_link::LinkConfig::from_params(
        &params.mavlink,
        None,
        relocd_core::params::overrides::Overrides::default(),
    )
    .map_err(|e| BenchError::Setup {
        what: "the link's parameters",
        source: std::io::Error::other(e),
    })?;
    let daemon = runtime.spawn(daemon::run_daemon(
        DaemonConfig {
            params,
            link,
            image_stages,
            map,
            state_dir: None,
            record: None,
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
    let kf_service = format!("{service}/kf");
    let wakers = [
        ipc::Waker::new(&node, &vio_service)?,
        ipc::Waker::new(&node, &kf_service)?,
    ];
    let kf_publisher = match frames.first() {
        None => None,
        Some((_, _, w, h)) => Some(
            ipc::keyframe_service(&node, &kf_service)?
                .publisher_builder()
                .initial_max_slice_len(2 * (*w as usize) * (*h as usize))
                .create()
                .map_err(ipc::port_err("keyframe publisher creation", &kf_service))?,
        ),
    };
    let mut keyframes_sent = 0;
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
        wakers[0].wake();
        if let Some(kf) = &kf_publisher
            && i % every == 0
        {
            let (l, r, w, h) = &frames[keyframes_sent % frames.len()];
            let n = (*w as usize) * (*h as usize);
            let mut k = kf
                .loan_slice_uninit(2 * n)
                .map_err(ipc::port_err("keyframe loan", &kf_service))?;
            *k.user_header_mut() = ipc::KeyframeHeader {
                timestamp_ns: sample.timestamp_ns,
                session_id: sample.session_id,
                width: *w,
                height: *h,
                stride_bytes: *w,
                pixel_format: ipc::PIXEL_FORMAT_MONO8,
                tracked_features: sample.tracked_features,
                position_world_m: sample.position_world_m,
                orientation_world_body_xyzw: sample.orientation_world_body_xyzw,
            };
            k.write_from_fn(|j| if j < n { l[j] } else { r[j - n] })
                .send()
                .map_err(ipc::port_err("keyframe send", &kf_service))?;
            wakers[1].wake();
            keyframes_sent += 1;
        }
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
    let outcome = runtime
        .block_on(daemon)
        .map_err(BenchError::DaemonPanicked)?
        .map_err(BenchError::Daemon)?;
    let map_keyframes_written = outcome
        .summary
        .stages
        .and_then(|s| s.map)
        .map(|m| m.keyframes_written);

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
        keyframes_sent,
        map_keyframes_written,
    })
}
