//! A reference VIO publisher: what a VIO node does to feed relocd over iceoryx2 (loan, write in
//! place, send). It flies a horizontal circle of radius 2 m at 1 m height, facing along the
//! path, and is used by the tests as the "other process".
//!
//! Usage: vio_publisher SERVICE COUNT RATE_HZ [SESSION_ID]

use std::time::Duration;

use relocd_core::ipc::{self, VioSample};

/// The sample the publisher sends as its `i`-th, so a receiver can check every field.
pub fn circle_sample(i: u64, rate_hz: f64, session_id: u32) -> VioSample {
    let t = i as f64 / rate_hz;
    let (radius_m, omega) = (2.0, 0.5);
    let a = omega * t;
    let yaw = a + std::f64::consts::FRAC_PI_2;
    VioSample {
        timestamp_ns: 1_000_000_000 + (t * 1e9).round() as u64,
        session_id,
        tracked_features: 150,
        position_world_m: [radius_m * a.cos(), radius_m * a.sin(), 1.0],
        orientation_world_body_xyzw: [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()],
        velocity_world_mps: [-radius_m * omega * a.sin(), radius_m * omega * a.cos(), 0.0],
        pose_covariance_diag: [f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0],
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 4 {
        return Err("usage: vio_publisher SERVICE COUNT RATE_HZ [SESSION_ID]".into());
    }
    let (service, count, rate_hz) = (&args[1], args[2].parse::<u64>()?, args[3].parse::<f64>()?);
    let session_id = args
        .get(4)
        .map(|s| s.parse::<u32>())
        .transpose()?
        .unwrap_or(1);
    let node = ipc::node()?;
    let publisher = ipc::vio_service(&node, service)?
        .publisher_builder()
        .create()?;
    // Optional: notifying after each send wakes the daemon at once instead of at its next poll.
    let waker = ipc::Waker::new(&node, service)?;
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    for i in 0..count {
        let sample = publisher.loan_uninit()?;
        sample
            .write_payload(circle_sample(i, rate_hz, session_id))
            .send()?;
        waker.wake();
        std::thread::sleep(period);
    }
    // Give slow subscribers a moment before this node's resources go away.
    std::thread::sleep(Duration::from_millis(200));
    Ok(())
}
