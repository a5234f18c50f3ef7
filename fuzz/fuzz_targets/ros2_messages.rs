//! The CDR message decoders: those of `relocd bridge ros2` and those of flight recordings
//! (`relocd sitl --recording`). Arbitrary bytes, under every CDR encapsulation taken, decode to
//! an error or to a message that holds what the decoder promises; a decoded image's rows fit
//! its data, and turning it into mono8 stays inside.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relocd::record::messages as recorded;
use relocd::ros2::cdr::Encoding;
use relocd::ros2::messages::{decode_image, decode_odometry};

fuzz_target!(|data: &[u8]| {
    let _ = recorded::decode_vio_sample(data);
    let _ = recorded::decode_keyframe_in(data);
    let _ = recorded::decode_loop_verdict(data);
    let _ = recorded::decode_world_merge(data);
    if let Ok((_, height, step, pixels)) = recorded::decode_raw_image(data) {
        assert_eq!(pixels.len() as u64, u64::from(step) * u64::from(height));
    }
    let Ok((enc, body)) = Encoding::split_encapsulated(data) else {
        return;
    };
    if let Ok(o) = decode_odometry(body, enc) {
        let q = o.world_from_child.rotation.coords;
        assert!((q.norm() - 1.0).abs() < 1e-9, "|q| = {}", q.norm());
        assert!(
            o.world_from_child
                .translation
                .vector
                .iter()
                .all(|x| x.is_finite())
        );
    }
    // Small enough that the fuzzer reaches accepted images; the bridge's default is 4 Mpx.
    if let Ok(im) = decode_image(body, enc, 1 << 16) {
        let n = im.width as usize * im.height as usize;
        assert!(n <= 1 << 16);
        let mut out = vec![std::mem::MaybeUninit::new(0u8); n];
        im.write_mono8(&mut out);
    }
});
