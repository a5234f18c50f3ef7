//! The SITL's PX4 model on its own: a MAVLink sender on loopback that answers the model's
//! TIMESYNC requests with its clock and sends poses stamped two ways, for as long as PX4's
//! timesync takes to converge (500 replies at 10 Hz).
//!
//! Stamped in its own clock (relocd's rule since #36), a pose lands at its arrival in the
//! autopilot's clock. Stamped in the autopilot's clock (relocd's rule before: its own estimate
//! of the offset added), it lands the clocks' offset (1,000 s) late, and EKF2 fuses none of
//! those once PX4's timesync has converged.

use std::net::UdpSocket;
use std::time::{Duration, Instant};

use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use nalgebra::Isometry3;
use relocd_tools::sitl::autopilot::ekf::{self, EkfSettings};
use relocd_tools::sitl::autopilot::imu::{self, ImuNoise, SmoothTruth};
use relocd_tools::sitl::autopilot::px4_receiver::EvNoise;
use relocd_tools::sitl::autopilot::{EvArrival, Px4Peer, UPTIME_AT_START_US};

use crate::common;

/// x of the poses stamped in the sender's clock, and of those stamped in the autopilot's.
const OWN_X: f32 = 1.0;
const AUTOPILOT_X: f32 = 2.0;

fn send(socket: &UdpSocket, seq: &mut u8, msg: &MavMessage) {
    let mut buf = Vec::new();
    let header = MavHeader {
        system_id: 1,
        component_id: 197,
        sequence: *seq,
    };
    *seq = seq.wrapping_add(1);
    mavlink::write_v2_msg(&mut buf, header, msg).expect("encode");
    socket.send(&buf).expect("send");
}

fn vpe(usec: u64, x: f32) -> MavMessage {
    let mut covariance = [0.0f32; 21];
    for i in [0, 6, 11, 15, 18, 20] {
        covariance[i] = 1e-4;
    }
    MavMessage::VISION_POSITION_ESTIMATE(apm::VISION_POSITION_ESTIMATE_DATA {
        usec,
        x,
        y: 0.0,
        z: -1.0,
        covariance,
        ..Default::default()
    })
}

/// EKF2 at rest, fed `ev`; the number of vision samples it fused after `after_us`.
fn fused_after(ev: &[EvArrival], end_us: i64, after_us: i64) -> usize {
    let rest = Isometry3::identity();
    let truth = SmoothTruth::new(&[(0.0, rest), (1e4, rest)]);
    let samples = imu::synthesise(
        &truth,
        0,
        (UPTIME_AT_START_US - 10_000_000) as u64,
        end_us as u64,
        &ImuNoise::default(),
        1,
    );
    let settings = EkfSettings {
        ev_ctrl: 15,
        ev_delay_ms: 0.0,
    };
    let trace = ekf::run(&samples, ev, &settings, i64::MAX).expect("EKF2");
    trace
        .checks
        .iter()
        .filter(|c| c.fused && c.t_us > after_us)
        .count()
}

#[test]
fn a_pose_stamped_in_the_autopilots_clock_lands_the_offset_late_once_px4_converged() {
    let _cpu = common::cpu(0.2);
    let dir = tempfile::tempdir().expect("tempdir");
    let port = common::free_port();
    let peer = Px4Peer::start(port, &dir.path().join("flight.tlog"), EvNoise::default())
        .expect("the PX4 model");
    let socket = UdpSocket::bind("127.0.0.1:0").expect("bind");
    socket.connect(("127.0.0.1", port)).expect("connect");
    socket
        .set_read_timeout(Some(Duration::from_millis(1)))
        .expect("timeout");
    let t0 = Instant::now();
    let own_ns = || t0.elapsed().as_nanos() as i64;
    let mut seq = 0u8;
    // The sender's estimate of the autopilot's clock, as relocd's link kept it.
    let mut offset_ns: Option<i64> = None;
    let mut requests: Vec<i64> = Vec::new();
    let (mut next_pose, mut next_request) = (Duration::ZERO, Duration::ZERO);
    let mut buf = [0u8; 512];
    let mut n = 0u64;
    while t0.elapsed() < Duration::from_secs(57) {
        if t0.elapsed() >= next_request {
            next_request += Duration::from_millis(200);
            let ts1 = own_ns();
            requests.push(ts1);
            send(
                &socket,
                &mut seq,
                &MavMessage::TIMESYNC(apm::TIMESYNC_DATA {
                    tc1: 0,
                    ts1,
                    ..Default::default()
                }),
            );
        }
        if t0.elapsed() >= next_pose {
            next_pose += Duration::from_millis(25);
            n += 1;
            let own_us = (own_ns() / 1000) as u64;
            // Alternately in its own clock, and in the autopilot's once it has an estimate.
            let msg = match (offset_ns, n.is_multiple_of(2)) {
                (Some(o), true) => vpe((own_us as i64 + o / 1000) as u64, AUTOPILOT_X),
                (None, true) => vpe(own_us, AUTOPILOT_X),
                (_, false) => vpe(own_us, OWN_X),
            };
            send(&socket, &mut seq, &msg);
        }
        let Ok(len) = socket.recv(&mut buf) else {
            continue;
        };
        let mut reader = mavlink::MavlinkReader::new(&buf[..len]);
        while let Ok((_, msg)) = reader.read_any_message::<MavMessage>() {
            let MavMessage::TIMESYNC(t) = msg else {
                continue;
            };
            if t.tc1 == 0 {
                let reply = apm::TIMESYNC_DATA {
                    tc1: own_ns(),
                    ts1: t.ts1,
                    target_system: 1,
                    target_component: 1,
                };
                send(&socket, &mut seq, &MavMessage::TIMESYNC(reply));
            } else if requests.contains(&t.ts1) {
                offset_ns = Some(t.tc1 - (t.ts1 + own_ns()) / 2);
            }
        }
    }
    let link = peer.finish().expect("the model's record");
    let converged = link.converged_at_us.expect("PX4's timesync converged");
    // PX4 − sender: the autopilot's uptime at the start, give or take the start-up.
    let offset_s = link.offset_us as f64 * 1e-6;
    assert!((offset_s - 1000.0).abs() < 1.0, "offset {offset_s} s");
    let lead_s = |a: &EvArrival| (a.sample.time_us as i64 - a.arrival_us) as f64 * 1e-6;
    let (own, autopilot): (Vec<EvArrival>, Vec<EvArrival>) =
        link.ev.iter().partition(|a| a.sample.pos[0] == OWN_X);
    let settled = converged + 1_000_000;
    for a in own
        .iter()
        .chain(&autopilot)
        .filter(|a| a.arrival_us < converged)
    {
        assert_eq!(lead_s(a), 0.0, "before convergence PX4 stamps the arrival");
    }
    let own_after: Vec<f64> = own
        .iter()
        .filter(|a| a.arrival_us > settled)
        .map(lead_s)
        .collect();
    let ap_after: Vec<f64> = autopilot
        .iter()
        .filter(|a| a.arrival_us > settled)
        .map(lead_s)
        .collect();
    assert!(own_after.len() > 100 && ap_after.len() > 100);
    assert!(
        own_after.iter().all(|l| l.abs() < 0.02),
        "own clock: {own_after:?}"
    );
    assert!(
        ap_after.iter().all(|l| (l - offset_s).abs() < 0.02),
        "autopilot clock: the offset added twice: {ap_after:?}"
    );
    // EKF2 fuses the first right through; the second not once PX4 converged.
    let end_us = link.ev.last().map_or(0, |a| a.arrival_us);
    assert!(fused_after(&own, end_us, settled) > 50);
    assert_eq!(fused_after(&autopilot, end_us, settled), 0);
}
