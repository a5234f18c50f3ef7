//! The fuzz targets' bodies, one module each: the libFuzzer binaries (`fuzz_targets/`, built by
//! `fuzz/run.sh` with the `libfuzzer` feature) call them, and `tests/corpus.rs` replays every
//! committed corpus input through them on each `cargo test`. Each states what must hold for any
//! input; a violation panics.

/// The parameters loader (also the overrides loader): any text is an error or parameters, and
/// a loaded set holds only in-range values.
pub mod params_loader {
    use relocd_core::params::{PARAMS, Params, entries_from_yaml_str};

    /// Runs one input.
    pub fn run(data: &[u8]) {
        let Ok(text) = std::str::from_utf8(data) else {
            return;
        };
        if let Ok(entries) = entries_from_yaml_str(text, "fuzz") {
            let mut p = Params::default();
            if p.apply(&entries, "fuzz").is_ok() {
                for info in PARAMS {
                    let v = p.get(info.path).expect("every parameter has a value");
                    assert!(
                        info.kind.accept(&v).is_ok(),
                        "{} = {v} accepted out of range",
                        info.path
                    );
                }
            }
        }
    }
}

/// The mission loader: any text is an error or a mission that passed validation.
pub mod mission_loader {
    use relocd_core::mission::Mission;

    /// Runs one input.
    pub fn run(data: &[u8]) {
        let Ok(text) = std::str::from_utf8(data) else {
            return;
        };
        let file = std::path::Path::new("fuzz.yaml");
        if let Ok(m) = Mission::parse(text, file) {
            assert!(
                m.validate(file).is_ok(),
                "a parsed mission fails its own validation"
            );
        }
    }
}

/// The iceoryx2 payload validator: a stream of arbitrary VIO samples and keyframe headers is
/// accepted or dropped with a reason, and what is accepted is finite with a unit quaternion.
pub mod ipc_validator {
    use relocd_core::ipc::{KeyframeHeader, Validator, VioSample};

    struct Bytes<'a>(&'a [u8]);

    impl Bytes<'_> {
        fn take<const N: usize>(&mut self) -> Option<[u8; N]> {
            let (head, rest) = self.0.split_first_chunk::<N>()?;
            self.0 = rest;
            Some(*head)
        }
        fn u32(&mut self) -> Option<u32> {
            self.take().map(u32::from_le_bytes)
        }
        fn u64(&mut self) -> Option<u64> {
            self.take().map(u64::from_le_bytes)
        }
        fn f64s<const N: usize>(&mut self) -> Option<[f64; N]> {
            let mut out = [0.0; N];
            for x in &mut out {
                *x = f64::from_le_bytes(self.take()?);
            }
            Some(out)
        }
    }

    /// Runs one input.
    pub fn run(data: &[u8]) {
        let mut b = Bytes(data);
        let mut v = Validator::default();
        while let Some(kind) = b.take::<1>() {
            if kind[0] & 1 == 0 {
                let Some(s) = (|| {
                    Some(VioSample {
                        timestamp_ns: b.u64()?,
                        session_id: b.u32()? % 4,
                        tracked_features: b.u32()?,
                        position_world_m: b.f64s()?,
                        orientation_world_body_xyzw: b.f64s()?,
                        velocity_world_mps: b.f64s()?,
                        pose_covariance_diag: [0.0; 6],
                    })
                })() else {
                    return;
                };
                if let Ok((ok, _)) = v.vio(&s, 20.0, 1_000_000_000) {
                    let q = ok.orientation_world_body_xyzw;
                    let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
                    assert!((norm - 1.0).abs() < 1e-9, "accepted |q| = {norm}");
                    assert!(ok.position_world_m.iter().all(|x| x.is_finite()));
                }
            } else {
                let Some(h) = (|| {
                    Some(KeyframeHeader {
                        timestamp_ns: b.u64()?,
                        session_id: b.u32()?,
                        width: b.u32()?,
                        height: b.u32()?,
                        stride_bytes: b.u32()?,
                        pixel_format: b.u32()?,
                        tracked_features: b.u32()?,
                        position_world_m: b.f64s()?,
                        orientation_world_body_xyzw: b.f64s()?,
                    })
                })() else {
                    return;
                };
                let payload_len = b.u32().unwrap_or(0) as usize;
                if v.keyframe(&h, payload_len).is_ok() {
                    assert_eq!(
                        h.payload_len(),
                        Some(payload_len),
                        "accepted a payload of the wrong size"
                    );
                }
            }
        }
    }
}

/// MAVLink input: arbitrary bytes as a datagram and as a stream are framed, decoded, checked
/// by the signing policy and, for PARAM_SET, applied to a parameter set, without a panic; a
/// stream's frames do not depend on its read sizes, and each frame taken is one whole frame.
/// (A stream may legitimately miss a frame a datagram finds: a start byte whose frame runs
/// past a datagram's end is skipped there, while a stream waits for the bytes that follow.)
pub mod mavlink_input {
    use mavlink::dialects::ardupilotmega::MavMessage;
    use relocd_core::fc_protocol::params_protocol;
    use relocd_core::fc_protocol::signing::{SecretKey, Signer, UnsignedPolicy};
    use relocd_core::fc_protocol::wire::{Decoded, StreamDeframer, frames_of_datagram};
    use relocd_core::params::Params;

    /// Runs one input.
    pub fn run(data: &[u8]) {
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
        let mut signer = Signer::new(key, 0, UnsignedPolicy::HeartbeatRadio, 60 * 100_000, None);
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
    }
}

/// The CDR message decoders: those of `relocd bridge ros2` and those of flight recordings
/// (`relocd sitl --recording`). Arbitrary bytes, under every CDR encapsulation taken, decode to
/// an error or to a message that holds what the decoder promises; a decoded image's rows fit
/// its data, and turning it into mono8 stays inside.
pub mod ros2_messages {
    use relocd_core::recorded;
    use relocd_core::ros2_msg::cdr::Encoding;
    use relocd_core::ros2_msg::messages::{decode_image, decode_odometry};

    /// Runs one input.
    pub fn run(data: &[u8]) {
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
    }
}

/// The fleet's records (`relocd_core::fleet`): any bytes are an error or a record that passed
/// every check, and a decoded record, written again, reads back the same.
pub mod fleet_records {
    use relocd_core::fleet::{FleetRecord, RecordBody, max_record_bytes};

    /// Runs one input.
    pub fn run(data: &[u8]) {
        let Ok(r) = FleetRecord::decode(data) else {
            return;
        };
        assert!(data.len() <= max_record_bytes());
        match &r.body {
            RecordBody::Keyframe(k) => {
                assert!(k.descriptor.iter().all(|v| v.is_finite()));
                assert!(
                    k.frame_from_body
                        .translation
                        .vector
                        .iter()
                        .all(|v| v.is_finite())
                );
            }
            RecordBody::Loop(l) => {
                assert_ne!(l.query, l.matched);
                assert!((0..3).all(|i| l.support.scatter[(i, i)] >= 0.0));
            }
            RecordBody::Features(f) => {
                let (w, h) = (f.camera.width_px as f32, f.camera.height_px as f32);
                assert!(
                    f.keypoints_px
                        .iter()
                        .all(|p| p[0] >= 0.0 && p[0] < w && p[1] >= 0.0 && p[1] < h)
                );
                assert!(f.depth_m.iter().all(|d| d.is_nan() || *d > 0.0));
            }
        }
        let again = FleetRecord::decode(&r.encode()).expect("a record relocd wrote reads back");
        assert_eq!((again.sender, again.kind()), (r.sender, r.kind()));
        match (&r.body, &again.body) {
            (RecordBody::Keyframe(a), RecordBody::Keyframe(b)) => {
                assert_eq!(
                    (a.keyframe, a.t_ns, a.world, a.frame),
                    (b.keyframe, b.t_ns, b.world, b.frame)
                );
                assert_eq!(
                    a.descriptor, b.descriptor,
                    "f16 values survive a second trip"
                );
                assert!(
                    a.frame_from_body
                        .rotation
                        .angle_to(&b.frame_from_body.rotation)
                        < 1e-5
                );
            }
            (RecordBody::Loop(a), RecordBody::Loop(b)) => {
                assert_eq!(
                    (a.query, a.matched, a.inliers),
                    (b.query, b.matched, b.inliers)
                );
            }
            (RecordBody::Features(a), RecordBody::Features(b)) => {
                assert_eq!(a.keypoints_px, b.keypoints_px);
                assert_eq!(a.descriptors, b.descriptors);
            }
            _ => panic!("the kind changed"),
        }
    }
}
