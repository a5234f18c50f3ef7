//! The SITL replay through the production path: the mission's sequence (rendered once and
//! cached, or a recorded EuRoC one) and its VIO are published over iceoryx2 to a real
//! `relocd run` child process, which talks MAVLink to a flight-controller stand-in (pymavlink,
//! `sitl/fc_standin.py`) that records everything to a `.tlog`.
//!
//! Deterministic mode waits, after every message, until the daemon reports it handled (its
//! progress service), so the daemon sees the same input in the same state on every run;
//! real-time mode paces the messages on the wall clock and shows whether the daemon keeps up.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::autopilot::px4_receiver::EvNoise;
use super::autopilot::{Px4Link, Px4Peer};
use super::error::{SitlError, io};
use super::flight::flu_from_imu;
use super::harness::{
    Autopilot, DRAIN_TIMEOUT, DaemonWatch, Flown, LINK_FLUSH, PROGRESS_LINE_PERIOD,
    PublishedSample, ReplayInput, ReplayOptions, STEP_TIMEOUT, Service, free_udp_port,
    progress_subscriber, signal, start_daemon, start_standin, wall_ns,
};
use super::sequence::{Frame, Sequence};
use super::vio_sim::VioPose;
use crate::image::read_mono8;
use relocd_core::ipc::{self, KeyframeHeader, PIXEL_FORMAT_MONO8, Progress, VioSample};
use relocd_core::mission::Mission;
use relocd_core::params::Params;
use relocd_core::trajectory;
use relocd_flight::daemon::RunSummary;
use relocd_flight::map_store::MapStore;
use relocd_flight::place::coverage::CoverRule;

/// Everything a replay produced.
pub struct ReplayRecord {
    pub samples: Vec<PublishedSample>,
    pub keyframes: u64,
    /// Wall time of publishing (rendering excluded).
    pub replay_s: f64,
    /// The last daemon's summary, and those of the daemons before it (`restart` kidnaps).
    pub summary: RunSummary,
    pub earlier: Vec<RunSummary>,
    pub trajectory_csv: PathBuf,
    pub tlog: PathBuf,
    /// What the PX4 model saw, when it was the autopilot.
    pub autopilot: Option<AutopilotRecord>,
}

/// The PX4 model's side of a replay.
pub struct AutopilotRecord {
    pub link: Px4Link,
    /// Where the flight's first sample was due, and the model's start, on its clock (µs).
    pub flight_origin_us: i64,
    pub start_us: i64,
    pub end_us: i64,
    /// Median delay from a sample's frame time to its publication (ms).
    pub vio_latency_ms: f64,
}

/// The `camera.body_*` parameters that place the EuRoC IMU (the calibration's body) in FLU.
fn set_imu_extrinsic(params: &mut Params) -> Result<(), SitlError> {
    let flu_from_imu = flu_from_imu();
    let (r, p, y) = flu_from_imu.rotation.euler_angles();
    let c = &mut params.camera;
    (c.body_roll_deg, c.body_pitch_deg, c.body_yaw_deg) =
        (r.to_degrees(), p.to_degrees(), y.to_degrees());
    let t = flu_from_imu.translation.vector;
    (c.body_x_m, c.body_y_m, c.body_z_m) = (t.x, t.y, t.z);
    // Euler angles at pitch -90 deg are degenerate; make sure the round trip holds.
    let back = relocd_flight::geometry::calibration::vio_body_from_calibration(c);
    if back.rotation.angle_to(&flu_from_imu.rotation) > 1e-9 {
        return Err(SitlError::Setup(
            "the IMU-to-FLU rotation does not survive its Euler angles".to_string(),
        ));
    }
    Ok(())
}

/// The daemon's parameters for this replay: defaults, the mission's overrides, and the
/// replay's own wiring (services, link, calibration, extrinsic).
pub fn daemon_params(
    mission: &Mission,
    seq: &Sequence,
    service: &str,
    port: u16,
) -> Result<Params, SitlError> {
    let mut params = mission_params(mission)?;
    params.ipc.vio_service = format!("{service}/vio");
    params.ipc.keyframe_service = format!("{service}/kf");
    params.ipc.progress_service = format!("{service}/progress");
    params.mavlink.connection = format!("udpout:127.0.0.1:{port}");
    let abs = std::path::absolute(seq.root.join("mav0")).map_err(io("resolving", &seq.root))?;
    params.camera.calibration = abs.display().to_string();
    set_imu_extrinsic(&mut params)?;
    Ok(params)
}

/// The mission's `params:` over the defaults, its relative paths taken from the mission's folder.
fn mission_params(mission: &Mission) -> Result<Params, SitlError> {
    let Some(v) = &mission.params else {
        return Ok(Params::default());
    };
    let text = serde_norway::to_string(v).map_err(|e| SitlError::Params(e.to_string()))?;
    let mut p = Params::from_yaml_str(&text, "mission params")
        .map_err(|e| SitlError::Params(e.to_string()))?;
    p.resolve_paths(&mission.folder);
    Ok(p)
}

/// The replay's side of the iceoryx2 contract.
struct ReplayPorts {
    vio: iceoryx2::port::publisher::Publisher<Service, VioSample, ()>,
    keyframes: KeyframePublisher,
    /// Wake the daemon after each send: VIO, keyframes.
    wakers: [ipc::Waker; 2],
    /// Width and height of the keyframes' images (px), which size the keyframe samples.
    image_size: (usize, usize),
    /// Service names, for errors.
    vio_service: String,
    keyframe_service: String,
}

impl ReplayPorts {
    /// Publishers (and their wakers) on the services `vio_service` and `keyframe_service`, for
    /// keyframes of `w`×`h` stereo images.
    fn open(
        vio_service: &str,
        keyframe_service: &str,
        (w, h): (usize, usize),
    ) -> Result<Self, SitlError> {
        let node = ipc::node()?;
        let vio = ipc::vio_service(&node, vio_service)?
            .publisher_builder()
            .create()
            .map_err(ipc::port_err("VIO publisher creation", vio_service))?;
        let keyframes = ipc::keyframe_service(&node, keyframe_service)?
            .publisher_builder()
            .initial_max_slice_len(2 * w * h)
            .create()
            .map_err(ipc::port_err(
                "keyframe publisher creation",
                keyframe_service,
            ))?;
        let wakers = [
            ipc::Waker::new(&node, vio_service)?,
            ipc::Waker::new(&node, keyframe_service)?,
        ];
        Ok(ReplayPorts {
            vio,
            keyframes,
            wakers,
            image_size: (w, h),
            vio_service: vio_service.to_owned(),
            keyframe_service: keyframe_service.to_owned(),
        })
    }

    /// New publishers on the same services, without the old ones' history: the VIO of a new
    /// flight starts afresh, so a daemon started after a `restart` kidnap does not get the
    /// sample published before it as its first.
    fn reopen(&mut self) -> Result<(), SitlError> {
        *self = Self::open(&self.vio_service, &self.keyframe_service, self.image_size)?;
        Ok(())
    }
}

/// Opens the publishers (keyframes of `w`×`h` stereo images).
fn open_ports(params: &Params, w: usize, h: usize) -> Result<ReplayPorts, SitlError> {
    ReplayPorts::open(
        &params.ipc.vio_service,
        &params.ipc.keyframe_service,
        (w, h),
    )
}

/// Runs the replay: stand-in, daemon, publishing, shutdown. `print` gets progress lines.
pub fn run_replay(
    mission: &Mission,
    seq: &Sequence,
    vio: &[VioPose],
    options: &ReplayOptions,
    print: &mut dyn FnMut(&str),
) -> Result<ReplayRecord, SitlError> {
    let out = &options.out;
    std::fs::create_dir_all(out).map_err(io("creating", out))?;
    let service = format!("relocd/sitl/{}/{}", std::process::id(), mission.name);
    let port = free_udp_port()?;
    let mut params = daemon_params(mission, seq, &service, port)?;
    // A mission with restarts keeps its map in the output folder, new at each replay.
    if mission.kidnaps.iter().any(|k| k.restart) && params.map.path.trim().is_empty() {
        let map = std::path::absolute(out.join("map.relocd")).map_err(io("resolving", out))?;
        for suffix in ["", "-wal", "-shm"] {
            let f = PathBuf::from(format!("{}{suffix}", map.display()));
            if f.exists() {
                std::fs::remove_file(&f).map_err(io("removing the old", &f))?;
            }
        }
        params.map.path = map.display().to_string();
    }
    if options.input == ReplayInput::Ros2 {
        super::ros2_replay::configure(mission, &mut params, &service)?;
    }
    if let Some(seat) = &options.fleet {
        seat.wire(&mut params);
    }
    let params_file = out.join("params.yaml");
    std::fs::write(&params_file, params.to_documented_yaml())
        .map_err(io("writing", &params_file))?;
    let tlog = out.join("flight.tlog");
    let trajectory_csv = out.join("keyframes.csv");

    let mut peer = match options.autopilot {
        Autopilot::Standin => Peer::Standin(start_standin(options, port, &tlog)?),
        Autopilot::Px4Model => Peer::Px4(Px4Peer::start(port, &tlog, EvNoise::default())?),
    };
    let child = start_daemon(options, &params_file, &trajectory_csv, 0)?;
    let (w, h) = image_size(&seq.frames[0].left)?;
    let progress = progress_subscriber(&params)?;
    let mut daemon = DaemonWatch {
        child,
        progress,
        latest: Progress::default(),
    };
    daemon.started()?;
    let started = Instant::now();
    let files = (params_file.as_path(), trajectory_csv.as_path());
    let compaction = MapCompaction {
        file: PathBuf::from(params.map.path.trim()),
        rule: CoverRule::from_params(&params.map),
        join_loops: params.pose_graph.merge_min_loops as usize,
    };
    let flown = match options.input {
        ReplayInput::Iceoryx2 => {
            let mut ports = open_ports(&params, w, h)?;
            publish_flight(
                mission,
                seq,
                vio,
                options,
                &mut ports,
                &mut daemon,
                files,
                &compaction,
                print,
            )?
        }
        ReplayInput::Ros2 => {
            super::ros2_replay::fly(&params, seq, vio, options, &params_file, &mut daemon, print)?
        }
    };
    daemon.wait_for(
        |p| p.keyframes_handled >= flown.last_daemon_keyframes,
        DRAIN_TIMEOUT,
        "the last keyframes",
    )?;
    let replay_s = started.elapsed().as_secs_f64();
    if let Some(seat) = &options.fleet {
        // The daemon keeps serving its features until every vehicle has flown.
        seat.landed();
        seat.wait_for_all(&mut || daemon.poll().map(|_| ()))?;
    }
    std::thread::sleep(LINK_FLUSH);
    let summary = daemon.stop(&options.daemon_bin)?;
    let autopilot = match peer {
        Peer::Standin(ref mut standin) => {
            if let Some(mut c) = standin.0.take() {
                // SIGTERM lets it close the .tlog cleanly.
                signal(&c, "TERM");
                let _ = c.wait();
            }
            None
        }
        Peer::Px4(p) => {
            let clock = p.clock();
            // The VIO's latency, as a user measures it for EKF2_EV_DELAY: how late each sample
            // reached the daemon after its frame's time.
            let t_first = flown.samples.first().map_or(0, |s| s.t_ns);
            let mut late_ms: Vec<f64> = flown
                .samples
                .iter()
                .map(|s| {
                    let due = flown.schedule_origin_wall_ns + (s.t_ns - t_first);
                    (s.wall_ns - due) as f64 * 1e-6
                })
                .collect();
            late_ms.sort_by(f64::total_cmp);
            Some(AutopilotRecord {
                vio_latency_ms: late_ms.get(late_ms.len() / 2).copied().unwrap_or(0.0),
                flight_origin_us: clock.us_at(flown.schedule_origin),
                start_us: super::autopilot::UPTIME_AT_START_US,
                end_us: clock.now_us(),
                link: p.finish()?,
            })
        }
    };
    let mut samples = flown.samples;
    if options.input == ReplayInput::Ros2 {
        // The bridge chose the keyframes: those the daemon kept are in its trajectory.
        let kept: std::collections::HashSet<i64> = trajectory::read_keyframes_csv(&trajectory_csv)?
            .iter()
            .map(|r| r.t_ns)
            .collect();
        for s in &mut samples {
            s.keyframe = kept.contains(&s.t_ns);
        }
    }
    Ok(ReplayRecord {
        samples,
        keyframes: flown.keyframes,
        replay_s,
        summary,
        earlier: flown.earlier,
        trajectory_csv,
        tlog,
        autopilot,
    })
}

/// The map file and the rule a `compact_map` kidnap compacts it with.
struct MapCompaction {
    file: PathBuf,
    rule: CoverRule,
    join_loops: usize,
}

impl MapCompaction {
    /// Compacts the map as `relocd map compact` does.
    fn run(&self, print: &mut dyn FnMut(&str)) -> Result<(), SitlError> {
        let failed = |e: relocd_flight::map_store::MapStoreError| {
            SitlError::Setup(format!("compacting the map between the flights: {e}"))
        };
        let mut store = MapStore::open_header(&self.file, true).map_err(failed)?;
        let r = store
            .compact(self.rule, self.join_loops, true)
            .map_err(failed)?;
        print(&format!(
            "replay: map compacted, {} keyframes -> {}, {} bytes -> {}",
            r.keyframes_before, r.keyframes_after, r.file_bytes_before, r.file_bytes_after
        ));
        Ok(())
    }
}

/// The replay's flight controller.
enum Peer {
    Standin(super::harness::Guard),
    Px4(Px4Peer),
}

/// Publishes the flight: every VIO sample, and a keyframe every `replay.keyframe_every`
/// frames. Deterministic mode waits for the daemon to handle each message; real-time mode
/// paces on the recording's clock. In a `restart` kidnap nothing is published: the daemon
/// is stopped at its start and another started at its end.
#[allow(clippy::too_many_arguments)]
fn publish_flight(
    mission: &Mission,
    seq: &Sequence,
    vio: &[VioPose],
    options: &ReplayOptions,
    ports: &mut ReplayPorts,
    daemon: &mut DaemonWatch,
    (params_file, trajectory_csv): (&Path, &Path),
    compaction: &MapCompaction,
    print: &mut dyn FnMut(&str),
) -> Result<Flown, SitlError> {
    let (w, h) = ports.image_size;
    let t_first = seq.frames[0].t_ns;
    let flight_s = (seq.frames[seq.frames.len() - 1].t_ns - t_first) as f64 * 1e-9;
    let every = mission.replay.keyframe_every as usize;
    let mut samples = Vec::with_capacity(vio.len());
    let mut sent_kf = 0u64;
    // Counts of the daemon running now, the poses sent by those before it, and their
    // summaries; `off`: between a restart kidnap's start and end.
    let (mut daemon_vio, mut daemon_kf, mut poses_before) = (0u64, 0u64, 0u64);
    let mut earlier = Vec::new();
    let mut off = false;
    // The map is compacted while relocd is off (a `compact_map` kidnap).
    let mut compact_next = false;
    // Paced lockstep (the PX4 model): each VIO sample waits for the daemon, keyframes do not.
    let background_keyframes = options.paced() && !options.realtime;
    let mut held: Option<(StereoImages, VioPose)> = None;
    let imu_from_flu = flu_from_imu().inverse();
    let (started, schedule_origin_wall_ns) = (Instant::now(), wall_ns());
    let mut last_line = Instant::now();
    let decoded = decode_ahead(
        seq.frames
            .iter()
            .zip(vio)
            .step_by(every)
            .map(|(f, v)| (f.clone(), v.kidnapped))
            .collect(),
        w,
        h,
    );
    for (i, (frame, v)) in seq.frames.iter().zip(vio).enumerate() {
        let keyframe = i % every == 0;
        let t_s = (frame.t_ns - t_first) as f64 * 1e-9;
        let restarting = mission
            .kidnaps
            .iter()
            .find(|k| k.restart && t_s >= k.start_s && t_s < k.end_s);
        if let Some(kidnap) = restarting {
            if keyframe {
                // The decoder runs ahead over every keyframe frame; keep it in step.
                let _ = decoded.recv();
            }
            if !off {
                publish_held(
                    &mut held,
                    daemon,
                    ports,
                    (w, h),
                    (&mut sent_kf, &mut daemon_kf),
                )?;
                daemon.wait_for(
                    |p| p.keyframes_handled >= daemon_kf,
                    DRAIN_TIMEOUT,
                    "the keyframes before a restart",
                )?;
                std::thread::sleep(LINK_FLUSH);
                poses_before += daemon.latest.poses_sent;
                print(&format!(
                    "replay: {t_s:.1} s: daemon stopped (restart kidnap)"
                ));
                compact_next = kidnap.compact_map;
                off = true;
            }
            continue;
        }
        if off {
            let run = earlier.len() + 1;
            // Replaced before the new daemon subscribes (it runs from the new flight's first
            // sample, like any daemon started with its VIO).
            ports.reopen()?;
            let between = || {
                if compact_next {
                    compaction.run(&mut *print)?;
                }
                Ok(())
            };
            earlier.push(daemon.restart(options, (params_file, trajectory_csv), run, between)?);
            print(&format!("replay: {t_s:.1} s: daemon started again"));
            (daemon_vio, daemon_kf, off) = (0, 0, false);
        }
        // Paced replays keep to the wall clock, and so to each other; a lockstep one waits on
        // the fleet's clock.
        if let Some(seat) = &options.fleet {
            seat.at(t_s, !options.paced(), &mut || daemon.poll().map(|_| ()))?;
        }
        if options.paced() {
            let due = Duration::from_nanos((frame.t_ns - t_first).max(0) as u64);
            if let Some(wait) = due.checked_sub(started.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        let published_ns = wall_ns();
        ports
            .vio
            .loan_uninit()
            .map_err(ipc::port_err("VIO loan", &ports.vio_service))?
            .write_payload(vio_sample(v))
            .send()
            .map_err(ipc::port_err("VIO send", &ports.vio_service))?;
        ports.wakers[0].wake();
        daemon_vio += 1;
        samples.push(PublishedSample {
            t_ns: frame.t_ns,
            wall_ns: published_ns,
            vio: v.clone(),
            truth_from_body: frame.truth_imu * imu_from_flu,
            keyframe,
            pose_index: None,
        });
        if !options.realtime {
            let before = daemon.latest.poses_sent;
            daemon.wait_for(
                |p| p.vio_handled >= daemon_vio,
                STEP_TIMEOUT,
                "a VIO sample",
            )?;
            if daemon.latest.poses_sent > before
                && let Some(s) = samples.last_mut()
            {
                s.pose_index = Some(poses_before + daemon.latest.poses_sent);
            }
        }
        if keyframe {
            let images = decoded
                .recv()
                .map_err(|_| SitlError::Setup("the image decoder stopped".to_string()))??;
            if background_keyframes {
                // The VIO goes on while the daemon works on a keyframe; a keyframe due while
                // the one before is still being handled waits for it, and the VIO waits only
                // when a third comes due.
                publish_held(
                    &mut held,
                    daemon,
                    ports,
                    (w, h),
                    (&mut sent_kf, &mut daemon_kf),
                )?;
                held = Some((images, v.clone()));
            } else {
                publish_keyframe(ports, images, v, w, h)?;
                sent_kf += 1;
                daemon_kf += 1;
                if !options.realtime {
                    daemon.wait_for(
                        |p| p.keyframes_handled >= daemon_kf,
                        STEP_TIMEOUT,
                        "a keyframe",
                    )?;
                }
            }
        }
        if daemon.latest.keyframes_handled >= daemon_kf
            && let Some((images, v)) = held.take()
        {
            publish_keyframe(ports, images, &v, w, h)?;
            sent_kf += 1;
            daemon_kf += 1;
        }
        if last_line.elapsed() >= PROGRESS_LINE_PERIOD {
            last_line = Instant::now();
            let t = (frame.t_ns - t_first) as f64 * 1e-9;
            print(&format!(
                "replay: {t:.1} of {flight_s:.1} s flown, {sent_kf} keyframes, {:.1}x real time",
                t / started.elapsed().as_secs_f64().max(1e-9)
            ));
        } else if options.realtime {
            daemon.poll()?;
        }
    }
    publish_held(
        &mut held,
        daemon,
        ports,
        (w, h),
        (&mut sent_kf, &mut daemon_kf),
    )?;
    Ok(Flown {
        samples,
        keyframes: sent_kf,
        last_daemon_keyframes: daemon_kf,
        earlier,
        schedule_origin: started,
        schedule_origin_wall_ns,
    })
}

fn vio_sample(v: &VioPose) -> VioSample {
    let p = v.world_from_body.translation.vector;
    let q = v.world_from_body.rotation.coords;
    VioSample {
        timestamp_ns: v.t_ns as u64,
        session_id: v.session,
        tracked_features: v.tracked_features,
        position_world_m: [p.x, p.y, p.z],
        orientation_world_body_xyzw: [q.x, q.y, q.z, q.w],
        velocity_world_mps: [
            v.velocity_world_mps.x,
            v.velocity_world_mps.y,
            v.velocity_world_mps.z,
        ],
        // 1 cm and 0.5 deg standard deviations: what a tracking stereo VIO reports.
        pose_covariance_diag: [1e-4, 1e-4, 1e-4, 7.6e-5, 7.6e-5, 7.6e-5],
    }
}

fn image_size(path: &Path) -> Result<(usize, usize), SitlError> {
    let image = read_mono8(path)?;
    Ok((image.width as usize, image.height as usize))
}

type KeyframePublisher = iceoryx2::port::publisher::Publisher<Service, [u8], KeyframeHeader>;

/// Decoded stereo images of a keyframe.
type StereoImages = (Vec<u8>, Vec<u8>);

/// The keyframes' images, decoded by a thread that runs ahead of the publishing loop (PNG
/// decoding would otherwise sit on the replay's critical path).
fn decode_ahead(
    frames: Vec<(Frame, bool)>,
    w: usize,
    h: usize,
) -> std::sync::mpsc::Receiver<Result<StereoImages, SitlError>> {
    /// Keyframes decoded ahead: enough to hide the decoding, a few MB of memory.
    const AHEAD: usize = 4;
    let (tx, rx) = std::sync::mpsc::sync_channel(AHEAD);
    std::thread::spawn(move || {
        for (frame, kidnapped) in frames {
            if tx.send(stereo_images(&frame, kidnapped, w, h)).is_err() {
                break;
            }
        }
    });
    rx
}

fn stereo_images(
    frame: &Frame,
    kidnapped: bool,
    w: usize,
    h: usize,
) -> Result<StereoImages, SitlError> {
    // A blocked camera gives black images.
    Ok(if kidnapped {
        (vec![0u8; w * h], vec![0u8; w * h])
    } else {
        let (l, r) = (read_mono8(&frame.left)?, read_mono8(&frame.right)?);
        let size = (w as u32, h as u32);
        if (l.width, l.height) != size || (r.width, r.height) != size {
            return Err(SitlError::Setup(format!(
                "{}: stereo images must all be {w}x{h}",
                frame.left.display()
            )));
        }
        (l.data, r.data)
    })
}

/// Publishes the keyframe held back in a paced replay (if any) once the daemon has handled the
/// one before it, counting it as sent.
fn publish_held(
    held: &mut Option<(StereoImages, VioPose)>,
    daemon: &mut DaemonWatch,
    ports: &ReplayPorts,
    (w, h): (usize, usize),
    (sent_kf, daemon_kf): (&mut u64, &mut u64),
) -> Result<(), SitlError> {
    let Some((images, v)) = held.take() else {
        return Ok(());
    };
    let handled = *daemon_kf;
    daemon.wait_for(
        |p| p.keyframes_handled >= handled,
        STEP_TIMEOUT,
        "a keyframe",
    )?;
    publish_keyframe(ports, images, &v, w, h)?;
    *sent_kf += 1;
    *daemon_kf += 1;
    Ok(())
}

fn publish_keyframe(
    ports: &ReplayPorts,
    (left, right): StereoImages,
    v: &VioPose,
    w: usize,
    h: usize,
) -> Result<(), SitlError> {
    let p = v.world_from_body.translation.vector;
    let q = v.world_from_body.rotation.coords;
    let mut sample = ports
        .keyframes
        .loan_slice_uninit(2 * w * h)
        .map_err(ipc::port_err("keyframe loan", &ports.keyframe_service))?;
    *sample.user_header_mut() = KeyframeHeader {
        timestamp_ns: v.t_ns as u64,
        session_id: v.session,
        width: w as u32,
        height: h as u32,
        stride_bytes: w as u32,
        pixel_format: PIXEL_FORMAT_MONO8,
        tracked_features: v.tracked_features,
        position_world_m: [p.x, p.y, p.z],
        orientation_world_body_xyzw: [q.x, q.y, q.z, q.w],
    };
    sample
        .write_from_fn(|i| if i < w * h { left[i] } else { right[i - w * h] })
        .send()
        .map_err(ipc::port_err("keyframe send", &ports.keyframe_service))?;
    ports.wakers[1].wake();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missions_parameter_paths_are_taken_from_its_folder() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("m.yaml");
        std::fs::write(
            &file,
            "name: m\ndataset: seq\nparams:\n  mavlink:\n    signing_key_file: keys/link.hex\n",
        )
        .unwrap();
        let mission = Mission::load(&file).unwrap();
        let p = mission_params(&mission).unwrap();
        assert_eq!(
            Path::new(&p.mavlink.signing_key_file),
            std::path::absolute(dir.path())
                .unwrap()
                .join("keys/link.hex")
        );
    }
}
