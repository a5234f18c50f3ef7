//! The fleet's records: what one vehicle tells the others (and the station) over Zenoh, as
//! bytes. The layout is `docs/fleet.md`'s, so that another implementation can join; this
//! module is the only reader and writer of it in relocd.
//!
//! Every record is a 12-byte header (magic `RLFT`, version, kind, sender vehicle, body
//! length) and a body of the kind's fixed layout, little-endian throughout. A received record
//! is untrusted: [`FleetRecord::decode`] checks the length against the kind's bound before it
//! allocates, and every field (finite numbers, unit quaternions, ids in range, keypoints inside
//! the image) before it returns. Frames: bodies are FLU and worlds ENU, as from the VIO; a
//! keyframe's pose is given in a *frame*, the world identity `(vehicle, world)` its sender
//! outputs in.

use nalgebra::{Isometry3, Matrix3, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::util::stats::PointSpread;

/// The first four bytes of every record.
pub const MAGIC: [u8; 4] = *b"RLFT";
/// The layout version this module writes and reads.
pub const VERSION: u8 = 1;
/// Header bytes before the body.
pub const HEADER_BYTES: usize = 12;
/// The largest descriptor a keyframe record may carry (elements).
pub const MAX_DESCRIPTOR_DIM: usize = 2048;
/// The most features a features record may carry.
pub const MAX_FEATURES: usize = 8192;
/// Keyframe ids must stay below this (the receiver tags peer ids above it).
pub const MAX_KEYFRAME_ID: u64 = 1 << 44;
/// Bytes per feature in a features record: x, y, depth (f32) and a 256-bit ORB descriptor.
pub const FEATURE_BYTES: usize = 12 + 32;

const KEYFRAME_FIXED: usize = 8 + 8 + 4 + 2 + 4 + 24 + 16 + 2 + 1;
const LOOP_BODY: usize = 10 + 10 + 24 + 16 + 4 + 4 + 24 + 48;
const CAMERA_BYTES: usize = 4 + 4 + 8 * 4 + 24 + 32;
const FEATURES_FIXED: usize = 8 + CAMERA_BYTES + 4;

/// Descriptor encodings of a keyframe record.
const DESCRIPTOR_F16: u8 = 1;

/// A world as the fleet names it: the vehicle that started it and its number there.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct WorldIdentity {
    pub vehicle: u16,
    pub world: u32,
}

/// A keyframe as the fleet names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct KeyframeIdentity {
    pub vehicle: u16,
    pub keyframe: u64,
}

/// A stored keyframe, announced when its vehicle stores it.
#[derive(Clone, Debug, PartialEq)]
pub struct KeyframeRecord {
    pub keyframe: u64,
    /// On the sender's clock.
    pub t_ns: i64,
    /// The sender's world the keyframe was taken in.
    pub world: u32,
    /// The frame `frame_from_body` is in: the sender's output frame when it stored it.
    pub frame: WorldIdentity,
    /// Frame (ENU) ← FLU body.
    pub frame_from_body: Isometry3<f64>,
    /// The whole-image descriptor, sent as f16.
    pub descriptor: Vec<f32>,
}

/// A loop its sender verified, between two keyframes of the fleet.
#[derive(Clone, Debug, PartialEq)]
pub struct LoopRecord {
    pub query: KeyframeIdentity,
    pub matched: KeyframeIdentity,
    /// Query FLU body ← matched FLU body.
    pub query_from_matched: Isometry3<f64>,
    pub inliers: u32,
    /// Where the inliers lie, in the query body frame (m): the join rule's scene support.
    pub support: PointSpread,
}

/// The rectified left camera features are measured in.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraRecord {
    pub width_px: u32,
    pub height_px: u32,
    pub f_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub baseline_m: f64,
    /// FLU body ← rectified left camera.
    pub body_from_cam: Isometry3<f64>,
}

/// A keyframe's ORB features, served on request.
#[derive(Clone, Debug, PartialEq)]
pub struct FeaturesRecord {
    pub keyframe: u64,
    pub camera: CameraRecord,
    pub keypoints_px: Vec<[f32; 2]>,
    /// Along the optical axis (m); NaN where stereo gave none.
    pub depth_m: Vec<f32>,
    pub descriptors: Vec<[u8; 32]>,
}

/// One record and its sender.
#[derive(Clone, Debug, PartialEq)]
pub struct FleetRecord {
    pub sender: u16,
    pub body: RecordBody,
}

#[derive(Clone, Debug, PartialEq)]
pub enum RecordBody {
    Keyframe(KeyframeRecord),
    Loop(LoopRecord),
    Features(FeaturesRecord),
}

/// Record kinds, as the header's byte says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RecordKind {
    Keyframe = 1,
    Loop = 2,
    Features = 3,
}

impl RecordKind {
    fn from_byte(b: u8) -> Option<RecordKind> {
        match b {
            1 => Some(RecordKind::Keyframe),
            2 => Some(RecordKind::Loop),
            3 => Some(RecordKind::Features),
            _ => None,
        }
    }

    /// The largest body of this kind.
    pub fn max_body_bytes(self) -> usize {
        match self {
            RecordKind::Keyframe => KEYFRAME_FIXED + 2 * MAX_DESCRIPTOR_DIM,
            RecordKind::Loop => LOOP_BODY,
            RecordKind::Features => FEATURES_FIXED + FEATURE_BYTES * MAX_FEATURES,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            RecordKind::Keyframe => "keyframe",
            RecordKind::Loop => "loop",
            RecordKind::Features => "features",
        }
    }
}

/// The largest record of any kind (bytes): a receiver drops anything longer unread.
pub fn max_record_bytes() -> usize {
    HEADER_BYTES + RecordKind::Features.max_body_bytes()
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FleetRecordError {
    #[error("{len} bytes: shorter than the {HEADER_BYTES}-byte header")]
    Short { len: usize },
    #[error("magic {0:02x?} is not RLFT")]
    Magic([u8; 4]),
    #[error("layout version {0}; this relocd reads version {VERSION}")]
    Version(u8),
    #[error("record kind {0} is unknown")]
    Kind(u8),
    #[error("{kind} record: the header says {said} body bytes, {got} came")]
    Length {
        kind: &'static str,
        said: usize,
        got: usize,
    },
    #[error("{kind} record: {got} body bytes, over the kind's bound of {max}")]
    TooLong {
        kind: &'static str,
        got: usize,
        max: usize,
    },
    #[error("{kind} record: field {field}: {why}")]
    Field {
        kind: &'static str,
        field: &'static str,
        why: String,
    },
}

/// A body being read: every read is bounds-checked.
struct Reader<'a> {
    data: &'a [u8],
    kind: &'static str,
}

impl<'a> Reader<'a> {
    fn bad(&self, field: &'static str, why: impl Into<String>) -> FleetRecordError {
        FleetRecordError::Field {
            kind: self.kind,
            field,
            why: why.into(),
        }
    }

    fn take<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], FleetRecordError> {
        let Some((head, rest)) = self.data.split_first_chunk::<N>() else {
            return Err(self.bad(field, "the body ends inside it"));
        };
        self.data = rest;
        Ok(*head)
    }

    fn u16(&mut self, f: &'static str) -> Result<u16, FleetRecordError> {
        self.take(f).map(u16::from_le_bytes)
    }
    fn u32(&mut self, f: &'static str) -> Result<u32, FleetRecordError> {
        self.take(f).map(u32::from_le_bytes)
    }
    fn u64(&mut self, f: &'static str) -> Result<u64, FleetRecordError> {
        self.take(f).map(u64::from_le_bytes)
    }
    fn i64(&mut self, f: &'static str) -> Result<i64, FleetRecordError> {
        self.take(f).map(i64::from_le_bytes)
    }
    fn f32(&mut self, f: &'static str) -> Result<f32, FleetRecordError> {
        self.take(f).map(f32::from_le_bytes)
    }

    fn f64_finite(&mut self, f: &'static str) -> Result<f64, FleetRecordError> {
        let v = f64::from_le_bytes(self.take(f)?);
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.bad(f, format!("{v} is not finite")))
        }
    }

    fn keyframe_id(&mut self, f: &'static str) -> Result<u64, FleetRecordError> {
        let id = self.u64(f)?;
        if id >= MAX_KEYFRAME_ID {
            return Err(self.bad(f, format!("{id} is not below 2^44")));
        }
        Ok(id)
    }

    /// A translation (f64 x, y, z in m) and a unit quaternion (f32 w, x, y, z).
    fn pose(&mut self, f: &'static str) -> Result<Isometry3<f64>, FleetRecordError> {
        let t = Vector3::new(
            self.f64_finite(f)?,
            self.f64_finite(f)?,
            self.f64_finite(f)?,
        );
        let mut q = [0.0f64; 4];
        for v in &mut q {
            *v = f64::from(self.f32(f)?);
        }
        let q = Quaternion::new(q[0], q[1], q[2], q[3]);
        let n = q.norm();
        if !n.is_finite() || (n - 1.0).abs() > 1e-3 {
            return Err(self.bad(f, format!("quaternion norm {n} is not 1")));
        }
        Ok(Isometry3::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_quaternion(q),
        ))
    }

    fn identity(&mut self, f: &'static str) -> Result<KeyframeIdentity, FleetRecordError> {
        Ok(KeyframeIdentity {
            vehicle: self.u16(f)?,
            keyframe: self.keyframe_id(f)?,
        })
    }

    fn camera(&mut self) -> Result<CameraRecord, FleetRecordError> {
        let width_px = self.u32("camera.width_px")?;
        let height_px = self.u32("camera.height_px")?;
        if !(16..=8192).contains(&width_px) || !(16..=8192).contains(&height_px) {
            return Err(self.bad(
                "camera.width_px",
                format!("{width_px}x{height_px} is outside 16..8192 px"),
            ));
        }
        let f_px = self.f64_finite("camera.f_px")?;
        let cx_px = self.f64_finite("camera.cx_px")?;
        let cy_px = self.f64_finite("camera.cy_px")?;
        let baseline_m = self.f64_finite("camera.baseline_m")?;
        if f_px <= 0.0 || baseline_m <= 0.0 {
            return Err(self.bad(
                "camera.f_px",
                format!("focal {f_px} px and baseline {baseline_m} m must be positive"),
            ));
        }
        let t = Vector3::new(
            self.f64_finite("camera.body_from_cam")?,
            self.f64_finite("camera.body_from_cam")?,
            self.f64_finite("camera.body_from_cam")?,
        );
        let mut q = [0.0; 4];
        for v in &mut q {
            *v = self.f64_finite("camera.body_from_cam")?;
        }
        let q = Quaternion::new(q[0], q[1], q[2], q[3]);
        if (q.norm() - 1.0).abs() > 1e-6 {
            return Err(self.bad("camera.body_from_cam", "quaternion norm is not 1"));
        }
        Ok(CameraRecord {
            width_px,
            height_px,
            f_px,
            cx_px,
            cy_px,
            baseline_m,
            body_from_cam: Isometry3::from_parts(
                Translation3::from(t),
                UnitQuaternion::from_quaternion(q),
            ),
        })
    }

    fn end(&self) -> Result<(), FleetRecordError> {
        if self.data.is_empty() {
            Ok(())
        } else {
            Err(self.bad(
                "end",
                format!("{} bytes after the last field", self.data.len()),
            ))
        }
    }
}

/// A body being written.
#[derive(Default)]
struct Writer(Vec<u8>);

impl Writer {
    fn put(&mut self, b: &[u8]) {
        self.0.extend_from_slice(b);
    }

    fn pose(&mut self, p: &Isometry3<f64>) {
        let t = p.translation.vector;
        for v in [t.x, t.y, t.z] {
            self.put(&v.to_le_bytes());
        }
        let q = p.rotation.quaternion();
        for v in [q.w, q.i, q.j, q.k] {
            self.put(&(v as f32).to_le_bytes());
        }
    }

    fn identity(&mut self, k: &KeyframeIdentity) {
        self.put(&k.vehicle.to_le_bytes());
        self.put(&k.keyframe.to_le_bytes());
    }
}

impl FleetRecord {
    pub fn kind(&self) -> RecordKind {
        match self.body {
            RecordBody::Keyframe(_) => RecordKind::Keyframe,
            RecordBody::Loop(_) => RecordKind::Loop,
            RecordBody::Features(_) => RecordKind::Features,
        }
    }

    /// The record as bytes, header first.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = Writer::default();
        match &self.body {
            RecordBody::Keyframe(k) => {
                w.put(&k.keyframe.to_le_bytes());
                w.put(&k.t_ns.to_le_bytes());
                w.put(&k.world.to_le_bytes());
                w.put(&k.frame.vehicle.to_le_bytes());
                w.put(&k.frame.world.to_le_bytes());
                w.pose(&k.frame_from_body);
                w.put(&(k.descriptor.len() as u16).to_le_bytes());
                w.put(&[DESCRIPTOR_F16]);
                for v in &k.descriptor {
                    w.put(&half::f16::from_f32(*v).to_le_bytes());
                }
            }
            RecordBody::Loop(l) => {
                w.identity(&l.query);
                w.identity(&l.matched);
                w.pose(&l.query_from_matched);
                w.put(&l.inliers.to_le_bytes());
                w.put(&(l.support.count.min(u32::MAX as usize) as u32).to_le_bytes());
                for v in l.support.mean.iter() {
                    w.put(&v.to_le_bytes());
                }
                let s = &l.support.scatter;
                for (r, c) in SCATTER_UPPER {
                    w.put(&s[(r, c)].to_le_bytes());
                }
            }
            RecordBody::Features(f) => {
                w.put(&f.keyframe.to_le_bytes());
                let c = &f.camera;
                w.put(&c.width_px.to_le_bytes());
                w.put(&c.height_px.to_le_bytes());
                for v in [c.f_px, c.cx_px, c.cy_px, c.baseline_m] {
                    w.put(&v.to_le_bytes());
                }
                let t = c.body_from_cam.translation.vector;
                let q = c.body_from_cam.rotation.quaternion();
                for v in [t.x, t.y, t.z, q.w, q.i, q.j, q.k] {
                    w.put(&v.to_le_bytes());
                }
                w.put(&(f.keypoints_px.len() as u32).to_le_bytes());
                for ((p, d), desc) in f.keypoints_px.iter().zip(&f.depth_m).zip(&f.descriptors) {
                    w.put(&p[0].to_le_bytes());
                    w.put(&p[1].to_le_bytes());
                    w.put(&d.to_le_bytes());
                    w.put(desc);
                }
            }
        }
        let body = w.0;
        let mut out = Vec::with_capacity(HEADER_BYTES + body.len());
        out.extend_from_slice(&MAGIC);
        out.push(VERSION);
        out.push(self.kind() as u8);
        out.extend_from_slice(&self.sender.to_le_bytes());
        out.extend_from_slice(&(body.len() as u32).to_le_bytes());
        out.extend_from_slice(&body);
        out
    }

    /// Reads and checks one record. Nothing is allocated before the length has been checked
    /// against the kind's bound and the body's own counts against its length.
    pub fn decode(data: &[u8]) -> Result<FleetRecord, FleetRecordError> {
        let Some((header, body)) = data.split_first_chunk::<HEADER_BYTES>() else {
            return Err(FleetRecordError::Short { len: data.len() });
        };
        let magic = [header[0], header[1], header[2], header[3]];
        if magic != MAGIC {
            return Err(FleetRecordError::Magic(magic));
        }
        if header[4] != VERSION {
            return Err(FleetRecordError::Version(header[4]));
        }
        let kind = RecordKind::from_byte(header[5]).ok_or(FleetRecordError::Kind(header[5]))?;
        let sender = u16::from_le_bytes([header[6], header[7]]);
        let said = u32::from_le_bytes([header[8], header[9], header[10], header[11]]) as usize;
        let max = kind.max_body_bytes();
        if body.len() > max {
            return Err(FleetRecordError::TooLong {
                kind: kind.name(),
                got: body.len(),
                max,
            });
        }
        if said != body.len() {
            return Err(FleetRecordError::Length {
                kind: kind.name(),
                said,
                got: body.len(),
            });
        }
        let mut r = Reader {
            data: body,
            kind: kind.name(),
        };
        let body = match kind {
            RecordKind::Keyframe => RecordBody::Keyframe(read_keyframe(&mut r)?),
            RecordKind::Loop => RecordBody::Loop(read_loop(&mut r)?),
            RecordKind::Features => RecordBody::Features(read_features(&mut r)?),
        };
        r.end()?;
        Ok(FleetRecord { sender, body })
    }
}

/// The scatter matrix is symmetric: its upper triangle goes on the wire.
const SCATTER_UPPER: [(usize, usize); 6] = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];

fn read_keyframe(r: &mut Reader) -> Result<KeyframeRecord, FleetRecordError> {
    let keyframe = r.keyframe_id("keyframe")?;
    let t_ns = r.i64("t_ns")?;
    let world = r.u32("world")?;
    let frame = WorldIdentity {
        vehicle: r.u16("frame.vehicle")?,
        world: r.u32("frame.world")?,
    };
    let frame_from_body = r.pose("frame_from_body")?;
    let dim = r.u16("descriptor.dim")? as usize;
    let encoding = r.take::<1>("descriptor.encoding")?[0];
    if encoding != DESCRIPTOR_F16 {
        return Err(r.bad("descriptor.encoding", format!("{encoding} is not 1 (f16)")));
    }
    if dim == 0 || dim > MAX_DESCRIPTOR_DIM || r.data.len() != 2 * dim {
        return Err(r.bad(
            "descriptor.dim",
            format!(
                "{dim} elements (1..={MAX_DESCRIPTOR_DIM}) with {} bytes left",
                r.data.len()
            ),
        ));
    }
    let mut descriptor = Vec::with_capacity(dim);
    for _ in 0..dim {
        let v = half::f16::from_le_bytes(r.take("descriptor")?).to_f32();
        if !v.is_finite() {
            return Err(r.bad("descriptor", format!("{v} is not finite")));
        }
        descriptor.push(v);
    }
    Ok(KeyframeRecord {
        keyframe,
        t_ns,
        world,
        frame,
        frame_from_body,
        descriptor,
    })
}

fn read_loop(r: &mut Reader) -> Result<LoopRecord, FleetRecordError> {
    let query = r.identity("query")?;
    let matched = r.identity("matched")?;
    if query == matched {
        return Err(r.bad("matched", "a keyframe cannot close a loop with itself"));
    }
    let query_from_matched = r.pose("query_from_matched")?;
    let inliers = r.u32("inliers")?;
    let count = r.u32("support.count")? as usize;
    let mean = Vector3::new(
        r.f64_finite("support.mean")?,
        r.f64_finite("support.mean")?,
        r.f64_finite("support.mean")?,
    );
    let mut scatter = Matrix3::zeros();
    for (row, col) in SCATTER_UPPER {
        let v = r.f64_finite("support.scatter")?;
        scatter[(row, col)] = v;
        scatter[(col, row)] = v;
    }
    if (0..3).any(|i| scatter[(i, i)] < 0.0) {
        return Err(r.bad("support.scatter", "a negative variance"));
    }
    Ok(LoopRecord {
        query,
        matched,
        query_from_matched,
        inliers,
        support: PointSpread {
            count,
            mean,
            scatter,
        },
    })
}

fn read_features(r: &mut Reader) -> Result<FeaturesRecord, FleetRecordError> {
    let keyframe = r.keyframe_id("keyframe")?;
    let camera = r.camera()?;
    let n = r.u32("count")? as usize;
    if n > MAX_FEATURES || r.data.len() != n * FEATURE_BYTES {
        return Err(r.bad(
            "count",
            format!(
                "{n} features (at most {MAX_FEATURES}) with {} bytes left",
                r.data.len()
            ),
        ));
    }
    let (w, h) = (camera.width_px as f32, camera.height_px as f32);
    let mut keypoints_px = Vec::with_capacity(n);
    let mut depth_m = Vec::with_capacity(n);
    let mut descriptors = Vec::with_capacity(n);
    for _ in 0..n {
        let p = [r.f32("keypoint")?, r.f32("keypoint")?];
        if !(p[0] >= 0.0 && p[0] < w && p[1] >= 0.0 && p[1] < h) {
            return Err(r.bad("keypoint", format!("{p:?} lies outside the {w}x{h} image")));
        }
        let d = r.f32("depth_m")?;
        if !d.is_nan() && (!d.is_finite() || d <= 0.0) {
            return Err(r.bad("depth_m", format!("{d} is neither positive nor NaN")));
        }
        keypoints_px.push(p);
        depth_m.push(d);
        descriptors.push(r.take::<32>("descriptor")?);
    }
    Ok(FeaturesRecord {
        keyframe,
        camera,
        keypoints_px,
        depth_m,
        descriptors,
    })
}

/// The key expressions of `docs/fleet.md`, under `relocd/fleet/v1`.
pub mod keys {
    /// Every key starts with this.
    pub const ROOT: &str = "relocd/fleet/v1";

    /// Keyframe records of `vehicle` (put).
    pub fn keyframes(vehicle: u16) -> String {
        format!("{ROOT}/{vehicle}/keyframe")
    }
    /// Loop records of `vehicle` (put).
    pub fn loops(vehicle: u16) -> String {
        format!("{ROOT}/{vehicle}/loop")
    }
    /// The queryable of `vehicle`'s features: `.../features/KEYFRAME`.
    pub fn features(vehicle: u16, keyframe: u64) -> String {
        format!("{ROOT}/{vehicle}/features/{keyframe}")
    }
    /// The queryable of everything `vehicle` has announced (keyframes then loops), for a peer
    /// that catches up.
    pub fn history(vehicle: u16) -> String {
        format!("{ROOT}/{vehicle}/history")
    }
    /// `vehicle`'s liveliness token.
    pub fn alive(vehicle: u16) -> String {
        format!("{ROOT}/{vehicle}/alive")
    }

    /// The sender vehicle a key names (`relocd/fleet/v1/VEHICLE/...`), if it is one of ours.
    pub fn vehicle_of(key: &str) -> Option<u16> {
        let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
        rest.split('/').next()?.parse().ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keyframe() -> FleetRecord {
        FleetRecord {
            sender: 2,
            body: RecordBody::Keyframe(KeyframeRecord {
                keyframe: 41,
                t_ns: 1_500_000_000,
                world: 1,
                frame: WorldIdentity {
                    vehicle: 1,
                    world: 0,
                },
                frame_from_body: Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::z() * 0.7),
                descriptor: (0..512).map(|i| ((i as f32) * 0.01).sin() * 0.1).collect(),
            }),
        }
    }

    fn features() -> FleetRecord {
        FleetRecord {
            sender: 2,
            body: RecordBody::Features(FeaturesRecord {
                keyframe: 41,
                camera: CameraRecord {
                    width_px: 752,
                    height_px: 480,
                    f_px: 435.2,
                    cx_px: 367.2,
                    cy_px: 252.2,
                    baseline_m: 0.11,
                    body_from_cam: Isometry3::new(Vector3::x() * 0.05, Vector3::y() * 0.1),
                },
                keypoints_px: vec![[10.0, 20.0], [700.5, 400.25]],
                depth_m: vec![2.5, f32::NAN],
                descriptors: vec![[7; 32], [200; 32]],
            }),
        }
    }

    #[test]
    fn a_keyframe_record_is_at_most_1_5_kb_and_reads_back_within_f16() {
        let r = keyframe();
        let bytes = r.encode();
        assert!(bytes.len() <= 1536, "{} bytes", bytes.len());
        assert_eq!(bytes.len(), HEADER_BYTES + KEYFRAME_FIXED + 1024);
        let back = FleetRecord::decode(&bytes).unwrap();
        let (RecordBody::Keyframe(a), RecordBody::Keyframe(b)) = (&r.body, &back.body) else {
            panic!("kind changed");
        };
        assert_eq!(back.sender, 2);
        assert_eq!(
            (a.keyframe, a.t_ns, a.world, a.frame),
            (b.keyframe, b.t_ns, b.world, b.frame)
        );
        assert!(
            (a.frame_from_body.translation.vector - b.frame_from_body.translation.vector).norm()
                < 1e-12
        );
        assert!(
            a.frame_from_body
                .rotation
                .angle_to(&b.frame_from_body.rotation)
                < 1e-6
        );
        for (x, y) in a.descriptor.iter().zip(&b.descriptor) {
            assert!((x - y).abs() <= 1e-3 * x.abs().max(1e-2), "{x} became {y}");
        }
    }

    #[test]
    fn features_and_loops_read_back_exactly() {
        let f = features();
        let back = FleetRecord::decode(&f.encode()).unwrap();
        let (RecordBody::Features(a), RecordBody::Features(b)) = (&f.body, &back.body) else {
            panic!("kind changed");
        };
        assert_eq!(a.keypoints_px, b.keypoints_px);
        assert_eq!(a.descriptors, b.descriptors);
        assert!(b.depth_m[1].is_nan() && b.depth_m[0] == 2.5);
        let l = FleetRecord {
            sender: 3,
            body: RecordBody::Loop(LoopRecord {
                query: KeyframeIdentity {
                    vehicle: 3,
                    keyframe: 9,
                },
                matched: KeyframeIdentity {
                    vehicle: 1,
                    keyframe: 4,
                },
                query_from_matched: Isometry3::new(Vector3::x(), Vector3::z() * 0.3),
                inliers: 80,
                support: PointSpread::of([
                    Vector3::new(1.0, 2.0, 3.0),
                    Vector3::new(-1.0, 0.0, 4.0),
                ]),
            }),
        };
        let back = FleetRecord::decode(&l.encode()).unwrap();
        let (RecordBody::Loop(a), RecordBody::Loop(b)) = (&l.body, &back.body) else {
            panic!("kind changed");
        };
        assert_eq!(
            (a.query, a.matched, a.inliers),
            (b.query, b.matched, b.inliers)
        );
        assert_eq!(a.support.count, b.support.count);
        assert!((a.support.scatter - b.support.scatter).norm() < 1e-12);
    }

    #[test]
    fn malformed_records_name_what_is_wrong() {
        let good = keyframe().encode();
        assert_eq!(
            FleetRecord::decode(&good[..5]),
            Err(FleetRecordError::Short { len: 5 })
        );
        let mut m = good.clone();
        m[0] = b'X';
        assert!(matches!(
            FleetRecord::decode(&m),
            Err(FleetRecordError::Magic(_))
        ));
        let mut m = good.clone();
        m[4] = 9;
        assert_eq!(FleetRecord::decode(&m), Err(FleetRecordError::Version(9)));
        let mut m = good.clone();
        m[5] = 77;
        assert_eq!(FleetRecord::decode(&m), Err(FleetRecordError::Kind(77)));
        // A truncated body: the header's length no longer agrees.
        let e = FleetRecord::decode(&good[..good.len() - 1]).unwrap_err();
        assert!(matches!(e, FleetRecordError::Length { .. }), "{e}");
        // An oversized one is refused on its length alone.
        let mut big = good[..HEADER_BYTES].to_vec();
        big.resize(HEADER_BYTES + RecordKind::Keyframe.max_body_bytes() + 1, 0);
        assert!(matches!(
            FleetRecord::decode(&big),
            Err(FleetRecordError::TooLong { .. })
        ));
        // A NaN in the pose.
        let mut m = good.clone();
        m[HEADER_BYTES + 26..HEADER_BYTES + 34].copy_from_slice(&f64::NAN.to_le_bytes());
        let e = FleetRecord::decode(&m).unwrap_err().to_string();
        assert!(
            e.contains("frame_from_body") && e.contains("not finite"),
            "{e}"
        );
        // A keypoint outside the image.
        let f = features().encode();
        let mut m = f.clone();
        let first_kp = HEADER_BYTES + FEATURES_FIXED;
        m[first_kp..first_kp + 4].copy_from_slice(&5000f32.to_le_bytes());
        let e = FleetRecord::decode(&m).unwrap_err().to_string();
        assert!(e.contains("keypoint") && e.contains("outside"), "{e}");
    }

    #[test]
    fn keys_name_their_vehicle() {
        assert_eq!(keys::vehicle_of(&keys::keyframes(7)), Some(7));
        assert_eq!(keys::vehicle_of(&keys::features(12, 99)), Some(12));
        assert_eq!(keys::vehicle_of("relocd/fleet/v1/x/keyframe"), None);
        assert_eq!(keys::vehicle_of("other/7/keyframe"), None);
    }
}
