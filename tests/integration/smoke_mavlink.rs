//! MAVLink install path: the mavlink crate and pymavlink (an independent implementation)
//! exchange messages both ways over UDP on loopback.

use crate::common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{MavConnection, MavHeader};

#[test]
fn heartbeat_out_and_timesync_back_with_pymavlink() {
    let port = common::free_port();
    let mut peer = Command::new(common::venv_python())
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/peers/mav_peer.py"
        ))
        .arg(format!("udpin:127.0.0.1:{port}"))
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the pymavlink peer (run ./setup.sh first)");
    let conn =
        mavlink::connect::<MavMessage>(&format!("udpout:127.0.0.1:{port}")).expect("connect");
    let header = MavHeader {
        system_id: 1,
        component_id: 197,
        sequence: 0,
    };
    let heartbeat = MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: apm::MavModeFlag::empty(),
        system_status: apm::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    });

    // Receive on a thread: the connection's recv blocks.
    let conn = std::sync::Arc::new(conn);
    let (tx, rx) = mpsc::channel();
    let reader = conn.clone();
    std::thread::spawn(move || {
        while let Ok((h, msg)) = reader.recv() {
            if let MavMessage::TIMESYNC(t) = msg {
                let _ = tx.send((h, t));
                return;
            }
        }
    });
    let mut lines = BufReader::new(peer.stdout.take().expect("peer stdout")).lines();
    let mut got_timesync = None;
    for _ in 0..100 {
        conn.send(&header, &heartbeat).expect("send heartbeat");
        if let Ok(t) = rx.recv_timeout(Duration::from_millis(100)) {
            got_timesync = Some(t);
            break;
        }
    }
    let seen: serde_json::Value =
        serde_json::from_str(&lines.next().expect("peer line").expect("peer output"))
            .expect("json");
    let _ = peer.wait();
    assert_eq!(seen["src_system"], 1);
    assert_eq!(seen["src_component"], 197);
    assert_eq!(
        seen["type"],
        apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER as u32
    );
    assert_eq!(seen["mavlink2"], true);
    let (h, t) = got_timesync.expect("no TIMESYNC back from pymavlink");
    assert_eq!((h.system_id, h.component_id), (255, 190));
    assert_eq!((t.tc1, t.ts1), (0, 424242));
}
