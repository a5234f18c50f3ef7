//! A burst of 400 PARAM_SETs against the real daemon (#17): every one is answered and the pose
//! stream keeps its rhythm. The test holds the whole machine's CPU share
//! ([`common::cpu`]), so that no replay or render runs beside it while the pose gaps are timed.

use crate::common;

use common::link_rig::*;

use std::time::Duration;

#[test]
fn a_burst_of_400_parameter_sets_gets_400_replies_and_poses_keep_flowing() {
    let _cpu = common::cpu(2.0);
    let (_dir, port, service, params) = rig("burst", "udpout", "");
    let actions = r#"[
        {"at_s": 1.0, "do": "burst", "n": 400, "id": "PR_THRESHOLD", "value": 0.7, "src": [255, 190]}
    ]"#;
    let standin = Standin::start(&format!("udpin:127.0.0.1:{port}"), 4.5, actions);
    let daemon = Daemon::start(&params);
    let feeder = feed_steady(&service);
    let summary = daemon.stop_after(Duration::from_millis(4000));
    let _ = feeder.join();
    let msgs = standin.messages();
    let replies = of_type(&msgs, "PARAM_VALUE")
        .iter()
        .filter(|m| m["param_id"] == "PR_THRESHOLD")
        .count();
    assert_eq!(replies, 400, "{}", summary["link"]);
    assert_eq!(summary["link"]["params_set"], 400);
    // Pose gaps, as the stand-in received them, from the second before the burst to the end.
    let t: Vec<f64> = of_type(&msgs, "VISION_POSITION_ESTIMATE")
        .iter()
        .filter(|m| m["t"].as_f64().unwrap_or(0.0) > 0.5)
        .filter_map(|m| m["mono_ns"].as_f64())
        .collect();
    assert!(t.len() > 50, "only {} poses", t.len());
    let worst_ms = t
        .windows(2)
        .map(|w| (w[1] - w[0]) * 1e-6)
        .fold(0.0, f64::max);
    eprintln!(
        "burst of 400 PARAM_SETs: worst pose gap {worst_ms:.1} ms over {} poses",
        t.len()
    );
    // Poses come at 30 Hz; a link that stalls on the burst loses hundreds of ms (400 writes of
    // the overrides file, each fsynced, take seconds). The gap is timed where the stand-in reads
    // the poses, after it has parsed the 400 replies in Python, so it includes the stand-in's
    // own delay: 61.5 ms was seen with a build beside it, 100.1 ms in a full CI run with the
    // waiting tests beside it. Four and a half periods leave room for that.
    assert!(
        worst_ms <= 150.0,
        "a pose gap of {worst_ms:.1} ms during the burst"
    );
    let p = params_after(&params);
    assert!((p.place_recognition.threshold - 0.7).abs() < 1e-6);
}
