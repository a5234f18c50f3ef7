//! The daemon, wired in one place. The `vio-input` thread (`vio_input.rs`) validates VIO samples,
//! detects kidnaps ([`kidnap`]), corrects each pose ([`output`]) and hands it to the
//! flight-controller link ([`crate::fc_link`]). Accepted keyframes go to the image stages
//! ([`image_stages`], [`verify`]) through a queue that never blocks ([`queue`]), and their
//! pose-graph corrections come back on a watch channel that is only read.
//!
//! | file | stage |
//! |---|---|
//! | `vio_input.rs` | the input thread: iceoryx2 ports, samples, keyframes, progress |
//! | `kidnap.rs` | feature-collapse and session-change detection, the current world |
//! | `output.rs` | kidnap output policy, correction of each pose, `reset_counter` |
//! | `queue.rs` | the bounded keyframe queue in front of the image stages |
//! | `image_stages.rs` | the image stages as a group: start-up, hand-over, figures at the stop |
//! | `describe.rs` | the `describe` thread: descriptor, features, loop candidates |
//! | `verify.rs` | the `verify` thread: geometric check, keyframe store, pose-graph inputs |
//! | `stage_stats.rs` | the image stages' figures in the shutdown summary |
//! | `map.rs` | the `map` thread: the prior map loaded, the flight written to the map file |
//! | `metrics.rs` | latency histograms for the status log and the summary |
//! | `systemd.rs` | readiness, stopping and the watchdog for the service manager |

mod describe;
pub mod image_stages;
pub mod kidnap;
pub mod map;
pub mod metrics;
pub mod output;
pub mod queue;
pub mod stage_stats;
pub mod systemd;
pub mod verify;
mod vio_input;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use tokio::sync::watch;

use crate::fc_link::{self, LinkConfig, LinkInputs, LinkProgress, LinkState, LinkStats, PoseOut};
use crate::geometry::calibration::StereoCalibration;
use crate::place::descriptor::Descriptor;
use crate::pose_graph::CorrectedKeyframe;
use crate::record::{RecordSession, RecordStats, Recorder};
use image_stages::{ImageStages, StageError};
use metrics::LatencySummary;
use relocd_core::ipc::IpcError;
use relocd_core::params::Params;
use relocd_core::util::process;
use stage_stats::StageStats;
use vio_input::InputEnds;

/// Counters of the VIO path, printed in the shutdown summary.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct InputStats {
    pub vio_received: u64,
    pub vio_accepted: u64,
    pub keyframes_received: u64,
    pub keyframes_accepted: u64,
    /// Accepted keyframes not processed because the VIO had lost track (or they belonged to a
    /// VIO session that had already ended).
    pub keyframes_skipped: u64,
    /// Keyframes fully handled (processed and fused, dropped, or skipped).
    pub keyframes_handled: u64,
    pub dropped: std::collections::BTreeMap<String, u64>,
    pub vio_sessions: u64,
    /// VIO clocks that restarted within a session (each treated as a re-initialisation).
    pub vio_clock_restarts: u64,
    pub worlds_started: u64,
    pub reset_counter: u8,
    /// `reset_counter` steps by cause: a VIO re-initialisation, or a jump of our correction
    /// (frame change or beyond the thresholds) without one.
    pub reset_steps_vio: u64,
    pub reset_steps_correction: u64,
    /// Times the VIO lost the vehicle's place: its features collapsed, or it re-initialised (a
    /// new session or a clock restart) without a collapse first. A collapse followed by a
    /// re-initialisation is one kidnap.
    pub kidnaps: u64,
    pub kidnaps_by_feature_collapse: u64,
    pub kidnaps_by_vio_restart: u64,
    /// Samples not sent because the VIO had lost track (`mavlink.kidnap_output: stop`).
    pub poses_withheld: u64,
    /// Enqueue to settled (graph updated), per keyframe.
    pub keyframe_latency: LatencySummary,
    /// Times a publisher's notification woke the input thread (`ipc::Waker`; 0 where the
    /// publishers do not notify and the thread polls).
    pub wakeups: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Stages(#[from] StageError),
    #[error("cannot start the VIO input thread")]
    Thread(#[source] std::io::Error),
    #[error("{0}")]
    Fatal(String),
}

/// Everything the daemon needs to start.
pub struct DaemonConfig {
    pub params: Params,
    /// How the link is set up; its parameters come from `params.mavlink`.
    pub link: LinkConfig,
    /// The descriptor model and stereo calibration of the image stages; `None` runs the VIO
    /// path alone (keyframes are validated and counted, no loops are closed).
    pub image_stages: Option<(Descriptor, StereoCalibration)>,
    /// The map file, checked and open (`map.path`); needs the image stages.
    pub map: Option<map::MapSession>,
    /// The state folder (`relocd run --state-dir`): `reset_counter` continues there from one
    /// daemon to the next. `None`: every run starts the counter at 0.
    pub state_dir: Option<std::path::PathBuf>,
    /// The flight recording, started (`record.path`); `None`: not recorded.
    pub record: Option<RecordSession>,
}

/// CPU and memory of the whole process over the run.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct ProcessStats {
    pub wall_s: f64,
    pub cpu_s: f64,
    /// `cpu_s / wall_s`: cores kept busy on average.
    pub cpu_cores: f64,
    pub peak_rss_mb: f64,
}

/// `STATUSTEXT` events that may wait for the link; more are dropped and counted.
const EVENT_QUEUE: usize = 64;

/// Summary of a daemon run, printed on shutdown.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct RunSummary {
    pub input: InputStats,
    pub link: LinkStats,
    /// `None` when the image stages were off.
    pub stages: Option<StageStats>,
    pub process: ProcessStats,
    /// `None` when the flight was not recorded.
    #[serde(default)]
    pub record: Option<RecordStats>,
}

/// What a daemon run leaves behind.
pub struct RunOutcome {
    pub summary: RunSummary,
    /// Every keyframe of the pose graph after its last update (empty without image stages).
    pub trajectory: Vec<CorrectedKeyframe>,
}

/// Runs the daemon until `shutdown` becomes true.
pub async fn run_daemon(
    config: DaemonConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<RunOutcome, PipelineError> {
    let started = Instant::now();
    let cpu_at_start = process::process_cpu_seconds().unwrap_or(0.0);
    let params = config.params;
    let (params_tx, params_rx) = watch::channel(params.clone());
    let (pose_tx, pose_rx) = watch::channel::<Option<PoseOut>>(None);
    let (state_tx, state_rx) = watch::channel(LinkState::Standby);
    let recorder = config
        .record
        .as_ref()
        .map_or_else(Recorder::default, RecordSession::recorder);
    let (event_tx, event_rx) = fc_link::event_queue(EVENT_QUEUE);
    let event_tx = event_tx.recording(recorder.clone());
    let mut link_config = config.link;
    link_config.recorder = recorder.clone();
    let link_progress = Arc::new(LinkProgress::default());
    let link_shutdown = shutdown.clone();
    let (fatal_tx, mut fatal_rx) = watch::channel::<Option<String>>(None);

    let stages = match config.image_stages {
        Some((descriptor, calibration)) => Some(ImageStages::start(
            params_rx.clone(),
            descriptor,
            &calibration,
            event_tx.clone(),
            config.map,
            fatal_tx.clone(),
            recorder.clone(),
        )?),
        None => {
            tracing::warn!(
                "camera.calibration is empty: keyframes are validated and counted, but no loops are closed"
            );
            None
        }
    };

    // The input thread must have its services before we report started.
    let stop = Arc::new(AtomicBool::new(false));
    let beats = Arc::new(AtomicU64::new(0));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let input = {
        let ends = InputEnds {
            params: params_rx.clone(),
            pose_tx,
            link_progress: link_progress.clone(),
            state_tx,
            event_tx,
            stop: stop.clone(),
            beats: beats.clone(),
            reset_counter_file: config.state_dir.map(|d| d.join("reset_counter")),
            recorder,
        };
        std::thread::Builder::new()
            .name("vio-input".to_string())
            .spawn(move || vio_input::input_thread(ends, stages, ready_tx))
            .map_err(PipelineError::Thread)?
    };
    match ready_rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e.into()),
        Err(_) => {
            return Err(PipelineError::Thread(std::io::Error::other(
                "input thread ended during start-up",
            )));
        }
    }
    tracing::info!(
        vio = %params.ipc.vio_service,
        keyframes = %params.ipc.keyframe_service,
        mavlink = %params.mavlink.connection,
        "relocd running"
    );
    let notifier = systemd::Notifier::from_env().map(Arc::new);
    let watchdog = notifier.as_ref().map(|n| {
        n.send("READY=1\nSTATUS=VIO and keyframe services open");
        systemd::watchdog_period()
            .map(|period| tokio::spawn(systemd::watchdog(n.clone(), period, beats)))
    });

    let link = tokio::spawn(fc_link::run(
        link_config,
        LinkInputs {
            pose: pose_rx,
            state: state_rx,
            events: event_rx,
            progress: link_progress,
            params: params_tx,
            shutdown: link_shutdown,
        },
    ));
    // `fatal_tx` is held to the end of this function, so the wait below ends only on an error
    // sent, not when the map thread ends.
    tokio::select! {
        _ = shutdown.wait_for(|s| *s) => {}
        _ = fatal_rx.wait_for(Option::is_some) => {}
    }
    let fatal = fatal_rx.borrow().clone();
    if let Some(e) = &fatal {
        tracing::error!(error = %e, "stopping");
    }
    if let Some(n) = &notifier {
        n.send("STOPPING=1");
    }
    if let Some(Some(w)) = watchdog {
        w.abort();
    }
    stop.store(true, Ordering::Relaxed);
    // A stage that panicked loses only its counters; say so rather than report zeros silently.
    let link_stats = link.await.unwrap_or_else(|e| {
        tracing::error!(error = %e, "MAVLink link task failed; its counters are lost");
        LinkStats::default()
    });
    let (input_stats, outcome) = tokio::task::spawn_blocking(move || input.join())
        .await
        .ok()
        .and_then(Result::ok)
        .unwrap_or_else(|| {
            tracing::error!("VIO input thread failed; its counters are lost");
            (InputStats::default(), None)
        });
    let wall_s = started.elapsed().as_secs_f64();
    let cpu_s = process::process_cpu_seconds().unwrap_or(0.0) - cpu_at_start;
    let process = ProcessStats {
        wall_s,
        cpu_s,
        cpu_cores: if wall_s > 0.0 { cpu_s / wall_s } else { 0.0 },
        peak_rss_mb: process::peak_rss_mb().unwrap_or(0.0),
    };
    if let Some(e) = fatal {
        return Err(PipelineError::Fatal(e));
    }
    let (stages, trajectory) = match outcome {
        Some(o) => (Some(o.stats), o.trajectory),
        None => (None, Vec::new()),
    };
    let mut summary = RunSummary {
        input: input_stats,
        link: link_stats,
        stages,
        process,
        record: None,
    };
    // Every stage has stopped: the recording is complete and can be closed with the summary.
    if let Some(session) = config.record {
        let json = serde_json::to_string(&summary).unwrap_or_default();
        summary.record = Some(session.finish(json));
    }
    Ok(RunOutcome {
        summary,
        trajectory,
    })
}
