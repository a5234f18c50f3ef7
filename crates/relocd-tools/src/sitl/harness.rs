//! The SITL's process harness, shared by every way of feeding a daemon (iceoryx2 replay, the
//! ROS 2 bridge, bags and recordings through the lockstep rig): the flight-controller stand-in
//! and `relocd run` as child processes, the daemon's progress service, and the timeouts.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use nalgebra::Isometry3;

use super::error::{SitlError, io};
use super::vio_sim::VioPose;
use relocd_core::ipc::{self, Progress};
use relocd_core::params::Params;
use relocd_flight::daemon::RunSummary;

/// The route by which the replay's VIO and keyframes reach the daemon.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ReplayInput {
    /// Published by the replay on the daemon's iceoryx2 services.
    #[default]
    Iceoryx2,
    /// Published as ROS 2 messages by a Cyclone DDS peer (`sitl/ros2_publisher.py`), through
    /// `relocd bridge ros2`; always in real time ([`super::ros2_replay`]).
    Ros2,
}

/// The flight controller relocd's link talks to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Autopilot {
    /// The PX4 model ([`super::autopilot`]): PX4's timesync and receiver rules and its EKF2.
    /// The deterministic replay then also keeps to the wall clock, as the autopilot's clock
    /// and IMU do.
    #[default]
    Px4Model,
    /// The pymavlink stand-in (`sitl/fc_standin.py`), an independent MAVLink peer that records
    /// what arrives; the deterministic replay runs as fast as the daemon goes.
    Standin,
}

/// How the replay is run.
#[derive(Clone, Debug)]
pub struct ReplayOptions {
    pub out: PathBuf,
    pub realtime: bool,
    pub input: ReplayInput,
    pub autopilot: Autopilot,
    /// The `relocd` binary that runs the daemon.
    pub daemon_bin: PathBuf,
    /// Python with pymavlink, and the stand-in script.
    pub python: PathBuf,
    pub standin: PathBuf,
    /// `relocd sitl --record`: the daemon records the flight into this MCAP file (the N-th
    /// restarted daemon into `NAME.N.mcap`).
    pub record: Option<PathBuf>,
    /// One vehicle of a fleet mission: its `fleet.*` wiring and the clock it shares.
    pub fleet: Option<super::fleet_clock::Seat>,
}

impl ReplayOptions {
    /// Whether samples wait for their time on the wall clock.
    pub fn paced(&self) -> bool {
        self.realtime || self.autopilot == Autopilot::Px4Model
    }
}

/// What was published, for the report.
#[derive(Clone, Debug)]
pub struct PublishedSample {
    pub t_ns: i64,
    /// Wall-clock time of publication, ns since the UNIX epoch (the `.tlog` clock), taken
    /// just before the send: a woken daemon can send the pose before the send call returns.
    pub wall_ns: i64,
    pub vio: VioPose,
    /// FLU body in the truth frame.
    pub truth_from_body: Isometry3<f64>,
    pub keyframe: bool,
    /// Deterministic mode: the number (from 1) of the pose the daemon sent for this sample,
    /// if it sent one; the `.tlog`'s poses are matched to samples by it.
    pub pose_index: Option<u64>,
}

pub(super) fn free_udp_port() -> Result<u16, SitlError> {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .map_err(SitlError::NoUdpPort)
}

/// A child process that is killed if the replay fails half-way.
pub(super) struct Guard(pub(super) Option<Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

pub(super) fn signal(child: &Child, sig: &str) {
    let _ = Command::new("kill")
        .args([format!("-{sig}"), child.id().to_string()])
        .status();
}

pub(super) fn wall_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// How long the daemon may take to start, to handle one message, and to finish the queue.
const START_TIMEOUT: Duration = Duration::from_secs(30);

pub(super) const STEP_TIMEOUT: Duration = Duration::from_secs(30);

pub(super) const DRAIN_TIMEOUT: Duration = Duration::from_secs(120);

/// The daemon's link sends what it took within a few ms; this leaves the last poses time to
/// reach the stand-in before the daemon is stopped.
pub(super) const LINK_FLUSH: Duration = Duration::from_millis(300);

pub(super) const PROGRESS_LINE_PERIOD: Duration = Duration::from_secs(5);

pub(super) type Service = iceoryx2::service::ipc::Service;

/// The daemon child process and its progress service: the replay's view of how far it got.
pub(super) struct DaemonWatch {
    pub(super) child: Guard,
    pub(super) progress: iceoryx2::port::subscriber::Subscriber<Service, Progress, ()>,
    pub(super) latest: Progress,
}

impl DaemonWatch {
    /// The newest progress published, if any; fails when the daemon has exited.
    pub(super) fn poll(&mut self) -> Result<Option<Progress>, SitlError> {
        let mut got = None;
        while let Ok(Some(p)) = self.progress.receive() {
            got = Some(*p.payload());
        }
        if let Some(c) = &mut self.child.0
            && let Ok(Some(status)) = c.try_wait()
        {
            return Err(SitlError::Daemon(format!("exited early ({status})")));
        }
        if let Some(p) = got {
            self.latest = p;
        }
        Ok(got)
    }

    /// Waits for the daemon's first progress message, sent once its ports are open.
    pub(super) fn started(&mut self) -> Result<(), SitlError> {
        let start = Instant::now();
        while self.poll()?.is_none() {
            if start.elapsed() > START_TIMEOUT {
                return Err(SitlError::Daemon(format!(
                    "did not start within {} s",
                    START_TIMEOUT.as_secs()
                )));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(())
    }

    /// Waits until the progress satisfies `done`.
    pub(super) fn wait_for(
        &mut self,
        done: impl Fn(&Progress) -> bool,
        timeout: Duration,
        what: &str,
    ) -> Result<(), SitlError> {
        let since = Instant::now();
        while !done(&self.latest) {
            if self.poll()?.is_some() {
                continue;
            }
            if since.elapsed() > timeout {
                return Err(SitlError::Daemon(format!(
                    "did not acknowledge {what} within {} s (progress {:?})",
                    timeout.as_secs(),
                    self.latest
                )));
            }
            std::thread::sleep(Duration::from_micros(100));
        }
        Ok(())
    }

    /// Stops this daemon, runs `between` (what happens while relocd is off), and starts
    /// another on the same services (a `restart` kidnap); returns the stopped one's summary.
    pub(super) fn restart(
        &mut self,
        options: &ReplayOptions,
        (params_file, trajectory_csv): (&Path, &Path),
        run: usize,
        between: impl FnOnce() -> Result<(), SitlError>,
    ) -> Result<RunSummary, SitlError> {
        let summary = self.stop(&options.daemon_bin)?;
        between()?;
        // What the stopped daemon published last must not pass for the new one's start.
        while let Ok(Some(_)) = self.progress.receive() {}
        self.child = start_daemon(options, params_file, trajectory_csv, run)?;
        self.latest = Progress::default();
        self.started()?;
        Ok(summary)
    }

    /// Stops the daemon with SIGTERM and reads the JSON summary it prints last.
    pub(super) fn stop(&mut self, daemon_bin: &Path) -> Result<RunSummary, SitlError> {
        let mut child = self
            .child
            .0
            .take()
            .ok_or_else(|| SitlError::Daemon("was already stopped".into()))?;
        signal(&child, "TERM");
        let mut stdout = String::new();
        if let Some(mut s) = child.stdout.take() {
            s.read_to_string(&mut stdout)
                .map_err(io("reading the daemon's summary from", daemon_bin))?;
        }
        let status = child.wait().map_err(io("waiting for", daemon_bin))?;
        if !status.success() {
            return Err(SitlError::Daemon(format!("failed on shutdown ({status})")));
        }
        stdout
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str(l).ok())
            .ok_or_else(|| SitlError::Daemon("printed no summary on shutdown".to_string()))
    }
}

/// Starts `sitl/fc_standin.py` on `udpin:127.0.0.1:PORT`, recording `tlog`; waits for READY.
pub(super) fn start_standin(
    options: &ReplayOptions,
    port: u16,
    tlog: &Path,
) -> Result<Guard, SitlError> {
    let mut standin = Guard(Some(
        Command::new(&options.python)
            .arg(&options.standin)
            .arg(format!("udpin:127.0.0.1:{port}"))
            .arg("1e9")
            .arg("--tlog")
            .arg(tlog)
            .arg("--quiet")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(io(
                "starting the flight-controller stand-in",
                &options.python,
            ))?,
    ));
    let ready = standin
        .0
        .as_mut()
        .and_then(|c| c.stdout.take())
        .and_then(|s| BufReader::new(s).lines().next())
        .and_then(Result::ok);
    if !ready.is_some_and(|l| l.contains("READY")) {
        return Err(SitlError::Setup(format!(
            "the flight-controller stand-in {} did not start (is pymavlink in {}? run ./setup.sh)",
            options.standin.display(),
            options.python.display()
        )));
    }
    Ok(standin)
}

/// Starts `relocd run` on `params_file`, its log in `out/daemon.log` (`daemon.N.log` for the
/// N-th restart) and its state folder in a fresh `out/state` (a replay never inherits a
/// ground station's changes).
pub(super) fn start_daemon(
    options: &ReplayOptions,
    params_file: &Path,
    trajectory_csv: &Path,
    run: usize,
) -> Result<Guard, SitlError> {
    let log_file = options.out.join(if run == 0 {
        "daemon.log".to_string()
    } else {
        format!("daemon.{run}.log")
    });
    let log = std::fs::File::create(&log_file).map_err(io("creating", &log_file))?;
    let record = options.record.as_ref().map(|f| match run {
        0 => f.clone(),
        n => f.with_extension(format!("{n}.mcap")),
    });
    let state = options.out.join("state");
    // A restarted daemon keeps the folder (its reset_counter continues, as on a drone).
    if run == 0 && state.exists() {
        std::fs::remove_dir_all(&state).map_err(io("clearing", &state))?;
    }
    Ok(Guard(Some(
        Command::new(&options.daemon_bin)
            .arg("run")
            .arg("--params")
            .arg(params_file)
            .arg("--state-dir")
            .arg(&state)
            .arg("--trajectory-out")
            .arg(trajectory_csv)
            .args(
                record
                    .iter()
                    .flat_map(|f| [std::ffi::OsStr::new("--record"), f.as_os_str()]),
            )
            .env(
                "RUST_LOG",
                std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()),
            )
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .map_err(io("starting the daemon", &options.daemon_bin))?,
    )))
}

/// Subscribes to the daemon's progress service.
pub(super) fn progress_subscriber(
    params: &Params,
) -> Result<iceoryx2::port::subscriber::Subscriber<Service, Progress, ()>, SitlError> {
    let node = ipc::node()?;
    Ok(ipc::progress_service(&node, &params.ipc.progress_service)?
        .subscriber_builder()
        .create()
        .map_err(ipc::port_err(
            "progress subscriber creation",
            &params.ipc.progress_service,
        ))?)
}

/// What [`publish_flight`] published.
pub(super) struct Flown {
    pub(super) samples: Vec<PublishedSample>,
    pub(super) keyframes: u64,
    /// Keyframes sent to the daemon running now (the progress it reports counts those).
    pub(super) last_daemon_keyframes: u64,
    /// Summaries of the daemons stopped at `restart` kidnaps, in order.
    pub(super) earlier: Vec<RunSummary>,
    /// When the first sample was due on the wall clock (paced replays: each sample `t` after
    /// the first was due `t` later).
    pub(super) schedule_origin: Instant,
    /// The same moment on the UNIX clock (ns), the clock of [`PublishedSample::wall_ns`].
    pub(super) schedule_origin_wall_ns: i64,
}
