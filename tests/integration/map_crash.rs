//! Crash safety of the map file (#18): the real daemon, fed real EuRoC stereo keyframes over
//! iceoryx2, is killed with SIGKILL at 24 moments spread over its first seconds while it writes. After every kill the
//! map must open, pass its integrity check and checksums, and hold every keyframe the daemon
//! had handled more than a second before the kill. Each new daemon loads the map the killed
//! one left and adds to it. A damaged map is refused, or set aside, and never written.

use crate::common;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use common::link_rig::{Daemon, sample, service_name};
use relocd_core::ipc::{self, KeyframeHeader, PIXEL_FORMAT_MONO8};
use relocd_flight::map_store::MapStore;
use relocd_tools::bench::io::{StereoFrame, stereo_frames};

fn micro() -> Option<PathBuf> {
    let Some(shared) = common::shared_data() else {
        common::skip_without_shared("the map crash tests (real EuRoC keyframes)");
        return None;
    };
    Some(shared.join("euroc/V1_01_easy_micro/mav0"))
}

fn write_params(dir: &Path, service: &str, mav0: &Path, map: &Path, extra: &str) -> PathBuf {
    let path = dir.join("params.yaml");
    let port = common::free_port();
    let yaml = format!(
        "ipc:\n  vio_service: \"{service}/vio\"\n  keyframe_service: \"{service}/kf\"\n  progress_service: \"{service}/progress\"\n\
         camera:\n  calibration: \"{}\"\nmap:\n  path: \"{}\"\n  batch_s: 0.5\n{extra}\
         mavlink:\n  connection: \"udpout:127.0.0.1:{port}\"\n",
        mav0.display(),
        map.display()
    );
    std::fs::write(&path, yaml).expect("write params");
    path
}

/// Publishes VIO samples at 20 Hz and a keyframe at every fifth until `stop`; the VIO clock
/// continues from `*clock` (one VIO session over all daemons, as one long flight).
fn feed(
    service: String,
    frames: Arc<Vec<StereoFrame>>,
    clock: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let node = ipc::node().expect("node");
        let vio = ipc::vio_service(&node, &format!("{service}/vio"))
            .expect("service")
            .publisher_builder()
            .create()
            .expect("publisher");
        let (w, h) = (frames[0].2 as usize, frames[0].3 as usize);
        let kf = ipc::keyframe_service(&node, &format!("{service}/kf"))
            .expect("service")
            .publisher_builder()
            .initial_max_slice_len(2 * w * h)
            .create()
            .expect("keyframe publisher");
        while !stop.load(Ordering::Relaxed) {
            let i = clock.fetch_add(1, Ordering::Relaxed);
            // A slow walk along x, so that keyframes are distinct places in one world.
            let s = sample(i, 1, [i as f64 * 0.01, 0.0, 1.0]);
            vio.loan_uninit()
                .expect("loan")
                .write_payload(s)
                .send()
                .expect("send");
            if i.is_multiple_of(5) {
                let (l, r, _, _) = &frames[(i as usize / 5) % frames.len()];
                let mut k = kf.loan_slice_uninit(2 * w * h).expect("loan");
                *k.user_header_mut() = KeyframeHeader {
                    timestamp_ns: s.timestamp_ns,
                    session_id: 1,
                    width: w as u32,
                    height: h as u32,
                    stride_bytes: w as u32,
                    pixel_format: PIXEL_FORMAT_MONO8,
                    tracked_features: s.tracked_features,
                    position_world_m: s.position_world_m,
                    orientation_world_body_xyzw: s.orientation_world_body_xyzw,
                };
                k.write_from_fn(|j| if j < w * h { l[j] } else { r[j - w * h] })
                    .send()
                    .expect("send keyframe");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    })
}

/// The daemon's progress, sampled with the time it was read.
fn watch_progress(
    service: &str,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<Vec<(Instant, u64)>> {
    let service = service.to_string();
    std::thread::spawn(move || {
        let node = ipc::node().expect("node");
        let sub = ipc::progress_service(&node, &format!("{service}/progress"))
            .expect("service")
            .subscriber_builder()
            .create()
            .expect("subscriber");
        let mut seen = Vec::new();
        while !stop.load(Ordering::Relaxed) {
            while let Ok(Some(p)) = sub.receive() {
                seen.push((Instant::now(), p.payload().keyframes_handled));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        seen
    })
}

fn stored_keyframes(map: &Path) -> Vec<u64> {
    let m = MapStore::open_read_only(map).expect("the map opens and passes its integrity check");
    m.keyframes()
        .expect("every keyframe matches its checksum")
        .iter()
        .map(|k| k.id)
        .collect()
}

#[test]
fn sigkill_at_random_moments_never_corrupts_the_map_or_loses_more_than_a_second() {
    let Some(mav0) = micro() else { return };
    let _cpu = common::cpu(0.6);
    let frames = Arc::new(stereo_frames(&mav0).expect("the micro sequence's frames"));
    let dir = tempfile::tempdir().expect("tmp");
    let map = dir.path().join("map.relocd");
    let service = service_name("map-crash");
    // Every keyframe handled is stored (no admission rule), so the file can be held to the
    // daemon's progress.
    let params = write_params(dir.path(), &service, &mav0, &map, "  admission: all\n");
    let clock = Arc::new(AtomicU64::new(0));
    // Deterministic "random" kill moments, 1.2 to 3.2 s after the daemon reports running.
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % 2000) as f64 / 1000.0 + 1.2
    };
    let mut total_before = 0usize;
    let mut rounds_with_writes = 0;
    let kills = 24;
    for round in 0..kills {
        let mut daemon = Daemon::start(&params);
        let stop = Arc::new(AtomicBool::new(false));
        let progress = watch_progress(&service, stop.clone());
        let feeder = feed(service.clone(), frames.clone(), clock.clone(), stop.clone());
        let wait_s = next();
        std::thread::sleep(Duration::from_secs_f64(wait_s));
        let killed_at = Instant::now();
        daemon.child.kill().expect("SIGKILL");
        let _ = daemon.child.wait();
        stop.store(true, Ordering::Relaxed);
        let _ = feeder.join();
        let seen = progress.join().expect("progress");
        // Keyframes handled by this daemon a second or more before the kill.
        let handled_before = seen
            .iter()
            .filter(|(t, _)| killed_at.duration_since(*t) >= Duration::from_secs(1))
            .map(|(_, n)| *n as usize)
            .max()
            .unwrap_or(0);
        let ids = stored_keyframes(&map);
        let added = ids.len() - total_before;
        eprintln!(
            "kill {round}: after {wait_s:.2} s, {handled_before} keyframes handled a second before, {added} stored"
        );
        assert!(
            added >= handled_before,
            "kill {round}: {added} keyframes stored, but {handled_before} were handled a second before the kill"
        );
        let mut sorted = ids.clone();
        sorted.dedup();
        assert_eq!(
            sorted.len(),
            ids.len(),
            "kill {round}: duplicate keyframe ids"
        );
        total_before = ids.len();
        if handled_before > 0 {
            rounds_with_writes += 1;
        }
    }
    // Most kills must land while earlier keyframes were already written, or the test says
    // nothing.
    assert!(
        rounds_with_writes >= kills / 2,
        "{rounds_with_writes} of {kills} kills"
    );
    assert!(
        total_before > kills,
        "the daemons wrote only {total_before} keyframes"
    );
    let check = std::process::Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(["map", "check", map.to_str().expect("path")])
        .output()
        .expect("map check");
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
}

#[test]
fn a_damaged_map_stops_the_daemon_or_is_set_aside_and_never_written() {
    let Some(mav0) = micro() else { return };
    let _cpu = common::cpu(0.6);
    let frames = Arc::new(stereo_frames(&mav0).expect("the micro sequence's frames"));
    let dir = tempfile::tempdir().expect("tmp");
    let map = dir.path().join("map.relocd");
    let service = service_name("map-damaged");
    // A good map of a few keyframes, shut down cleanly.
    let params = write_params(dir.path(), &service, &mav0, &map, "");
    let daemon = Daemon::start(&params);
    let stop = Arc::new(AtomicBool::new(false));
    let clock = Arc::new(AtomicU64::new(0));
    let feeder = feed(service.clone(), frames.clone(), clock.clone(), stop.clone());
    std::thread::sleep(Duration::from_secs(3));
    stop.store(true, Ordering::Relaxed);
    let _ = feeder.join();
    let summary = daemon.stop();
    assert!(
        summary["stages"]["map"]["keyframes_written"]
            .as_u64()
            .unwrap_or(0)
            >= 3,
        "{summary}"
    );
    let good = std::fs::read(&map).expect("map");

    for (name, bytes) in [
        ("truncated", good[..good.len() / 3].to_vec()),
        ("bit-flipped", {
            // Inside the keyframes' pages, wherever their BLOBs or b-tree cells lie.
            let mut b = good.clone();
            for at in [b.len() / 2, b.len() * 3 / 4] {
                b[at] ^= 0x10;
            }
            b
        }),
    ] {
        let broken = dir.path().join(format!("{name}.relocd"));
        std::fs::write(&broken, &bytes).expect("write");
        // map.on_corrupt: stop (the default): relocd refuses to run and names the file.
        let sub = dir.path().join(format!("{name}-stop"));
        std::fs::create_dir_all(&sub).expect("dir");
        let p = write_params(&sub, &format!("{service}-{name}"), &mav0, &broken, "");
        let state = sub.join("state");
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_relocd"))
            .args(["run", "--params", p.to_str().expect("path"), "--state-dir"])
            .arg(&state)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("relocd");
        // A bit flip inside a keyframe is found when the map thread reads it, so feed it.
        let stop = Arc::new(AtomicBool::new(false));
        let feeder = feed(
            format!("{service}-{name}"),
            frames.clone(),
            clock.clone(),
            stop.clone(),
        );
        let started = Instant::now();
        while child.try_wait().expect("wait").is_none()
            && started.elapsed() < Duration::from_secs(20)
        {
            std::thread::sleep(Duration::from_millis(50));
        }
        stop.store(true, Ordering::Relaxed);
        let _ = feeder.join();
        let _ = child.kill();
        let out = child.wait_with_output().expect("output");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name}: relocd ran on a damaged map");
        assert!(
            stderr.contains(&broken.display().to_string()) && stderr.contains("on_corrupt"),
            "{name}: the error names the file and the parameter: {stderr}"
        );
        assert_eq!(
            std::fs::read(&broken).expect("read"),
            bytes,
            "{name}: file modified"
        );

        // map.on_corrupt: fresh: relocd runs, leaves the file alone and starts a map beside it.
        let sub = dir.path().join(format!("{name}-fresh"));
        std::fs::create_dir_all(&sub).expect("dir");
        let copy = sub.join("map.relocd");
        std::fs::write(&copy, &bytes).expect("write");
        let svc = format!("{service}-{name}-fresh");
        let p = write_params(&sub, &svc, &mav0, &copy, "  on_corrupt: fresh\n");
        let daemon = Daemon::start(&p);
        let stop = Arc::new(AtomicBool::new(false));
        let feeder = feed(svc, frames.clone(), clock.clone(), stop.clone());
        std::thread::sleep(Duration::from_secs(3));
        stop.store(true, Ordering::Relaxed);
        let _ = feeder.join();
        let summary = daemon.stop();
        assert_eq!(
            std::fs::read(&copy).expect("read"),
            bytes,
            "{name}: file modified"
        );
        let fresh: Vec<PathBuf> = std::fs::read_dir(&sub)
            .expect("dir")
            .map(|e| e.expect("entry").path())
            .filter(|p| {
                p.to_string_lossy().contains(".fresh-")
                    && p.extension().is_some_and(|e| e == "relocd")
            })
            .collect();
        assert_eq!(fresh.len(), 1, "{name}: one fresh map beside: {fresh:?}");
        assert!(
            !stored_keyframes(&fresh[0]).is_empty(),
            "{name}: the fresh map holds this run's keyframes ({summary})"
        );
    }
}
