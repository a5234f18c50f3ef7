//! The replay's ROS 2 route (`relocd sitl MISSION --input ros2`): the mission's VIO and
//! stereo images go out as ROS 2 messages from an independent DDS implementation (Cyclone DDS,
//! `sitl/ros2_publisher.py`), through a real `relocd bridge ros2` child, into the daemon.
//!
//! The publisher is a ROS VIO as those stacks behave: odometry of its IMU frame (so the
//! bridge's `ros2.body_*` extrinsic is exercised), nothing while it has lost track, and a new
//! frame after it re-initialises; the camera keeps publishing, black while blocked. DDS has no
//! lockstep, so this route is always paced in real time.
//!
//! Both sides stay on loopback unicast: the bridge on 127.0.0.1 without multicast, the
//! publisher with the Cyclone DDS configuration of [`cyclonedds_config`].

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use super::error::SitlError;
use super::flight::flu_from_imu;
use super::harness::{
    DRAIN_TIMEOUT, DaemonWatch, Flown, Guard, PROGRESS_LINE_PERIOD, PublishedSample, ReplayOptions,
    signal, wall_ns,
};
use super::sequence::Sequence;
use super::vio_sim::VioPose;
use relocd_core::mission::Mission;
use relocd_core::params::Params;
use relocd_flight::ros2::bridge::BridgeCounters;

/// Cyclone DDS confined to loopback unicast: the `lo` interface, multicast off, the local
/// host as the only peer (what these machines allow; see docs/ros2.md for a vehicle network).
pub fn cyclonedds_config() -> &'static str {
    concat!(
        "<CycloneDDS><Domain id=\"any\"><General>",
        "<Interfaces><NetworkInterface name=\"lo\"/></Interfaces>",
        "<AllowMulticast>false</AllowMulticast></General>",
        "<Discovery><ParticipantIndex>auto</ParticipantIndex>",
        "<Peers><Peer address=\"127.0.0.1\"/></Peers></Discovery>",
        "</Domain></CycloneDDS>"
    )
}

/// Sets the bridge's parameters for this replay: topics of its own (replays beside each other
/// do not mix), a domain from the process id, loopback unicast, and the IMU extrinsic.
pub fn configure(mission: &Mission, params: &mut Params, service: &str) -> Result<(), SitlError> {
    if mission.kidnaps.iter().any(|k| k.restart) {
        return Err(SitlError::Setup(
            "restart kidnaps are replayed on the iceoryx2 input only (--input iceoryx2)".into(),
        ));
    }
    let r = &mut params.ros2;
    let prefix = format!("/{}", service.replace(['/', '-', '.'], "_"));
    r.odometry_topic = format!("{prefix}/odom");
    r.left_image_topic = format!("{prefix}/left/image_raw");
    r.right_image_topic = format!("{prefix}/right/image_raw");
    r.domain_id = 1 + std::process::id() % 200;
    r.interface_address = "127.0.0.1".into();
    r.allow_multicast = false;
    // The publisher's child frame is the EuRoC IMU; place it in the FLU body.
    let flu_from_imu = flu_from_imu();
    let (roll, pitch, yaw) = flu_from_imu.rotation.euler_angles();
    (r.body_roll_deg, r.body_pitch_deg, r.body_yaw_deg) =
        (roll.to_degrees(), pitch.to_degrees(), yaw.to_degrees());
    let back = relocd_flight::ros2::bridge::BridgeConfig::from_params(r)
        .child_from_body
        .inverse();
    if back.rotation.angle_to(&flu_from_imu.rotation) > 1e-9 {
        return Err(SitlError::Setup(
            "the IMU-to-FLU rotation does not survive its Euler angles".to_string(),
        ));
    }
    Ok(())
}

/// One feed row per frame for the publisher: the IMU frame's pose and velocity (IMU frame).
fn write_feed(file: &Path, seq: &Sequence, vio: &[VioPose]) -> Result<(), SitlError> {
    let body_from_imu = flu_from_imu();
    let mut text = String::from(
        "# t_ns, odometry, position xyz (m), orientation xyzw (world from imu), velocity xyz (m/s, imu), left, right, black\n",
    );
    for (f, v) in seq.frames.iter().zip(vio) {
        let world_from_imu = v.world_from_body * body_from_imu;
        let p = world_from_imu.translation.vector;
        let q = world_from_imu.rotation.coords;
        let vel = world_from_imu.rotation.inverse() * v.velocity_world_mps;
        let abs = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
        text.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            f.t_ns,
            u8::from(!v.kidnapped),
            p.x,
            p.y,
            p.z,
            q.x,
            q.y,
            q.z,
            q.w,
            vel.x,
            vel.y,
            vel.z,
            abs(&f.left).display(),
            abs(&f.right).display(),
            u8::from(v.kidnapped)
        ));
    }
    std::fs::write(file, text).map_err(|e| SitlError::Io {
        what: "writing",
        path: file.to_path_buf(),
        source: e,
    })
}

fn log_file(out: &Path, name: &str) -> Result<std::fs::File, SitlError> {
    let path = out.join(name);
    std::fs::File::create(&path).map_err(|e| SitlError::Io {
        what: "creating",
        path,
        source: e,
    })
}

/// Flies the mission through the bridge: starts it and the publisher, waits for the
/// publisher to finish, stops the bridge (its counters say what the daemon must have handled)
/// and waits for the daemon to handle it.
pub(super) fn fly(
    params: &Params,
    seq: &Sequence,
    vio: &[VioPose],
    options: &ReplayOptions,
    params_file: &Path,
    daemon: &mut DaemonWatch,
    print: &mut dyn FnMut(&str),
) -> Result<Flown, SitlError> {
    let out = &options.out;
    let feed = out.join("ros2_feed.csv");
    let published = out.join("ros2_published.csv");
    write_feed(&feed, seq, vio)?;
    // The FLU body's truth at every frame, beside the feed: what a bag made from the feed is
    // compared with (`relocd sitl --bag ... --ground-truth`).
    let imu_from_flu = flu_from_imu().inverse();
    let truth: Vec<relocd_core::trajectory::StampedPose> = seq
        .frames
        .iter()
        .map(|f| relocd_core::trajectory::StampedPose {
            t_ns: f.t_ns,
            world_from_body: f.truth_imu * imu_from_flu,
        })
        .collect();
    relocd_core::trajectory::write_tum(&out.join("ros2_truth.tum"), &truth)?;
    let cyclone = out.join("cyclonedds.xml");
    std::fs::write(&cyclone, cyclonedds_config()).map_err(|e| SitlError::Io {
        what: "writing",
        path: cyclone.clone(),
        source: e,
    })?;
    let mut bridge = Guard(Some(
        Command::new(&options.daemon_bin)
            .args(["bridge", "ros2", "--params"])
            .arg(params_file)
            .env(
                "RUST_LOG",
                std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()),
            )
            .stdout(Stdio::piped())
            .stderr(log_file(out, "bridge.log")?)
            .spawn()
            .map_err(|e| SitlError::Io {
                what: "starting the bridge",
                path: options.daemon_bin.clone(),
                source: e,
            })?,
    ));
    let script = options.standin.with_file_name("ros2_publisher.py");
    let r = &params.ros2;
    let mut publisher = Guard(Some(
        Command::new(&options.python)
            .arg(&script)
            .arg(&feed)
            .arg("--published")
            .arg(&published)
            .args(["--odometry", &r.odometry_topic])
            .args(["--left", &r.left_image_topic])
            .args(["--right", &r.right_image_topic])
            .args(["--domain", &r.domain_id.to_string()])
            .env("CYCLONEDDS_URI", format!("file://{}", cyclone.display()))
            .stdout(log_file(out, "ros2_publisher.log")?)
            .stderr(log_file(out, "ros2_publisher.err")?)
            .spawn()
            .map_err(|e| SitlError::Io {
                what: "starting the ROS 2 publisher",
                path: script.clone(),
                source: e,
            })?,
    ));
    let (started, schedule_origin_wall_ns) = (Instant::now(), wall_ns());
    let mut last_line = Instant::now();
    loop {
        daemon.poll()?;
        if let Some(c) = &mut bridge.0
            && let Ok(Some(status)) = c.try_wait()
        {
            return Err(SitlError::Daemon(format!(
                "the bridge exited early ({status}); see {}",
                out.join("bridge.log").display()
            )));
        }
        if let Some(c) = &mut publisher.0
            && let Ok(Some(status)) = c.try_wait()
        {
            if !status.success() {
                return Err(SitlError::Setup(format!(
                    "the ROS 2 publisher {} failed ({status}; is cyclonedds in {}? run ./setup.sh); see {}",
                    script.display(),
                    options.python.display(),
                    out.join("ros2_publisher.err").display()
                )));
            }
            break;
        }
        if last_line.elapsed() >= PROGRESS_LINE_PERIOD {
            last_line = Instant::now();
            print(&format!(
                "replay (ROS 2): {:.0} s, daemon handled {} VIO samples and {} keyframes",
                started.elapsed().as_secs_f64(),
                daemon.latest.vio_handled,
                daemon.latest.keyframes_handled
            ));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    publisher.0 = None;
    // What is in flight reaches the bridge and the daemon, then the bridge stops and says
    // what it sent.
    std::thread::sleep(Duration::from_millis(500));
    let counters = stop_bridge(&mut bridge)?;
    print(&format!(
        "replay (ROS 2): bridge sent {} VIO samples ({} sessions) and {} keyframes",
        counters.vio_samples_published, counters.sessions, counters.keyframes_published
    ));
    daemon.wait_for(
        |p| {
            p.vio_handled >= counters.vio_samples_published
                && p.keyframes_handled >= counters.keyframes_published
        },
        DRAIN_TIMEOUT,
        "what the bridge sent",
    )?;
    let walls = std::fs::read_to_string(&published).map_err(|e| SitlError::Io {
        what: "reading",
        path: published.clone(),
        source: e,
    })?;
    let walls: Vec<i64> = walls
        .lines()
        .filter_map(|l| l.split(',').nth(1)?.trim().parse().ok())
        .collect();
    if walls.len() != seq.frames.len() {
        return Err(SitlError::Setup(format!(
            "{}: {} rows, the feed has {}",
            published.display(),
            walls.len(),
            seq.frames.len()
        )));
    }
    let imu_from_flu = flu_from_imu().inverse();
    let samples = seq
        .frames
        .iter()
        .zip(vio)
        .zip(walls)
        .map(|((f, v), wall_ns)| PublishedSample {
            t_ns: f.t_ns,
            wall_ns,
            vio: v.clone(),
            truth_from_body: f.truth_imu * imu_from_flu,
            keyframe: false,
            pose_index: None,
        })
        .collect();
    Ok(Flown {
        samples,
        keyframes: counters.keyframes_published,
        last_daemon_keyframes: counters.keyframes_published,
        earlier: Vec::new(),
        schedule_origin: started,
        schedule_origin_wall_ns,
    })
}

/// SIGTERM to the bridge; its counters are the JSON line it prints last.
fn stop_bridge(bridge: &mut Guard) -> Result<BridgeCounters, SitlError> {
    let mut child = bridge
        .0
        .take()
        .ok_or_else(|| SitlError::Daemon("the bridge was already stopped".into()))?;
    signal(&child, "TERM");
    let mut stdout = String::new();
    if let Some(mut s) = child.stdout.take() {
        let _ = s.read_to_string(&mut stdout);
    }
    let status = child
        .wait()
        .map_err(|e| SitlError::Daemon(format!("waiting for the bridge: {e}")))?;
    if !status.success() {
        return Err(SitlError::Daemon(format!(
            "the bridge failed on shutdown ({status})"
        )));
    }
    stdout
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .ok_or_else(|| SitlError::Daemon("the bridge printed no counters on shutdown".into()))
}
