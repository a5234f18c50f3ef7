//! iceoryx2 install path: VIO samples cross from a real second process (the reference
//! publisher in examples/) into this one, every field intact.

use crate::common;

use std::process::Command;
use std::time::{Duration, Instant};

use relocd_core::ipc;

#[path = "../../examples/vio_publisher.rs"]
#[allow(dead_code)]
mod publisher;

#[test]
fn vio_samples_cross_between_processes() {
    let service = format!("relocd/test/smoke_ipc/{}", std::process::id());
    let node = ipc::node().expect("iceoryx2 node");
    let subscriber = ipc::vio_service(&node, &service)
        .expect("service")
        .subscriber_builder()
        .create()
        .expect("subscriber");

    let (count, rate_hz) = (40u64, 200.0);
    let mut child = Command::new(common::example_bin("vio_publisher"))
        .args([&service, &count.to_string(), &rate_hz.to_string(), "7"])
        .spawn()
        .expect("spawn the example publisher (built by cargo test)");

    let mut received = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    while received.len() < count as usize && Instant::now() < deadline {
        match subscriber.receive().expect("receive") {
            Some(sample) => received.push(*sample.payload()),
            None => std::thread::sleep(Duration::from_millis(1)),
        }
    }
    assert!(child.wait().expect("publisher exit").success());
    assert_eq!(
        received.len(),
        count as usize,
        "samples lost between processes"
    );
    for (i, got) in received.iter().enumerate() {
        let want = publisher::circle_sample(i as u64, rate_hz, 7);
        // NaN marks "no covariance" and never compares equal: compare bit patterns.
        assert_eq!(
            format!("{got:?}"),
            format!("{want:?}"),
            "sample {i} differs"
        );
    }
}
