//! MAVLink input: arbitrary bytes as datagrams and as a stream are framed, decoded, checked
//! by the signing policy and, for PARAM_SET, applied to a parameter set, without a panic; a
//! frame taken from a datagram is also taken from the same bytes as a stream.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mavlink::dialects::ardupilotmega::MavMessage;
use relocd::fc_link::params_protocol;
use relocd::fc_link::signing::{SecretKey, Signer, UnsignedPolicy};
use relocd::fc_link::wire::{Decoded, MAX_FRAME, StreamDeframer, frames_of_datagram};
use relocd::params::Params;

fuzz_target!(|data: &[u8]| {
    let (frames, _) = frames_of_datagram(data, None);
    let mut deframer = StreamDeframer::default();
    let mut streamed = Vec::new();
    for chunk in data.chunks(7) {
        deframer.push(chunk, &mut streamed);
    }
    // A stream waits for the rest of a frame a start byte announces; zeros (which start none)
    // settle every such wait, as later traffic would.
    deframer.push(&[0u8; MAX_FRAME], &mut streamed);
    for f in &frames {
        assert!(
            streamed.iter().any(|s| s.bytes() == f.bytes()),
            "a datagram frame lost in a stream"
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
