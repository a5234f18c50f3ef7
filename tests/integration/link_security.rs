//! The link plays against an attacker on loopback (#17): foreign senders, MAVLink 1, unsigned,
//! wrongly signed, replayed and stale frames, forged TIMESYNC, a cut-off header, a burst of
//! parameter sets, a socket that listens on every interface. The peers are pymavlink (the
//! stand-in, with pymavlink's own signing) and raw UDP from this process.

use crate::common;

use common::link_rig::*;

use std::net::UdpSocket;
use std::time::Duration;

use serde_json::Value;

const KEY: &str = "0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef";
const WRONG_KEY: &str = "fedcba9876543210fedcba9876543210fedcba9876543210fedcba9876543210";

/// A key file relocd accepts (owner-only) in `dir`, and the params lines that use it.
fn signing_params(dir: &std::path::Path) -> String {
    use std::os::unix::fs::PermissionsExt;
    let key = dir.join("signing.key");
    std::fs::write(&key, format!("{KEY}\n")).expect("key file");
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).expect("chmod");
    format!("  signing_key_file: \"{}\"\n", key.display())
}

/// [`rig`] with signing on: the folder, port, service names and params of a daemon that signs
/// with [`KEY`] on `udpout`.
fn signed_rig(test: &str) -> (tempfile::TempDir, u16, String, std::path::PathBuf) {
    let dir = tempfile::tempdir().expect("tmp");
    let port = common::free_port();
    let service = service_name(test);
    let params = write_params(
        dir.path(),
        &service,
        &format!("udpout:127.0.0.1:{port}"),
        &signing_params(dir.path()),
    );
    (dir, port, service, params)
}

fn signing_counters(msgs: &[Value]) -> Value {
    of_type(msgs, "SIGNING")
        .first()
        .map(|v| (*v).clone())
        .unwrap_or(Value::Null)
}

#[test]
fn only_the_autopilot_and_the_ground_station_steer() {
    // An attacker on the link (#17): PARAM_SET from a foreign system, from the autopilot's
    // system but another component, and broadcast to (0, 0), and a forged TIMESYNC reply
    // (sysid 77, tc1 = 1e18 ns) racing the autopilot's. None may change anything; the ground
    // station (255) and the autopilot (1, 1) still set parameters, with the right param_type.
    let (_dir, port, service, params) = rig("steer", "udpout", "");
    let actions = r#"[
        {"at_s": 0.5, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.5, "src": [99, 1]},
        {"at_s": 0.6, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.51, "src": [1, 5]},
        {"at_s": 0.7, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.52, "src": [255, 190], "target": [0, 0]},
        {"at_s": 0.8, "do": "forge_timesync", "tc1": 1e18, "src": [77, 1]},
        {"at_s": 1.2, "do": "param_set", "id": "VIO_KID_FEAT", "value": 25, "type": 6, "src": [255, 190]},
        {"at_s": 1.3, "do": "param_set", "id": "VIO_KID_FEAT", "value": 40, "src": [255, 190]},
        {"at_s": 1.4, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.7},
        {"at_s": 1.6, "do": "forge_timesync", "tc1": -5, "src": [1, 1]}
    ]"#;
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 5.0, actions);
    let daemon = Daemon::start(&params);
    let feeder = feed_steady(&service);
    let summary = daemon.stop_after(Duration::from_millis(4500));
    let _ = feeder.join();
    let msgs = standin.messages();

    assert_eq!(summary["link"]["foreign_ignored"], 4, "{}", summary["link"]);
    assert_eq!(summary["link"]["params_set"], 2, "{}", summary["link"]);
    // The set of an integer parameter announced as REAL32 is refused, not cast.
    assert_eq!(summary["link"]["params_rejected"], 1, "{}", summary["link"]);
    assert!(summary["link"]["timesync_rejected"].as_u64().unwrap_or(0) >= 1);
    let saved = params_after(&params);
    assert!((saved.place_recognition.threshold - 0.7).abs() < 1e-6);
    assert_eq!(saved.vio.kidnap_min_feat, 25);
    // Every pose stays on relocd's own clock; a forged reply moves nothing the autopilot sees.
    let vpe = of_type(&msgs, "VISION_POSITION_ESTIMATE");
    let late = own_clock_error_ns(&msgs, &vpe, 1.0);
    assert!(!late.is_empty(), "no poses after the forged reply");
    assert!(
        late.iter().all(|d| d.abs() < 30e6),
        "time_usec moved off relocd's clock: {late:?} ns"
    );
}

#[test]
fn with_signing_only_the_right_key_steers_and_replays_and_stale_streams_are_refused() {
    let (dir, port, service, params) = signed_rig("signed");
    // The stand-in is the autopilot (1, 1) and signs with the right key; the attacker's frames
    // come from the same socket, so only the signature tells them apart.
    let actions = format!(
        r#"[
        {{"at_s": 0.5, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.5, "key": "{WRONG_KEY}"}},
        {{"at_s": 0.6, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.51, "unsigned": true}},
        {{"at_s": 0.7, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.52, "mavlink1": true}},
        {{"at_s": 0.8, "do": "param_set", "id": "VIO_KID_FEAT", "value": 25, "type": 6, "record": "first"}},
        {{"at_s": 0.9, "do": "param_set", "id": "VIO_KID_FEAT", "value": 30, "type": 6}},
        {{"at_s": 1.0, "do": "replay", "name": "first"}},
        {{"at_s": 1.1, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.3, "old_link_id": 9}},
        {{"at_s": 1.2, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.7}},
        {{"at_s": 1.3, "do": "forge_timesync", "tc1": 1e18, "unsigned": true}}
    ]"#
    );
    let standin = Standin::start_with(
        &format!("udpin:127.0.0.1:{port}"),
        3.5,
        &actions,
        &["--sign", KEY],
    );
    let daemon = Daemon::start(&params);
    let feeder = feed_steady(&service);
    let summary = daemon.stop_after(Duration::from_millis(3000));
    let _ = feeder.join();
    let msgs = standin.messages();
    let link = &summary["link"];
    assert_eq!(link["bad_signature"], 1, "{link}");
    // The unsigned PARAM_SET and the unsigned forged TIMESYNC reply (from the autopilot's own
    // ids, so only the missing signature gives it away).
    assert_eq!(link["unsigned_rejected"], 2, "{link}");
    assert_eq!(link["mavlink1_rejected"], 1, "{link}");
    assert_eq!(link["replayed"], 1, "{link}");
    assert_eq!(link["old_timestamp"], 1, "{link}");
    assert_eq!(link["params_set"], 3, "{link}");
    let p = params_after(&params);
    assert!((p.place_recognition.threshold - 0.7).abs() < 1e-6);
    assert_eq!(p.vio.kidnap_min_feat, 30, "the replayed 25 must not win");
    // relocd signs what it sends: pymavlink verified its poses, TIMESYNC and replies, whose
    // time stays on relocd's own clock.
    let poses = of_type(&msgs, "VISION_POSITION_ESTIMATE");
    assert!(poses.len() > 20, "only {} signed poses", poses.len());
    let late = own_clock_error_ns(&msgs, &poses, 1.5);
    assert!(
        !late.is_empty() && late.iter().all(|d| d.abs() < 30e6),
        "time_usec off relocd's clock: {late:?} ns"
    );
    let counters = signing_counters(&msgs);
    assert_eq!(counters["badsig"], 0, "{counters}");
    assert!(counters["goodsig"].as_u64().unwrap_or(0) > 20, "{counters}");
    // The clock of the signatures is persisted for a companion without a real-time clock.
    let ts: u64 = std::fs::read_to_string(dir.path().join("state/signing_timestamp"))
        .expect("signing timestamp")
        .trim()
        .parse()
        .expect("a number");
    assert!(ts > 0);

    // A peer with the wrong key: it accepts none of relocd's frames and steers nothing.
    let standin = Standin::start_with(
        &format!("udpin:127.0.0.1:{port}"),
        2.5,
        r#"[{"at_s": 0.2, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.4}]"#,
        &["--sign", WRONG_KEY],
    );
    let daemon = Daemon::start(&params);
    let feeder = feed_steady(&service);
    let summary = daemon.stop_after(Duration::from_millis(2000));
    let _ = feeder.join();
    let msgs = standin.messages();
    assert!(of_type(&msgs, "VISION_POSITION_ESTIMATE").is_empty());
    let counters = signing_counters(&msgs);
    assert_eq!(counters["goodsig"], 0, "{counters}");
    assert!(counters["badsig"].as_u64().unwrap_or(0) > 0, "{counters}");
    assert!(summary["link"]["bad_signature"].as_u64().unwrap_or(0) >= 1);
    assert_eq!(summary["link"]["params_set"], 0);
    // The restarted daemon's signatures continue past the persisted timestamp.
    let after: u64 = std::fs::read_to_string(dir.path().join("state/signing_timestamp"))
        .expect("signing timestamp")
        .trim()
        .parse()
        .expect("a number");
    assert!(after > ts, "{after} <= {ts}");
}

#[test]
fn a_signing_timestamp_from_the_future_is_refused_and_honest_peers_stay_in_after_a_restart() {
    // #37: one signed frame on a new stream, stamped 10^12 ticks (116 days) ahead, was taken
    // and saved; after a restart an honest ground station's frames were all "old".
    let (dir, port, service, params) = signed_rig("future");
    let actions = r#"[
        {"at_s": 0.5, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.4, "future_link_id": 8, "ahead_s": 1e7},
        {"at_s": 0.8, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.6}
    ]"#;
    let standin = Standin::start_with(
        &format!("udpin:127.0.0.1:{port}"),
        2.5,
        actions,
        &["--sign", KEY],
    );
    let daemon = Daemon::start(&params);
    let feeder = feed_steady(&service);
    let summary = daemon.stop_after(Duration::from_millis(2000));
    let _ = feeder.join();
    drop(standin.messages());
    let link = &summary["link"];
    assert_eq!(link["future_timestamp"], 1, "{link}");
    assert_eq!(link["params_set"], 1, "{link}");
    assert!((params_after(&params).place_recognition.threshold - 0.6).abs() < 1e-6);
    let saved: u64 = std::fs::read_to_string(dir.path().join("state/signing_timestamp"))
        .expect("signing timestamp")
        .trim()
        .parse()
        .expect("a number");
    let now_ticks = (std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("clock")
        .as_micros() as u64
        - 1_420_070_400_000_000)
        / 10;
    assert!(
        saved < now_ticks + 120 * 100_000,
        "saved {} s ahead",
        (saved - now_ticks) / 100_000
    );
    // Restarted, the daemon still hears a ground station whose clock is right.
    let standin = Standin::start_with(
        &format!("udpin:127.0.0.1:{port}"),
        2.0,
        r#"[{"at_s": 0.3, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.65}]"#,
        &["--sign", KEY],
    );
    let daemon = Daemon::start(&params);
    let feeder = feed_steady(&service);
    let summary = daemon.stop_after(Duration::from_millis(1500));
    let _ = feeder.join();
    drop(standin.messages());
    let link = &summary["link"];
    assert_eq!(link["old_timestamp"], 0, "{link}");
    assert_eq!(link["params_set"], 1, "{link}");
}

#[test]
fn a_vio_that_restarts_thousands_of_times_does_not_flood_the_link_with_statustext() {
    // #37: 20,000 session changes sent 19,999 STATUSTEXTs (187 a second). Each kind of event
    // now has a burst of 5 and 1 a second; the newest held back goes out with the count.
    let (_dir, port, service, params) = rig("flood", "udpout", "");
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 10.0, "[]");
    let daemon = Daemon::start(&params);
    let restarts = 2000;
    let flood = std::time::Instant::now();
    publish(
        &service,
        (0..restarts).map(|i| sample(i, i as u32 + 1, [1.0, 2.0, 3.0])),
        500.0,
    );
    // Then a steady VIO, so that poses still flow and the newest held event goes out.
    publish(
        &service,
        (0..100).map(|i| sample(restarts + i, restarts as u32 + 1, [1.0, 2.0, 3.0])),
        50.0,
    );
    let flooded_s = flood.elapsed().as_secs_f64();
    let summary = daemon.stop();
    let msgs = standin.messages();
    let link = &summary["link"];
    let sessions = summary["input"]["vio_sessions"].as_u64().unwrap_or(0);
    assert!(sessions > 1000, "the daemon saw only {sessions} sessions");
    let texts: Vec<&str> = of_type(&msgs, "STATUSTEXT")
        .iter()
        .filter_map(|m| m["text"].as_str())
        .collect();
    let restarts_told = texts
        .iter()
        .filter(|t| t.contains("re-initialised"))
        .count();
    // The burst of 5, then at most 1 a second while the flood and the steady tail last (about
    // 6 s; longer on a loaded machine), and the newest held back at the end.
    let most = 5 + flooded_s.ceil() as usize + 2;
    assert!(
        (5..=most).contains(&restarts_told),
        "{restarts_told} STATUSTEXTs of VIO restarts in {flooded_s:.1} s: {texts:?}"
    );
    // A long text comes in 50-character chunks, one after the other.
    assert!(
        texts.concat().contains("held back)"),
        "no text says how many were held back: {texts:?}"
    );
    // Every restart after the first session is an event: sent, held back, or (a full queue)
    // dropped and counted, by the daemon's own count (the stand-in may have stopped listening
    // before the last one on a slow machine).
    let held = link["statustexts_held"].as_u64().unwrap_or(0);
    let dropped = link["events_dropped"].as_u64().unwrap_or(0);
    let sent = link["statustexts_sent"].as_u64().unwrap_or(0);
    assert!(held > 1000, "{link}");
    assert!(held + dropped + sent >= sessions - 1, "{link}");
    // The link kept room for the poses.
    assert!(of_type(&msgs, "VISION_POSITION_ESTIMATE").len() > 50);
}

#[test]
fn a_parameter_that_cannot_be_saved_is_told_to_the_ground_station() {
    // #37: a state folder that cannot be written logged an ERROR, but the ground station that
    // set the parameter was never told. A folder where the overrides file should be makes
    // the atomic rename fail, even for root.
    let (dir, port, service, params) = rig("unsaved", "udpout", "");
    let actions = r#"[{"at_s": 1.0, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.6}]"#;
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 4.0, actions);
    let daemon = Daemon::start(&params);
    std::fs::create_dir_all(dir.path().join("state/param_overrides.yaml/blocked"))
        .expect("a folder in the file's place");
    let feeder = feed_steady(&service);
    let summary = daemon.stop_after(Duration::from_millis(3500));
    let _ = feeder.join();
    let msgs = standin.messages();
    assert_eq!(summary["link"]["params_set"], 1, "{}", summary["link"]);
    assert!(summary["link"]["overrides_save_errors"].as_u64() >= Some(1));
    let texts: Vec<&str> = of_type(&msgs, "STATUSTEXT")
        .iter()
        .filter_map(|m| m["text"].as_str())
        .collect();
    assert!(
        texts.concat().contains("parameter change not saved"),
        "the ground station was not told: {texts:?}"
    );
}

/// Local addresses of the UDP sockets process `pid` holds (from /proc: the socket inodes of its
/// file descriptors, looked up in /proc/net/udp).
fn udp_local_addresses(pid: u32) -> Vec<String> {
    let inodes: Vec<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .filter_map(|e| std::fs::read_link(e.path()).ok())
                .filter_map(|l| {
                    let l = l.to_string_lossy().to_string();
                    l.strip_prefix("socket:[")
                        .and_then(|r| r.strip_suffix(']'))
                        .map(str::to_string)
                })
                .collect()
        })
        .unwrap_or_default();
    let table = std::fs::read_to_string("/proc/net/udp").unwrap_or_default();
    table
        .lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            (f.len() > 9 && inodes.iter().any(|i| i == f[9])).then(|| {
                let (ip, port) = f[1].split_once(':').unwrap_or(("", ""));
                let ip = u32::from_str_radix(ip, 16).unwrap_or(0).to_le_bytes();
                let port = u16::from_str_radix(port, 16).unwrap_or(0);
                format!("{}.{}.{}.{}:{port}", ip[0], ip[1], ip[2], ip[3])
            })
        })
        .collect()
}

#[test]
fn udpout_listens_on_loopback_only_and_hears_only_its_peer_and_resyncs_after_a_cut_off_header() {
    let (_dir, port, service, params) = rig("bind", "udpout", "");
    // A cut-off MAVLink 2 header (announcing a 255-byte payload) in front of a
    // PARAM_REQUEST_READ in one datagram, then one as a datagram of its own before another
    // read: both reads must be answered at once (relocd 7e34895 never answered the second; the
    // bogus frame swallowed it).
    let actions = r#"[
        {"at_s": 0.5, "do": "param_read", "id": "PR_THRESHOLD", "prefix_hex": "fdff00000001010000"},
        {"at_s": 0.6, "do": "garbage", "hex": "fdff0000000101000000"},
        {"at_s": 0.61, "do": "param_read", "id": "VIO_KID_FEAT"}
    ]"#;
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 3.0, actions);
    let daemon = Daemon::start(&params);
    let feeder = feed_steady(&service);
    std::thread::sleep(Duration::from_millis(1000));
    let locals = udp_local_addresses(daemon.child.id());
    let link: Vec<&String> = locals.iter().filter(|a| !a.ends_with(":0")).collect();
    assert!(!locals.is_empty(), "no UDP socket found");
    assert!(
        locals.iter().all(|a| a.starts_with("127.0.0.1:")),
        "a socket listens beyond loopback: {locals:?}"
    );
    // A third party sends a PARAM_SET "from the ground station" to relocd's port: the
    // connected socket only hears the stand-in, so the kernel drops it.
    let attacker = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let set = mavlink::dialects::ardupilotmega::MavMessage::PARAM_SET(
        mavlink::dialects::ardupilotmega::PARAM_SET_DATA {
            param_value: 0.2,
            target_system: 1,
            target_component: 197,
            param_id: (*b"PR_THRESHOLD\0\0\0\0").into(),
            param_type: mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_REAL32,
        },
    );
    let frame = relocd_core::fc_protocol::wire::encode_v2(255, 190, 0, &set, false);
    for a in &link {
        let _ = attacker.send_to(&frame, a.as_str());
    }
    let summary = daemon.stop_after(Duration::from_millis(1500));
    let _ = feeder.join();
    let msgs = standin.messages();
    assert_eq!(summary["link"]["params_set"], 0);
    assert!((params_after(&params).place_recognition.threshold - 0.8).abs() < 1e-6);
    let reply = |id: &str| {
        of_type(&msgs, "PARAM_VALUE")
            .iter()
            .find(|m| m["param_id"] == id)
            .and_then(|m| m["t"].as_f64())
    };
    let first = reply("PR_THRESHOLD").expect("no reply to the read behind the cut-off header");
    let second = reply("VIO_KID_FEAT").expect("no reply to the read after the cut-off datagram");
    let sent_at = of_type(&msgs, "SENT")
        .iter()
        .filter_map(|m| m["t"].as_f64())
        .collect::<Vec<_>>();
    assert_eq!(sent_at.len(), 3, "{sent_at:?}");
    assert!(
        first - sent_at[0] < 0.2,
        "read answered {:.3} s late",
        first - sent_at[0]
    );
    assert!(
        second - sent_at[2] < 0.2,
        "read answered {:.3} s late",
        second - sent_at[2]
    );
    assert!(summary["link"]["bytes_skipped"].as_u64().unwrap_or(0) >= 14);
}

#[test]
fn mavlink1_frames_are_refused_unless_allowed() {
    let (_dir, port, _, params) = rig("v1", "udpout", "");
    let actions = r#"[
        {"at_s": 0.5, "do": "param_set", "id": "PR_THRESHOLD", "value": 0.6, "mavlink1": true, "src": [255, 190]}
    ]"#;
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 2.0, actions);
    let daemon = Daemon::start(&params);
    let summary = daemon.stop_after(Duration::from_millis(1800));
    let _ = standin.messages();
    assert_eq!(
        summary["link"]["mavlink1_rejected"], 1,
        "{}",
        summary["link"]
    );
    assert_eq!(summary["link"]["params_set"], 0);
    // With `accept_mavlink1: true` the same frame is taken (the sender policy still applies).
    let (_dir, port, _, params) = rig("v1_on", "udpout", "  accept_mavlink1: true\n");
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 2.0, actions);
    let daemon = Daemon::start(&params);
    let summary = daemon.stop_after(Duration::from_millis(1800));
    let _ = standin.messages();
    assert_eq!(
        summary["link"]["mavlink1_rejected"], 0,
        "{}",
        summary["link"]
    );
    assert_eq!(summary["link"]["params_set"], 1);
}

#[test]
fn sigkill_during_persistence_leaves_a_valid_overrides_file_and_no_temporaries() {
    let (dir, port, _, params) = rig("sigkill", "udpout", "");
    let user = std::fs::read(&params).expect("params");
    let state = dir.path().join("state");
    let overrides = state.join("param_overrides.yaml");
    let temporaries = || -> Vec<String> {
        std::fs::read_dir(&state)
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().to_string())
                    .filter(|n| n.contains(".tmp."))
                    .collect()
            })
            .unwrap_or_default()
    };
    // Kill moments spread over the burst by a fixed pseudo-random sequence.
    let mut seed: u64 = 0x2545_f491_4f6c_dd1d;
    let mut left_behind = 0;
    for round in 0..20 {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        let value = 0.5 + 0.01 * f64::from(round);
        let actions = format!(
            r#"[{{"at_s": 0.1, "do": "burst", "n": 400, "id": "PR_THRESHOLD", "value": {value}, "src": [255, 190]}}]"#
        );
        let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 1.5, &actions);
        if round > 0 {
            // Kills rarely land inside the millisecond a write takes, so one that did is
            // planted too: a half-written temporary of a dead process.
            std::fs::write(
                state.join(format!(".param_overrides.yaml.tmp.{}.0", 4_000_000 + round)),
                "place_recognition:\n  thresh",
            )
            .expect("planted temporary");
            // Reading the overrides (as `params list` does) leaves it alone: it could be a
            // running daemon's write in progress.
            let listed = std::process::Command::new(env!("CARGO_BIN_EXE_relocd"))
                .args(["params", "list", "--json", "--state-dir"])
                .arg(&state)
                .output()
                .expect("params list");
            assert!(listed.status.success());
            assert_eq!(temporaries().len(), 1, "params list removed a temporary");
        }
        let mut daemon = Daemon::start(&params);
        // The start removed what the previous round's kill left.
        assert!(
            temporaries().is_empty(),
            "round {round}: {:?}",
            temporaries()
        );
        std::thread::sleep(Duration::from_millis(250 + seed % 400));
        daemon.child.kill().expect("SIGKILL");
        let _ = daemon.child.wait();
        let _ = standin.messages();
        left_behind += temporaries().len();
        if overrides.exists() {
            // Whatever moment the kill hit, the file is one complete version.
            let o = relocd_core::params::overrides::Overrides::load(&overrides);
            assert!(o.is_ok(), "round {round}: {:?}", o.err());
        }
    }
    eprintln!(
        "20 SIGKILLs: {left_behind} temporaries left behind by the kills, all removed at the next start"
    );
    let daemon = Daemon::start(&params);
    assert!(temporaries().is_empty(), "{:?}", temporaries());
    let _ = daemon.stop();
    assert!(overrides.exists(), "no write completed in 20 rounds");
    assert_eq!(
        std::fs::read(&params).expect("params"),
        user,
        "the user's file changed"
    );
}

#[test]
fn udpin_answers_the_autopilot_and_never_a_stranger_who_spoke_last() {
    use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
    use relocd_core::fc_protocol::wire::{Decoded, encode_v2, frames_of_datagram};
    let (_dir, port, _, params) = rig("udpin", "udpin", "");
    let daemon = Daemon::start(&params);
    let heartbeat = MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::default());
    let autopilot = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let stranger = UdpSocket::bind("127.0.0.1:0").expect("bind");
    for s in [&autopilot, &stranger] {
        s.set_read_timeout(Some(Duration::from_millis(100)))
            .expect("timeout");
    }
    let relocd = format!("127.0.0.1:{port}");
    // Heard from: how many relocd frames each socket gets over 2 s, while the autopilot (1, 1)
    // and then a stranger (system 77) each send a heartbeat every 100 ms.
    let mut got = [0usize; 2];
    let mut seq = 0u8;
    let start = std::time::Instant::now();
    while start.elapsed() < Duration::from_secs(2) {
        seq = seq.wrapping_add(1);
        let _ = autopilot.send_to(&encode_v2(1, 1, seq, &heartbeat, false), &relocd);
        let _ = stranger.send_to(&encode_v2(77, 1, seq, &heartbeat, false), &relocd);
        let mut buf = [0u8; 2048];
        for (i, s) in [&autopilot, &stranger].into_iter().enumerate() {
            while let Ok(n) = s.recv(&mut buf) {
                got[i] += frames_of_datagram(&buf[..n], None)
                    .0
                    .iter()
                    .filter(|f| f.system_id() == 1 && f.component_id() == 197)
                    .filter(|f| matches!(f.decode(), Decoded::Message(_)))
                    .count();
            }
        }
    }
    let _ = daemon.stop();
    assert!(got[0] >= 3, "the autopilot heard {} frames", got[0]);
    assert_eq!(got[1], 0, "the stranger got relocd's frames");
}
