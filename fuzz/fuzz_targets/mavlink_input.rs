//! MAVLink input: arbitrary bytes as a datagram and as a stream are framed, decoded, checked
//! by the signing policy and, for PARAM_SET, applied to a parameter set, without a panic; a
//! stream's frames do not depend on its read sizes, and each frame taken is one whole frame.
//! (A stream may legitimately miss a frame a datagram finds: a start byte whose frame runs
//! past a datagram's end is skipped there, while a stream waits for the bytes that follow.)
#![no_main]

use libfuzzer_sys::fuzz_target;
use mavlink::dialects::ardupilotmega::MavMessage;
use relocd::fc_link::params_protocol;
use relocd::fc_link::signing::{SecretKey, Signer, UnsignedPolicy};
use relocd::fc_link::wire::{Decoded, StreamDeframer, frames_of_datagram};
use relocd::params::Params;

fuzz_target!(|data: &[u8]| {
    let (frames, _) = frames_of_datagram(data, None);
    // A stream's frames do not depend on how its bytes were cut into reads.
    let mut in_pieces = StreamDeframer::default();
    let mut streamed = Vec::new();
    for chunk in data.chunks(7) {
        in_pieces.push(chunk, &mut streamed);
    }
    let mut at_once = StreamDeframer::default();
    let mut whole = Vec::new();
    at_once.push(data, &mut whole);
    assert_eq!(
        streamed, whole,
        "the frames of a stream depend on its read sizes"
    );
    // Every frame taken is exactly one frame when scanned again.
    for f in frames.iter().chain(&streamed) {
        let (again, skipped) = frames_of_datagram(f.bytes(), None);
        assert!(
            again.len() == 1 && skipped == 0,
            "a frame that is not one frame"
        );
    }
    let key = SecretKey::from_hex(&"5a".repeat(32)).expect("key");
    let mut signer = Signer::new(key, 0, UnsignedPolicy::HeartbeatRadio, None);
    let mut params = Params::default();
    for f in frames.iter().chain(&streamed) {
        let _ = signer.verify(f);
        if let Decoded::Message(m) = f.decode()
            && let MavMessage::PARAM_SET(s) = *m
        {
            let id = params_protocol::id_text(&s.param_id);
            let _ = params_protocol::apply_set(&mut params, &id, s.param_value, s.param_type);
        }
    }
});
