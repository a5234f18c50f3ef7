//! The messages of a flight recording: their ROS 2 message definitions (MCAP's `ros2msg`
//! schema encoding, so that Foxglove and any rosbag2 tool decode them from the file alone) and
//! their little-endian CDR encoding.
//!
//! Views use Foxglove's well-known schemas (`foxglove_msgs/msg/...`: poses, images, the scene's
//! loop edges, frame transforms, logs). What a replay needs exactly is in relocd's own
//! `relocd_msgs/msg/...` types: every field of the iceoryx2 input as received, so that NaN and
//! malformed input come back bit for bit. Field names and types of the Foxglove schemas follow
//! Foxglove's published definitions (github.com/foxglove/schemas, `ros_foxglove_msgs/ros2`).

use crate::ipc::{KeyframeHeader, VioSample};
use crate::ros2_msg::cdr::{CdrError, CdrReader, CdrWriter, Encoding};

/// A schema as an MCAP file declares it.
#[derive(Debug)]
pub struct Schema {
    pub name: &'static str,
    /// The message definition with its dependencies (`MSG:` sections), see [`Schema::text`].
    main: &'static str,
    deps: &'static [(&'static str, &'static str)],
}

impl Schema {
    /// The `ros2msg` schema data: the main definition, then each dependency after a line of
    /// `=` and a `MSG: package/Type` line (the layout rosbag2 writes).
    pub fn text(&self) -> String {
        let mut t = self.main.to_string();
        for (name, def) in self.deps {
            t.push_str(&"=".repeat(80));
            t.push_str(&format!("\nMSG: {name}\n{def}"));
        }
        t
    }

    /// Whether `text` (a file's schema data) declares the layout this schema decodes: the same
    /// fields, types, constants and dependencies in the same order. Comments and blank lines
    /// do not count, so a recording stays readable when only a comment changed.
    pub fn layout_matches(&self, text: &str) -> bool {
        fn layout(t: &str) -> Vec<String> {
            t.lines()
                .map(|l| {
                    l.split('#')
                        .next()
                        .unwrap_or("")
                        .split_whitespace()
                        .collect::<Vec<_>>()
                        .join(" ")
                })
                .filter(|l| !l.is_empty())
                .collect()
        }
        layout(text) == layout(&self.text())
    }
}

const TIME: (&str, &str) = (
    "builtin_interfaces/Time",
    "# Seconds and nanoseconds since the clock's epoch.\nint32 sec\nuint32 nanosec\n",
);
const DURATION: (&str, &str) = ("builtin_interfaces/Duration", "int32 sec\nuint32 nanosec\n");
const POINT: (&str, &str) = ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n");
const VECTOR3: (&str, &str) = ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n");
const QUATERNION: (&str, &str) = (
    "geometry_msgs/Quaternion",
    "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
);
const POSE: (&str, &str) = (
    "geometry_msgs/Pose",
    "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
);
const COLOR: (&str, &str) = (
    "foxglove_msgs/Color",
    "# RGBA, each 0 to 1.\nfloat64 r\nfloat64 g\nfloat64 b\nfloat64 a\n",
);
const KEY_VALUE: (&str, &str) = ("foxglove_msgs/KeyValuePair", "string key\nstring value\n");
const FRAME_TRANSFORM: (&str, &str) = (
    "foxglove_msgs/FrameTransform",
    "# The child frame's pose in the parent frame.\nbuiltin_interfaces/Time timestamp\nstring parent_frame_id\nstring child_frame_id\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
);

/// `foxglove_msgs/msg/PoseInFrame`: the corrected pose sent to the autopilot (ENU/FLU, in the
/// frame `world_N` of its world set's reference).
pub static POSE_IN_FRAME: Schema = Schema {
    name: "foxglove_msgs/msg/PoseInFrame",
    main: "builtin_interfaces/Time timestamp\nstring frame_id\ngeometry_msgs/Pose pose\n",
    deps: &[TIME, POSE, POINT, QUATERNION],
};

/// `foxglove_msgs/msg/RawImage`: a keyframe image (mono8).
pub static RAW_IMAGE: Schema = Schema {
    name: "foxglove_msgs/msg/RawImage",
    main: "builtin_interfaces/Time timestamp\nstring frame_id\nuint32 width\nuint32 height\nstring encoding\n# Bytes per row.\nuint32 step\nuint8[] data\n",
    deps: &[TIME],
};

/// `foxglove_msgs/msg/Log`: the pilot's events (what goes out as `STATUSTEXT`).
pub static LOG: Schema = Schema {
    name: "foxglove_msgs/msg/Log",
    main: "builtin_interfaces/Time timestamp\nuint8 UNKNOWN=0\nuint8 DEBUG=1\nuint8 INFO=2\nuint8 WARNING=3\nuint8 ERROR=4\nuint8 FATAL=5\nuint8 level\nstring message\nstring name\nstring file\nuint32 line\n",
    deps: &[TIME],
};

/// `foxglove_msgs/msg/FrameTransforms`: each world's place in its set's reference world, after
/// a pose-graph update (`world_R` ← `world_N`).
pub static FRAME_TRANSFORMS: Schema = Schema {
    name: "foxglove_msgs/msg/FrameTransforms",
    main: "foxglove_msgs/FrameTransform[] transforms\n",
    deps: &[FRAME_TRANSFORM, TIME, VECTOR3, QUATERNION],
};

/// `foxglove_msgs/msg/SceneUpdate`: a verified loop as a line between its two keyframes.
pub static SCENE_UPDATE: Schema = Schema {
    name: "foxglove_msgs/msg/SceneUpdate",
    main: "foxglove_msgs/SceneEntityDeletion[] deletions\nfoxglove_msgs/SceneEntity[] entities\n",
    deps: &[
        (
            "foxglove_msgs/SceneEntityDeletion",
            "builtin_interfaces/Time timestamp\nuint8 MATCHING_ID=0\nuint8 ALL=1\nuint8 type\nstring id\n",
        ),
        (
            "foxglove_msgs/SceneEntity",
            "builtin_interfaces/Time timestamp\nstring frame_id\nstring id\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\nfoxglove_msgs/KeyValuePair[] metadata\nfoxglove_msgs/ArrowPrimitive[] arrows\nfoxglove_msgs/CubePrimitive[] cubes\nfoxglove_msgs/SpherePrimitive[] spheres\nfoxglove_msgs/CylinderPrimitive[] cylinders\nfoxglove_msgs/LinePrimitive[] lines\nfoxglove_msgs/TriangleListPrimitive[] triangles\nfoxglove_msgs/TextPrimitive[] texts\nfoxglove_msgs/ModelPrimitive[] models\n",
        ),
        (
            "foxglove_msgs/ArrowPrimitive",
            "geometry_msgs/Pose pose\nfloat64 shaft_length\nfloat64 shaft_diameter\nfloat64 head_length\nfloat64 head_diameter\nfoxglove_msgs/Color color\n",
        ),
        (
            "foxglove_msgs/CubePrimitive",
            "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 size\nfoxglove_msgs/Color color\n",
        ),
        (
            "foxglove_msgs/SpherePrimitive",
            "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 size\nfoxglove_msgs/Color color\n",
        ),
        (
            "foxglove_msgs/CylinderPrimitive",
            "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 size\nfloat64 bottom_scale\nfloat64 top_scale\nfoxglove_msgs/Color color\n",
        ),
        (
            "foxglove_msgs/LinePrimitive",
            "uint8 LINE_STRIP=0\nuint8 LINE_LOOP=1\nuint8 LINE_LIST=2\nuint8 type\ngeometry_msgs/Pose pose\nfloat64 thickness\nbool scale_invariant\ngeometry_msgs/Point[] points\nfoxglove_msgs/Color color\nfoxglove_msgs/Color[] colors\nuint32[] indices\n",
        ),
        (
            "foxglove_msgs/TriangleListPrimitive",
            "geometry_msgs/Pose pose\ngeometry_msgs/Point[] points\nfoxglove_msgs/Color color\nfoxglove_msgs/Color[] colors\nuint32[] indices\n",
        ),
        (
            "foxglove_msgs/TextPrimitive",
            "geometry_msgs/Pose pose\nbool billboard\nfloat64 font_size\nbool scale_invariant\nfoxglove_msgs/Color color\nstring text\n",
        ),
        (
            "foxglove_msgs/ModelPrimitive",
            "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nfoxglove_msgs/Color color\nbool use_embedded_materials\nstring url\nstring mime_type\nuint8[] data\n",
        ),
        KEY_VALUE,
        COLOR,
        TIME,
        DURATION,
        POSE,
        POINT,
        VECTOR3,
        QUATERNION,
    ],
};

/// `relocd_msgs/msg/VioSample`: one VIO sample exactly as received (before validation).
pub static VIO_SAMPLE: Schema = Schema {
    name: "relocd_msgs/msg/VioSample",
    main: "# relocd::VioSample as received over iceoryx2 (docs/ipc.md), before validation.\n# World frame ENU, body FLU; time in nanoseconds on the VIO clock.\nuint64 timestamp_ns\nuint32 session_id\nuint32 tracked_features\nfloat64[3] position_world_m\nfloat64[4] orientation_world_body_xyzw\nfloat64[3] velocity_world_mps\n# x, y, z (m^2), roll, pitch, yaw (rad^2); NaN first: not provided.\nfloat32[6] pose_covariance_diag\n",
    deps: &[],
};

/// `relocd_msgs/msg/KeyframeIn`: a keyframe's header as received; its images, when recorded,
/// follow as `RawImage`s on the left and right image topics with the same MCAP sequence.
pub static KEYFRAME_IN: Schema = Schema {
    name: "relocd_msgs/msg/KeyframeIn",
    main: "# relocd::KeyframeHeader as received over iceoryx2 (docs/ipc.md), before validation.\nuint64 timestamp_ns\nuint32 session_id\nuint32 width\nuint32 height\nuint32 stride_bytes\nuint32 pixel_format\nuint32 tracked_features\nfloat64[3] position_world_m\nfloat64[4] orientation_world_body_xyzw\n# Bytes of the payload that came with the header (both images).\nuint64 payload_bytes\n# The daemon's input validation took it.\nbool accepted\n# Its stereo pair follows at full size on the image topics (the same sequence number).\nbool images_follow\n",
    deps: &[],
};

/// `relocd_msgs/msg/LoopVerdict`: a loop candidate and the geometric check's verdict.
pub static LOOP_VERDICT: Schema = Schema {
    name: "relocd_msgs/msg/LoopVerdict",
    main: "# Time of the query keyframe (VIO clock).\nbuiltin_interfaces/Time timestamp\nuint64 query_id\nuint64 matched_id\nint64 query_t_ns\nint64 matched_t_ns\nuint32 query_world\nuint32 matched_world\nfloat32 score\nbool accepted\n# Why it was rejected (a geometry code); empty when accepted.\nstring reason\nuint32 pnp_inliers\n# Accepted: see geometry.min_view_agreement; how far the inliers reach (m).\nfloat64 view_agreement\nfloat64 support_m\nint32 turned_yaw_deg\n# Accepted: the matched keyframe's FLU body in the query's (m, quaternion x y z w).\nfloat64[3] query_from_matched_m\nfloat64[4] query_from_matched_xyzw\n",
    deps: &[TIME],
};

/// `relocd_msgs/msg/WorldMerge`: a world joined another world's set.
pub static WORLD_MERGE: Schema = Schema {
    name: "relocd_msgs/msg/WorldMerge",
    main: "# Time of the merging loop's query keyframe (VIO clock).\nbuiltin_interfaces/Time timestamp\nuint32 world\nuint32 previous_reference\nuint32 reference\nuint64 query_id\nuint64 matched_id\n# direct, or chained (breadth-first through other worlds).\nstring link\n",
    deps: &[TIME],
};

/// `relocd_msgs/msg/MavlinkFrame`: one MAVLink 2 frame as sent to the autopilot (signed when
/// the link signs).
pub static MAVLINK_FRAME: Schema = Schema {
    name: "relocd_msgs/msg/MavlinkFrame",
    main: "# When it was sent (this computer's clock).\nbuiltin_interfaces/Time timestamp\nuint32 msgid\nuint8[] frame\n",
    deps: &[TIME],
};

fn time(w: &mut CdrWriter, t_ns: i64) {
    let t = t_ns.max(0);
    w.i32((t / 1_000_000_000).min(i64::from(i32::MAX)) as i32);
    w.u32((t % 1_000_000_000) as u32);
}

fn pose(w: &mut CdrWriter, p: [f64; 3], q_xyzw: [f64; 4]) {
    p.iter().chain(q_xyzw.iter()).for_each(|x| w.f64(*x));
}

pub fn pose_in_frame(t_ns: i64, frame: &str, p: [f64; 3], q_xyzw: [f64; 4]) -> Vec<u8> {
    let mut w = CdrWriter::encapsulated(96);
    time(&mut w, t_ns);
    w.string(frame);
    pose(&mut w, p, q_xyzw);
    w.finish()
}

/// A mono8 image of `rows` rows of `step` bytes; `fill` writes the `rows * step` pixel bytes.
pub fn raw_image(
    t_ns: i64,
    frame: &str,
    (width, height, step): (u32, u32, u32),
    fill: impl FnOnce(&mut [u8]),
) -> Vec<u8> {
    let len = height as usize * step as usize;
    let mut w = CdrWriter::encapsulated(len + 64);
    time(&mut w, t_ns);
    w.string(frame);
    w.u32(width);
    w.u32(height);
    w.string("mono8");
    w.u32(step);
    w.bytes_with(len, fill);
    w.finish()
}

pub fn log(t_ns: i64, level: u8, message: &str) -> Vec<u8> {
    let mut w = CdrWriter::encapsulated(64 + message.len());
    time(&mut w, t_ns);
    w.u8(level);
    w.string(message);
    w.string("relocd");
    w.string("");
    w.u32(0);
    w.finish()
}

/// One transform of [`frame_transforms`]: parent, child, translation, rotation x y z w.
pub type Transform = (String, String, [f64; 3], [f64; 4]);

pub fn frame_transforms(t_ns: i64, transforms: &[Transform]) -> Vec<u8> {
    let mut w = CdrWriter::encapsulated(16 + 128 * transforms.len());
    w.u32(transforms.len() as u32);
    for (parent, child, t, q) in transforms {
        time(&mut w, t_ns);
        w.string(parent);
        w.string(child);
        pose(&mut w, *t, *q);
    }
    w.finish()
}

/// A loop edge: one entity `id` in `frame`, a line from `a` to `b`, with metadata.
pub fn loop_edge(
    t_ns: i64,
    frame: &str,
    id: &str,
    (a, b): ([f64; 3], [f64; 3]),
    metadata: &[(&str, String)],
) -> Vec<u8> {
    let mut w = CdrWriter::encapsulated(512);
    w.u32(0); // deletions
    w.u32(1); // entities
    time(&mut w, t_ns);
    w.string(frame);
    w.string(id);
    time(&mut w, 0); // lifetime 0: until replaced
    w.bool(false); // frame_locked
    w.u32(metadata.len() as u32);
    for (k, v) in metadata {
        w.string(k);
        w.string(v);
    }
    (0..4).for_each(|_| w.u32(0)); // arrows, cubes, spheres, cylinders
    w.u32(1); // lines
    w.u8(2); // LINE_LIST
    pose(&mut w, [0.0; 3], [0.0, 0.0, 0.0, 1.0]);
    w.f64(2.0); // thickness, px
    w.bool(true); // scale_invariant
    w.u32(2);
    a.iter().chain(b.iter()).for_each(|x| w.f64(*x));
    [1.0, 0.6, 0.0, 1.0].iter().for_each(|x| w.f64(*x)); // orange
    w.u32(0); // colors
    w.u32(0); // indices
    (0..3).for_each(|_| w.u32(0)); // triangles, texts, models
    w.finish()
}

pub fn vio_sample(s: &VioSample) -> Vec<u8> {
    let mut w = CdrWriter::encapsulated(128);
    w.u64(s.timestamp_ns);
    w.u32(s.session_id);
    w.u32(s.tracked_features);
    s.position_world_m
        .iter()
        .chain(&s.orientation_world_body_xyzw)
        .chain(&s.velocity_world_mps)
        .for_each(|x| w.f64(*x));
    s.pose_covariance_diag.iter().for_each(|x| w.f32(*x));
    w.finish()
}

/// The CDR body of an MCAP `cdr` message, or why it is not one.
fn body(data: &[u8]) -> Result<(Encoding, &[u8]), CdrError> {
    Encoding::split_encapsulated(data)
}

pub fn decode_vio_sample(data: &[u8]) -> Result<VioSample, CdrError> {
    let (enc, b) = body(data)?;
    let mut r = CdrReader::new(b, enc);
    let mut s = VioSample {
        timestamp_ns: r.u64("timestamp_ns")?,
        session_id: r.u32("session_id")?,
        tracked_features: r.u32("tracked_features")?,
        position_world_m: r.f64_array("position_world_m")?,
        orientation_world_body_xyzw: r.f64_array("orientation_world_body_xyzw")?,
        velocity_world_mps: r.f64_array("velocity_world_mps")?,
        pose_covariance_diag: [0.0; 6],
    };
    for x in &mut s.pose_covariance_diag {
        *x = r.f32("pose_covariance_diag")?;
    }
    Ok(s)
}

/// What a `KeyframeIn` message says besides the header.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeInfo {
    pub payload_bytes: u64,
    pub accepted: bool,
    pub images_follow: bool,
}

pub fn keyframe_in(h: &KeyframeHeader, info: KeyframeInfo) -> Vec<u8> {
    let mut w = CdrWriter::encapsulated(128);
    w.u64(h.timestamp_ns);
    for x in [
        h.session_id,
        h.width,
        h.height,
        h.stride_bytes,
        h.pixel_format,
        h.tracked_features,
    ] {
        w.u32(x);
    }
    h.position_world_m
        .iter()
        .chain(&h.orientation_world_body_xyzw)
        .for_each(|x| w.f64(*x));
    w.u64(info.payload_bytes);
    w.bool(info.accepted);
    w.bool(info.images_follow);
    w.finish()
}

pub fn decode_keyframe_in(data: &[u8]) -> Result<(KeyframeHeader, KeyframeInfo), CdrError> {
    let (enc, b) = body(data)?;
    let mut r = CdrReader::new(b, enc);
    let h = KeyframeHeader {
        timestamp_ns: r.u64("timestamp_ns")?,
        session_id: r.u32("session_id")?,
        width: r.u32("width")?,
        height: r.u32("height")?,
        stride_bytes: r.u32("stride_bytes")?,
        pixel_format: r.u32("pixel_format")?,
        tracked_features: r.u32("tracked_features")?,
        position_world_m: r.f64_array("position_world_m")?,
        orientation_world_body_xyzw: r.f64_array("orientation_world_body_xyzw")?,
    };
    let info = KeyframeInfo {
        payload_bytes: r.u64("payload_bytes")?,
        accepted: r.bool("accepted")?,
        images_follow: r.bool("images_follow")?,
    };
    Ok((h, info))
}

/// The pixels of a recorded `RawImage`, with its row length.
pub fn decode_raw_image(data: &[u8]) -> Result<(u32, u32, u32, &[u8]), CdrError> {
    let (enc, b) = body(data)?;
    let mut r = CdrReader::new(b, enc);
    r.i32("timestamp.sec")?;
    r.u32("timestamp.nanosec")?;
    r.string("frame_id")?;
    let width = r.u32("width")?;
    let height = r.u32("height")?;
    let encoding = r.string("encoding")?;
    if encoding != "mono8" {
        return Err(CdrError::Invalid {
            field: "encoding",
            message: format!("expected mono8, found {encoding:?}"),
        });
    }
    let step = r.u32("step")?;
    let data = r.bytes("data")?;
    if data.len() as u64 != u64::from(step) * u64::from(height) {
        return Err(CdrError::Invalid {
            field: "data",
            message: format!(
                "{} bytes, expected step {step} x height {height}",
                data.len()
            ),
        });
    }
    Ok((width, height, step, data))
}

/// A checked loop candidate, as the report lists accepted loops and the recording writes
/// every verdict.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoopRecord {
    pub query_id: u64,
    pub matched_id: u64,
    pub query_t_ns: i64,
    pub matched_t_ns: i64,
    pub query_world: u32,
    pub matched_world: u32,
    pub score: f32,
    pub pnp_inliers: u32,
    /// Share of the query's features that the loop's pose puts on a like feature of the
    /// matched keyframe (see `geometry.min_view_agreement`).
    pub view_agreement: f64,
    /// How far its inliers' 3-D points reach: standard deviation along their main axis (m).
    pub support_m: f64,
    /// Yaw (deg) of the query's turned view the loop was verified on; 0: the plain check.
    pub turned_yaw_deg: i32,
    /// The measured pose of the matched keyframe's FLU body in the query keyframe's FLU body:
    /// position (m) and orientation quaternion (x, y, z, w).
    pub query_from_matched_m: [f64; 3],
    pub query_from_matched_xyzw: [f64; 4],
}

/// A loop verdict as recorded: what a replay compares. A rejected candidate carries its pair
/// and score, and no measure (zeros, identity orientation).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Verdict {
    pub record: LoopRecord,
    pub accepted: bool,
    /// Why it was rejected (a geometry code); empty when accepted.
    pub reason: String,
}

pub fn loop_verdict(v: &Verdict) -> Vec<u8> {
    let r = &v.record;
    let mut w = CdrWriter::encapsulated(176 + v.reason.len());
    time(&mut w, r.query_t_ns);
    w.u64(r.query_id);
    w.u64(r.matched_id);
    w.i64(r.query_t_ns);
    w.i64(r.matched_t_ns);
    w.u32(r.query_world);
    w.u32(r.matched_world);
    w.f32(r.score);
    w.bool(v.accepted);
    w.string(&v.reason);
    w.u32(r.pnp_inliers);
    w.f64(r.view_agreement);
    w.f64(r.support_m);
    w.i32(r.turned_yaw_deg);
    r.query_from_matched_m
        .iter()
        .chain(&r.query_from_matched_xyzw)
        .for_each(|x| w.f64(*x));
    w.finish()
}

pub fn decode_loop_verdict(data: &[u8]) -> Result<Verdict, CdrError> {
    let (enc, b) = body(data)?;
    let mut r = CdrReader::new(b, enc);
    r.i32("timestamp.sec")?;
    r.u32("timestamp.nanosec")?;
    let (query_id, matched_id) = (r.u64("query_id")?, r.u64("matched_id")?);
    let (query_t_ns, matched_t_ns) = (r.i64("query_t_ns")?, r.i64("matched_t_ns")?);
    let (query_world, matched_world) = (r.u32("query_world")?, r.u32("matched_world")?);
    let score = r.f32("score")?;
    let accepted = r.bool("accepted")?;
    let reason = r.string("reason")?.to_string();
    let record = LoopRecord {
        query_id,
        matched_id,
        query_t_ns,
        matched_t_ns,
        query_world,
        matched_world,
        score,
        pnp_inliers: r.u32("pnp_inliers")?,
        view_agreement: r.f64("view_agreement")?,
        support_m: r.f64("support_m")?,
        turned_yaw_deg: r.i32("turned_yaw_deg")?,
        query_from_matched_m: r.f64_array("query_from_matched_m")?,
        query_from_matched_xyzw: r.f64_array("query_from_matched_xyzw")?,
    };
    Ok(Verdict {
        record,
        accepted,
        reason,
    })
}

/// A world that joined another set, as the report lists it and the recording writes it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MergeRecord {
    pub world: u32,
    pub previous_reference: u32,
    pub reference: u32,
    /// Time of the query keyframe of the merging loop (ns, VIO clock).
    pub t_ns: i64,
    pub query_id: u64,
    pub matched_id: u64,
    /// `direct` or `chained` (breadth-first through other worlds).
    pub link: String,
}

pub fn world_merge(m: &MergeRecord) -> Vec<u8> {
    let mut w = CdrWriter::encapsulated(64);
    time(&mut w, m.t_ns);
    w.u32(m.world);
    w.u32(m.previous_reference);
    w.u32(m.reference);
    w.u64(m.query_id);
    w.u64(m.matched_id);
    w.string(&m.link);
    w.finish()
}

pub fn decode_world_merge(data: &[u8]) -> Result<MergeRecord, CdrError> {
    let (enc, b) = body(data)?;
    let mut r = CdrReader::new(b, enc);
    let sec = r.i32("timestamp.sec")?;
    let nsec = r.u32("timestamp.nanosec")?;
    Ok(MergeRecord {
        t_ns: i64::from(sec) * 1_000_000_000 + i64::from(nsec),
        world: r.u32("world")?,
        previous_reference: r.u32("previous_reference")?,
        reference: r.u32("reference")?,
        query_id: r.u64("query_id")?,
        matched_id: r.u64("matched_id")?,
        link: r.string("link")?.to_string(),
    })
}

pub fn mavlink_frame(t_ns: i64, frame: &[u8]) -> Vec<u8> {
    // MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, then the 24-bit message id.
    let msgid = match frame {
        [0xFD, _, _, _, _, _, _, a, b, c, ..] => u32::from_le_bytes([*a, *b, *c, 0]),
        _ => u32::MAX,
    };
    let mut w = CdrWriter::encapsulated(32 + frame.len());
    time(&mut w, t_ns);
    w.u32(msgid);
    w.bytes(frame);
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_schema_layout_ignores_comments_and_not_types() {
        let ours = VIO_SAMPLE.text();
        assert!(VIO_SAMPLE.layout_matches(&ours));
        assert!(VIO_SAMPLE.layout_matches(&ours.replace("# World frame ENU", "# world: ENU")));
        assert!(
            !VIO_SAMPLE.layout_matches(
                &ours.replace("uint32 tracked_features", "uint16 tracked_features")
            )
        );
        assert!(!VIO_SAMPLE.layout_matches(&format!("{ours}uint8 extra\n")));
    }

    #[test]
    fn vio_samples_round_trip_bit_for_bit_nan_included() {
        let s = VioSample {
            timestamp_ns: 1_403_715_273_262_142_976,
            session_id: 3,
            tracked_features: 120,
            position_world_m: [1.0, -2.5, f64::NAN],
            orientation_world_body_xyzw: [0.0, 0.0, 0.38268343236, 0.92387953251],
            velocity_world_mps: [0.1, 0.2, f64::INFINITY],
            pose_covariance_diag: [f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0],
        };
        let back = decode_vio_sample(&vio_sample(&s)).unwrap();
        assert_eq!(back.timestamp_ns, s.timestamp_ns);
        assert!(back.position_world_m[2].is_nan());
        assert!(back.pose_covariance_diag[0].is_nan());
        assert_eq!(back.velocity_world_mps[2], f64::INFINITY);
        assert_eq!(
            back.orientation_world_body_xyzw,
            s.orientation_world_body_xyzw
        );
    }

    #[test]
    fn keyframe_headers_and_images_round_trip() {
        let h = KeyframeHeader {
            timestamp_ns: 42,
            session_id: 1,
            width: 5,
            height: 2,
            stride_bytes: 8,
            pixel_format: 0,
            tracked_features: 77,
            position_world_m: [1.0, 2.0, 3.0],
            orientation_world_body_xyzw: [0.0, 0.0, 0.0, 1.0],
        };
        let info = KeyframeInfo {
            payload_bytes: 32,
            accepted: true,
            images_follow: true,
        };
        assert_eq!(
            decode_keyframe_in(&keyframe_in(&h, info)).unwrap(),
            (h, info)
        );
        let pixels: Vec<u8> = (0..16).collect();
        let m = raw_image(42, "camera_left", (5, 2, 8), |d| d.copy_from_slice(&pixels));
        let (w, hh, step, data) = decode_raw_image(&m).unwrap();
        assert_eq!((w, hh, step, data), (5, 2, 8, pixels.as_slice()));
    }

    #[test]
    fn verdicts_and_merges_round_trip() {
        let v = Verdict {
            record: LoopRecord {
                query_id: 90,
                matched_id: 12,
                query_t_ns: 9_000_000_001,
                matched_t_ns: 1_200_000_000,
                query_world: 1,
                matched_world: 0,
                score: 0.83,
                pnp_inliers: 41,
                view_agreement: 0.37,
                support_m: 1.25,
                turned_yaw_deg: 30,
                query_from_matched_m: [0.5, -0.25, 0.125],
                query_from_matched_xyzw: [0.0, 0.0, 0.6, 0.8],
            },
            accepted: true,
            reason: String::new(),
        };
        assert_eq!(decode_loop_verdict(&loop_verdict(&v)).unwrap(), v);
        let m = MergeRecord {
            t_ns: 9_000_000_001,
            world: 2,
            previous_reference: 2,
            reference: 0,
            query_id: 90,
            matched_id: 12,
            link: "chained".to_string(),
        };
        assert_eq!(decode_world_merge(&world_merge(&m)).unwrap(), m);
    }

    #[test]
    fn schema_text_lists_each_dependency_once_after_a_separator() {
        let t = SCENE_UPDATE.text();
        assert!(t.starts_with("foxglove_msgs/SceneEntityDeletion[] deletions"));
        for dep in [
            "foxglove_msgs/LinePrimitive",
            "geometry_msgs/Point",
            "foxglove_msgs/Color",
        ] {
            assert_eq!(t.matches(&format!("MSG: {dep}\n")).count(), 1, "{dep}");
        }
        assert_eq!(t.matches(&"=".repeat(80)).count(), SCENE_UPDATE.deps.len());
    }
}
