//! The iceoryx2 payload validator: a stream of arbitrary VIO samples and keyframe headers is
//! accepted or dropped with a reason, and what is accepted is finite with a unit quaternion.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relocd::ipc::{KeyframeHeader, Validator, VioSample};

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

fuzz_target!(|data: &[u8]| {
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
});
