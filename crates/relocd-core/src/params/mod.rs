//! Typed daemon parameters: one table declares every tunable with its unit, range, default and
//! MAVLink `param_id`, and everything else (the struct, YAML loading with per-field errors, the
//! documented `params/default.yaml`, the ground-station view) is derived from that table, so the
//! documentation cannot drift from the code. What a ground station sets is kept apart, in the
//! overrides file of the state folder ([`overrides`]).

pub mod overrides;

use std::fmt;
use std::path::Path;

use serde_norway::Value as Yaml;

/// Longest `param_id` the MAVLink parameter protocol carries (`PARAM_VALUE.param_id`, `char[16]`).
pub const MAV_PARAM_ID_LEN: usize = 16;

/// A parameter value in its loosely typed form, as YAML and the MAVLink parameter protocol see it.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Real(f64),
    Int(i64),
    Bool(bool),
    Text(String),
}

impl fmt::Display for Value {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Value::Real(x) => write!(f, "{x}"),
            Value::Int(x) => write!(f, "{x}"),
            Value::Bool(x) => write!(f, "{x}"),
            Value::Text(s) => write!(f, "{s:?}"),
        }
    }
}

/// What values a parameter accepts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Kind {
    /// A real number within `[min, max]`.
    Real {
        min: f64,
        max: f64,
    },
    /// An integer within `[min, max]`.
    Int {
        min: i64,
        max: i64,
    },
    Bool,
    /// Free text; `non_empty` forbids "".
    Text {
        non_empty: bool,
    },
    /// One of a fixed set of words; sent over MAVLink as the word's index.
    Choice(&'static [&'static str]),
    /// MAVLink system ids 1..255, comma-separated (a single one may be written as a number).
    SystemIds,
    /// An IP address, or empty for "chosen automatically".
    IpAddress,
    /// A file or folder, or empty; relative paths are taken from the folder of the parameters
    /// file that sets them, so a file means the same wherever `relocd` is started.
    FilePath,
}

impl Kind {
    /// Human-readable range, as printed by `relocd params list` and written into the YAML docs.
    pub fn range_text(&self) -> String {
        match self {
            Kind::Real { min, max } => format!("[{min}, {max}]"),
            Kind::Int { min, max } => format!("[{min}, {max}]"),
            Kind::Bool => "true | false".to_string(),
            Kind::Text { non_empty: true } => "non-empty text".to_string(),
            Kind::Text { non_empty: false } => "text (may be empty)".to_string(),
            Kind::Choice(words) => words.join(" | "),
            Kind::SystemIds => "system ids 1..255, comma-separated".to_string(),
            Kind::IpAddress => "an IPv4 or IPv6 address, or empty".to_string(),
            Kind::FilePath => "a path (relative: from this file's folder), or empty".to_string(),
        }
    }

    fn expected(&self) -> String {
        match self {
            Kind::Real { .. } => format!("a number in {}", self.range_text()),
            Kind::Int { .. } => format!("an integer in {}", self.range_text()),
            Kind::Bool => "true or false".to_string(),
            Kind::Text { .. } | Kind::SystemIds | Kind::IpAddress | Kind::FilePath => {
                self.range_text()
            }
            Kind::Choice(_) => format!("one of {}", self.range_text()),
        }
    }

    /// Checks a value against this kind and normalises it (an integral real for an `Int`, an
    /// integer for a `Real`). The error says what was expected.
    pub fn accept(&self, v: &Value) -> Result<Value, String> {
        let bad = || Err(format!("expected {}, found {v}", self.expected()));
        match (self, v) {
            (Kind::Real { min, max }, Value::Real(_) | Value::Int(_)) => {
                let x = match v {
                    Value::Real(x) => *x,
                    Value::Int(i) => *i as f64,
                    _ => return bad(),
                };
                if !x.is_finite() || x < *min || x > *max {
                    return Err(format!("{x} is outside the range {}", self.range_text()));
                }
                Ok(Value::Real(x))
            }
            (Kind::Int { min, max }, Value::Int(_) | Value::Real(_)) => {
                let i = match v {
                    Value::Int(i) => *i,
                    Value::Real(x) if x.fract() == 0.0 && x.abs() < 9.0e15 => *x as i64,
                    _ => return bad(),
                };
                if i < *min || i > *max {
                    return Err(format!("{i} is outside the range {}", self.range_text()));
                }
                Ok(Value::Int(i))
            }
            (Kind::Bool, Value::Bool(b)) => Ok(Value::Bool(*b)),
            (Kind::Text { non_empty }, Value::Text(s)) => {
                if *non_empty && s.is_empty() {
                    return Err("must not be empty".to_string());
                }
                Ok(v.clone())
            }
            (Kind::FilePath, Value::Text(_)) => Ok(v.clone()),
            (Kind::Choice(words), Value::Text(s)) if words.contains(&s.as_str()) => Ok(v.clone()),
            (Kind::SystemIds, Value::Int(i)) => Kind::SystemIds.accept(&Value::Text(i.to_string())),
            (Kind::SystemIds, Value::Text(s)) => {
                let ids = parse_system_ids(s)?;
                Ok(Value::Text(
                    ids.iter().map(u8::to_string).collect::<Vec<_>>().join(", "),
                ))
            }
            (Kind::IpAddress, Value::Text(s)) => {
                if s.is_empty() || s.parse::<std::net::IpAddr>().is_ok() {
                    Ok(v.clone())
                } else {
                    Err(format!("{s:?} is not an IP address"))
                }
            }
            _ => bad(),
        }
    }
}

/// The ids of a [`Kind::SystemIds`] text; the error names the bad one.
pub fn parse_system_ids(text: &str) -> Result<Vec<u8>, String> {
    let ids: Result<Vec<u8>, String> = text
        .split(',')
        .map(str::trim)
        .map(|w| {
            w.parse::<u8>()
                .ok()
                .filter(|i| *i > 0)
                .ok_or_else(|| format!("{w:?} is not a system id in 1..255"))
        })
        .collect();
    let ids = ids?;
    if ids.is_empty() {
        return Err("at least one system id is needed".to_string());
    }
    Ok(ids)
}

/// A Rust type that can hold a parameter.
pub trait ParamType: Sized + Clone + PartialEq + fmt::Debug {
    fn from_value(v: &Value) -> Option<Self>;
    fn to_value(&self) -> Value;
}

impl ParamType for f64 {
    fn from_value(v: &Value) -> Option<Self> {
        match v {
            Value::Real(x) => Some(*x),
            _ => None,
        }
    }
    fn to_value(&self) -> Value {
        Value::Real(*self)
    }
}

impl ParamType for u32 {
    fn from_value(v: &Value) -> Option<Self> {
        match v {
            Value::Int(i) => u32::try_from(*i).ok(),
            _ => None,
        }
    }
    fn to_value(&self) -> Value {
        Value::Int(i64::from(*self))
    }
}

impl ParamType for u8 {
    fn from_value(v: &Value) -> Option<Self> {
        match v {
            Value::Int(i) => u8::try_from(*i).ok(),
            _ => None,
        }
    }
    fn to_value(&self) -> Value {
        Value::Int(i64::from(*self))
    }
}

impl ParamType for bool {
    fn from_value(v: &Value) -> Option<Self> {
        match v {
            Value::Bool(b) => Some(*b),
            _ => None,
        }
    }
    fn to_value(&self) -> Value {
        Value::Bool(*self)
    }
}

impl ParamType for String {
    fn from_value(v: &Value) -> Option<Self> {
        match v {
            Value::Text(s) => Some(s.clone()),
            _ => None,
        }
    }
    fn to_value(&self) -> Value {
        Value::Text(self.clone())
    }
}

/// Declares an enum whose variants are the words of a `Kind::Choice` parameter.
macro_rules! param_choice {
    ($(#[doc = $doc:literal])* $name:ident { $($(#[doc = $vdoc:literal])* $variant:ident = $word:literal),+ $(,)? }) => {
        $(#[doc = $doc])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        pub enum $name { $($(#[doc = $vdoc])* $variant),+ }

        impl $name {
            /// The words accepted in YAML, in MAVLink index order.
            pub const WORDS: &'static [&'static str] = &[$($word),+];
            pub fn word(self) -> &'static str {
                match self { $($name::$variant => $word),+ }
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.word())
            }
        }

        impl ParamType for $name {
            fn from_value(v: &Value) -> Option<Self> {
                match v {
                    $(Value::Text(s) if s == $word => Some($name::$variant),)+
                    _ => None,
                }
            }
            fn to_value(&self) -> Value {
                Value::Text(self.word().to_string())
            }
        }
    };
}

param_choice! {
    /// How a flight recording's chunks are compressed.
    RecordCompression {
        None = "none",
        Lz4 = "lz4",
        Zstd = "zstd",
    }
}

param_choice! {
    /// Which MAVLink message carries the corrected pose to the autopilot.
    PoseMessage {
        /// `VISION_POSITION_ESTIMATE` (#102): position and attitude; ArduPilot's and PX4's classic input.
        VisionPositionEstimate = "vision_position_estimate",
        /// `ODOMETRY` (#331): pose and velocity with `quality` and `estimator_type`.
        Odometry = "odometry",
    }
}

param_choice! {
    /// What the daemon sends while the vehicle is kidnapped and no pose can be stood behind.
    KidnapOutput {
        /// Send no pose: the autopilot's EKF times the vision source out and falls back to its
        /// other sources (PX4: dead-reckoning timeout; ArduPilot: source switch or failsafe).
        Stop = "stop",
        /// Keep sending the new world's dead-reckoned VIO pose with the worst quality.
        DeadReckon = "dead_reckon",
    }
}

param_choice! {
    /// What the daemon does when the map file is damaged (truncated, bit-flipped, not a map).
    MapOnCorrupt {
        /// Refuse to run: the operator decides (the file is left untouched).
        Stop = "stop",
        /// Leave the damaged file untouched and start a fresh map beside it
        /// (`NAME.fresh-UNIXSECONDS.relocd`).
        Fresh = "fresh",
    }
}

param_choice! {
    /// Which keyframes of this run are added to the map file.
    MapKeep {
        /// Every keyframe the image stages process, with its worlds, loops and corrections.
        All = "all",
        /// None: the map is only read (relocalization into it, nothing added).
        None = "none",
    }
}

param_choice! {
    /// Which keyframes the map stores (its descriptor index, its features, its file).
    MapAdmission {
        /// A keyframe is stored when no stored keyframe of its world's set holds about the
        /// same view (`map.pass_*` within one pass, `map.cover_*` on a revisit), or while its
        /// world is kidnapped and not yet joined (its keyframes are the join's evidence).
        Coverage = "coverage",
        /// Every keyframe (the behaviour before admission: the map grows with the hours).
        All = "all",
    }
}

param_choice! {
    /// Which frame a fleet vehicle's autopilot output is in (docs/fleet.md).
    FleetOutputFrame {
        /// The fleet's: the frame of the lowest world identity among the worlds joined with
        /// this vehicle's (every vehicle computes the same); a join steps `reset_counter`.
        Fleet = "fleet",
        /// This vehicle's own: peers' frames rank after its worlds, so its output never moves
        /// to theirs; it still takes their keyframes as relocalization candidates.
        Own = "own",
    }
}

param_choice! {
    /// Where ONNX Runtime runs the descriptor network; the library must be built with it.
    ExecutionProvider {
        /// ONNX Runtime's own CPU kernels (every build).
        Cpu = "cpu",
        /// NVIDIA CUDA (onnxruntime-gpu, or NVIDIA's build for Jetson).
        Cuda = "cuda",
        /// NVIDIA TensorRT, with CUDA for what TensorRT does not take.
        Tensorrt = "tensorrt",
    }
}

param_choice! {
    /// Degrees of freedom optimised by the pose graph.
    GraphDof {
        /// Full SE(3) corrections.
        Six = "6dof",
        /// x, y, z and yaw only: roll and pitch are observable from gravity by the VIO's IMU.
        Four = "4dof",
    }
}

param_choice! {
    /// How the place-recognition index stores descriptors and searches them.
    IndexMode {
        /// f32 rows, exact dot products over every searchable keyframe.
        Exact = "exact",
        /// int8 rows with one f32 scale each (a quarter of the memory), every row scanned.
        Compact = "compact",
        /// 1-bit sign codes scanned by Hamming distance, the best shortlist re-ranked at f32.
        Approximate = "approximate",
    }
}

/// The static description of one parameter.
#[derive(Clone, Debug)]
pub struct ParamInfo {
    /// Dotted path in the YAML file, e.g. `place_recognition.threshold`.
    pub path: &'static str,
    /// MAVLink `param_id` (at most 16 characters), or `None` for parameters a ground station
    /// cannot change (text such as service names and file paths).
    pub mav_id: Option<&'static str>,
    pub kind: Kind,
    pub unit: &'static str,
    /// Whether a change takes effect in a running daemon (otherwise at the next start).
    pub live: bool,
    pub doc: &'static str,
}

/// One problem found while loading a parameters file.
#[derive(Clone, Debug, PartialEq)]
pub struct Problem {
    /// Dotted path of the offending key.
    pub path: String,
    pub message: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path, self.message)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ParamsError {
    #[error("cannot read parameters file {file}: {source}")]
    Read {
        file: String,
        source: std::io::Error,
    },
    #[error("{file} is not valid YAML: {message}")]
    Syntax { file: String, message: String },
    #[error("{file} has {} invalid parameter(s):\n  {}", problems.len(), problems.iter().map(|p| p.to_string()).collect::<Vec<_>>().join("\n  "))]
    Invalid {
        file: String,
        problems: Vec<Problem>,
    },
    #[error("cannot write {file}: {source}")]
    Write {
        file: String,
        source: std::io::Error,
    },
}

/// Error of a single `set` by path or MAVLink id.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SetError {
    #[error("no parameter named {0}")]
    Unknown(String),
    #[error("{path}: {message}")]
    Rejected { path: String, message: String },
}

fn yaml_to_value(y: &Yaml) -> Option<Value> {
    match y {
        Yaml::Bool(b) => Some(Value::Bool(*b)),
        Yaml::Number(n) => n
            .as_i64()
            .map(Value::Int)
            .or_else(|| n.as_f64().map(Value::Real)),
        Yaml::String(s) => Some(Value::Text(s.clone())),
        _ => None,
    }
}

fn describe_yaml(y: &Yaml) -> String {
    match y {
        Yaml::Null => "nothing (null)".to_string(),
        Yaml::Sequence(_) => "a list".to_string(),
        Yaml::Mapping(_) => "a mapping".to_string(),
        Yaml::Tagged(_) => "a tagged value".to_string(),
        other => format!("{other:?}"),
    }
}

fn value_to_yaml_text(v: &Value) -> String {
    match v {
        Value::Real(x) => {
            let s = format!("{x}");
            if s.contains(['.', 'e', 'i', 'N']) {
                s
            } else {
                format!("{s}.0")
            }
        }
        Value::Int(i) => i.to_string(),
        Value::Bool(b) => b.to_string(),
        Value::Text(s) => format!("{s:?}"),
    }
}

macro_rules! define_params {
    ($(
        $(#[doc = $sdoc:literal])*
        $section:ident : $sty:ident {
            $(
                $field:ident : $fty:ty = $default:expr,
                kind: $kind:expr, unit: $unit:literal, mav: $mav:expr, live: $live:literal,
                doc: $doc:literal;
            )*
        }
    )*) => {
        $(
            $(#[doc = $sdoc])*
            #[derive(Clone, Debug, PartialEq)]
            pub struct $sty { $(#[doc = $doc] pub $field: $fty,)* }

            impl Default for $sty {
                fn default() -> Self { Self { $($field: $default,)* } }
            }
        )*

        /// Every tunable of the daemon, grouped by pipeline stage.
        #[derive(Clone, Debug, PartialEq, Default)]
        pub struct Params { $(pub $section: $sty,)* }

        /// The parameter table, in file order.
        pub static PARAMS: &[ParamInfo] = &[
            $($(ParamInfo {
                path: concat!(stringify!($section), ".", stringify!($field)),
                mav_id: $mav,
                kind: $kind,
                unit: $unit,
                live: $live,
                doc: $doc,
            },)*)*
        ];

        /// Section names with their doc lines, in file order.
        static SECTIONS: &[(&str, &str)] = &[$((stringify!($section), concat!($($sdoc),*)),)*];

        impl Params {
            /// The current value of the parameter at `path`.
            pub fn get(&self, path: &str) -> Option<Value> {
                $($(
                    if path == concat!(stringify!($section), ".", stringify!($field)) {
                        return Some(ParamType::to_value(&self.$section.$field));
                    }
                )*)*
                None
            }

            /// Stores an already validated value; false if the path or the type does not fit.
            fn store(&mut self, path: &str, v: &Value) -> bool {
                $($(
                    if path == concat!(stringify!($section), ".", stringify!($field)) {
                        return match <$fty as ParamType>::from_value(v) {
                            Some(x) => { self.$section.$field = x; true }
                            None => false,
                        };
                    }
                )*)*
                false
            }
        }
    };
}

define_params! {
    /// iceoryx2 input from the VIO node.
    ipc: IpcParams {
        vio_service: String = "relocd/vio".to_string(),
            kind: Kind::Text { non_empty: true }, unit: "", mav: None, live: false,
            doc: "iceoryx2 service name of the VIO sample stream";
        keyframe_service: String = "relocd/keyframes".to_string(),
            kind: Kind::Text { non_empty: true }, unit: "", mav: None, live: false,
            doc: "iceoryx2 service name of the stereo keyframe stream";
        progress_service: String = String::new(),
            kind: Kind::Text { non_empty: false }, unit: "", mav: None, live: false,
            doc: "iceoryx2 service on which the daemon publishes how much input it has fully handled (the SITL replay's lockstep); empty: vio_service + \"/progress\"";
        pose_priority: u32 = 0,
            kind: Kind::Int { min: 0, max: 99 }, unit: "priority", mav: None, live: false,
            doc: "Linux real-time priority (SCHED_FIFO) of the threads on the pose path: the daemon's VIO input thread, and relocd bridge ros2's loop and odometry participant; needs CAP_SYS_NICE or systemd's LimitRTPRIO=; 0: ordinary scheduling";
    }
    /// The stereo camera of the keyframes and the image stages' queue.
    camera: CameraParams {
        calibration: String = String::new(),
            kind: Kind::FilePath, unit: "", mav: None, live: false,
            doc: "stereo calibration: a Kalibr camchain YAML or an EuRoC mav0 folder (cam0/ and cam1/sensor.yaml); empty: keyframes are validated and counted but no loops are closed";
        body_x_m: f64 = 0.0,
            kind: Kind::Real { min: -10.0, max: 10.0 }, unit: "m", mav: None, live: false,
            doc: "x (forward) of the calibration's body frame in the VIO's FLU body frame";
        body_y_m: f64 = 0.0,
            kind: Kind::Real { min: -10.0, max: 10.0 }, unit: "m", mav: None, live: false,
            doc: "y (left) of the calibration's body frame in the VIO's FLU body frame";
        body_z_m: f64 = 0.0,
            kind: Kind::Real { min: -10.0, max: 10.0 }, unit: "m", mav: None, live: false,
            doc: "z (up) of the calibration's body frame in the VIO's FLU body frame";
        body_roll_deg: f64 = 0.0,
            kind: Kind::Real { min: -180.0, max: 180.0 }, unit: "deg", mav: None, live: false,
            doc: "roll of the calibration's body frame in the VIO's FLU body frame (Z-Y-X Euler angles: yaw, then pitch, then roll)";
        body_pitch_deg: f64 = 0.0,
            kind: Kind::Real { min: -90.0, max: 90.0 }, unit: "deg", mav: None, live: false,
            doc: "pitch of the calibration's body frame in the VIO's FLU body frame";
        body_yaw_deg: f64 = 0.0,
            kind: Kind::Real { min: -180.0, max: 180.0 }, unit: "deg", mav: None, live: false,
            doc: "yaw of the calibration's body frame in the VIO's FLU body frame";
        queue_keyframes: u32 = 8,
            kind: Kind::Int { min: 1, max: 1000 }, unit: "keyframes", mav: None, live: false,
            doc: "keyframes waiting for the image stages; when full the oldest waiting one is dropped (and counted) so VIO output never waits";
    }
    /// Validation of VIO input and kidnap detection.
    vio: VioParams {
        max_speed_mps: f64 = 20.0,
            kind: Kind::Real { min: 0.1, max: 200.0 }, unit: "m/s", mav: Some("VIO_MAX_SPEED"), live: true,
            doc: "VIO samples implying a faster motion than this since the previous one are dropped as absurd jumps";
        clock_restart_s: f64 = 1.0,
            kind: Kind::Real { min: 0.001, max: 3600.0 }, unit: "s", mav: Some("VIO_CLK_RESTART"), live: true,
            doc: "a VIO sample this much earlier than the previous one of its session is a VIO that re-initialised with its clock restarted: a new world and a reset_counter step, as for a new session id; a smaller step back is a sample out of order and dropped";
        kidnap_min_feat: u32 = 10,
            kind: Kind::Int { min: 0, max: 10000 }, unit: "features", mav: Some("VIO_KID_FEAT"), live: true,
            doc: "tracked-feature count below which the vehicle counts as kidnapped (paper: 10)";
        kidnap_hold_s: f64 = 0.5,
            kind: Kind::Real { min: 0.0, max: 30.0 }, unit: "s", mav: Some("VIO_KID_HOLD"), live: true,
            doc: "how long the feature count must stay below kidnap_min_feat before a kidnap is declared";
    }
    /// Whole-image descriptor (ONNX Runtime).
    descriptor: DescriptorParams {
        model_path: String = String::new(),
            kind: Kind::FilePath, unit: "", mav: None, live: false,
            doc: "ONNX descriptor model; empty: the shipped relocd_netvlad_512.onnx (build/models/ in a checkout, /usr/share/relocd/models/ installed)";
        ort_library: String = String::new(),
            kind: Kind::FilePath, unit: "", mav: None, live: false,
            doc: "path of libonnxruntime.so; ORT_DYLIB_PATH, when set, wins; empty: in a checkout, its .venv's (an install has none of its own)";
        input_width: u32 = 320,
            kind: Kind::Int { min: 32, max: 4096 }, unit: "px", mav: None, live: false,
            doc: "width the keyframe is resized to before the descriptor network";
        input_height: u32 = 240,
            kind: Kind::Int { min: 32, max: 4096 }, unit: "px", mav: None, live: false,
            doc: "height the keyframe is resized to before the descriptor network";
        threads: u32 = 1,
            kind: Kind::Int { min: 1, max: 64 }, unit: "threads", mav: None, live: false,
            doc: "ONNX Runtime intra-op threads of the descriptor network";
        execution_provider: ExecutionProvider = ExecutionProvider::Cpu,
            kind: Kind::Choice(ExecutionProvider::WORDS), unit: "", mav: None, live: false,
            doc: "where ONNX Runtime runs the descriptor network: cpu, or cuda / tensorrt with a library built for them (start-up fails, naming this key, when the library lacks it)";
    }
    /// Store-and-compare loop candidates.
    place_recognition: PlaceRecognitionParams {
        exclude_recent: u32 = 150,
            kind: Kind::Int { min: 0, max: 100000 }, unit: "keyframes", mav: Some("PR_EXCL_RECENT"), live: true,
            doc: "the latest T keyframes of the same world are not searched (paper: T = 150)";
        threshold: f64 = 0.8,
            kind: Kind::Real { min: 0.0, max: 1.0 }, unit: "cosine similarity", mav: Some("PR_THRESHOLD"), live: true,
            doc: "best descriptor score needed for a loop hypothesis";
        consistent_queries: u32 = 3,
            kind: Kind::Int { min: 1, max: 20 }, unit: "queries", mav: Some("PR_CONSIST_N"), live: true,
            doc: "consecutive queries that must agree before a candidate is passed on (paper: 3)";
        consistency_window: u32 = 6,
            kind: Kind::Int { min: 0, max: 1000 }, unit: "keyframes", mav: Some("PR_CONSIST_WIN"), live: true,
            doc: "how close (in stored keyframes) the agreeing queries' matches must be to the first";
        reloc_candidates: u32 = 2,
            kind: Kind::Int { min: 0, max: 20 }, unit: "keyframes", mav: Some("PR_RELOC_N"), live: true,
            doc: "while the current world is alone (kidnapped, not yet joined to another), the best this many keyframes of other worlds go to the geometric check at every keyframe, with no consistency rule; 0: only the loop-closure rule";
        reloc_min_score: f64 = 0.35,
            kind: Kind::Real { min: 0.0, max: 1.0 }, unit: "cosine similarity", mav: Some("PR_RELOC_MIN"), live: true,
            doc: "score a relocalisation candidate needs at least (a floor under the ranking, not the gate: the geometric check and pose_graph.merge_min_loops are)";
        index_mode: IndexMode = IndexMode::Exact,
            kind: Kind::Choice(IndexMode::WORDS), unit: "", mav: None, live: false,
            doc: "descriptor storage and search: exact f32, compact int8, or approximate (sign codes + f32 re-rank)";
        approx_shortlist: u32 = 256,
            kind: Kind::Int { min: 1, max: 100000 }, unit: "keyframes", mav: None, live: false,
            doc: "approximate mode: keyframes re-ranked at f32 after the sign-code scan";
    }
    /// Loop-pair geometry: ORB, GMS, stereo, PnP RANSAC, 3-D alignment check.
    geometry: GeometryParams {
        orb_features: u32 = 1000,
            kind: Kind::Int { min: 100, max: 20000 }, unit: "features", mav: Some("GEO_ORB_FEAT"), live: true,
            doc: "ORB keypoints detected per image; a keyframe stores at most this many (about 44 bytes each)";
        orb_levels: u32 = 8,
            kind: Kind::Int { min: 1, max: 12 }, unit: "levels", mav: Some("GEO_ORB_LEVELS"), live: true,
            doc: "ORB pyramid levels (scale factor 1.2 each; OpenCV's default 8 spans 3.6x in scale); fewer levels cost less ORB time (docs/deployment.md) and match a smaller range of distances";
        stereo_row_px: f64 = 2.0,
            kind: Kind::Real { min: 0.0, max: 10.0 }, unit: "px", mav: Some("GEO_STEREO_ROW"), live: true,
            doc: "largest row difference of a left-right match in the rectified images (at pyramid level 0)";
        stereo_max_hamming: u32 = 64,
            kind: Kind::Int { min: 0, max: 256 }, unit: "bits", mav: Some("GEO_STEREO_HAM"), live: true,
            doc: "largest ORB descriptor distance of a left-right match";
        min_disparity_px: f64 = 2.0,
            kind: Kind::Real { min: 0.1, max: 100.0 }, unit: "px", mav: Some("GEO_MIN_DISP"), live: true,
            doc: "smaller disparities give no 3-D point (too far for a usable depth)";
        max_disparity_px: f64 = 160.0,
            kind: Kind::Real { min: 1.0, max: 1000.0 }, unit: "px", mav: Some("GEO_MAX_DISP"), live: true,
            doc: "larger disparities give no 3-D point (closer than the cameras can fuse)";
        gms_threshold: f64 = 6.0,
            kind: Kind::Real { min: 0.5, max: 20.0 }, unit: "", mav: Some("GEO_GMS_ALPHA"), live: true,
            doc: "GMS threshold factor alpha: support needed, in units of sqrt(mean matches per cell) (paper: 6)";
        gms_rotation: bool = true,
            kind: Kind::Bool, unit: "", mav: Some("GEO_GMS_ROT"), live: true,
            doc: "try GMS's eight 45-degree in-plane rotations of the neighbourhood";
        gms_scale: bool = true,
            kind: Kind::Bool, unit: "", mav: Some("GEO_GMS_SCALE"), live: true,
            doc: "try GMS's five relative grid scales (1/2 to 2)";
        pnp_reprojection_px: f64 = 2.0,
            kind: Kind::Real { min: 0.1, max: 20.0 }, unit: "px", mav: Some("GEO_PNP_PX"), live: true,
            doc: "PnP RANSAC inlier threshold on the reprojection error in keyframe B";
        pnp_disparity_sigma_px: f64 = 0.5,
            kind: Kind::Real { min: 0.0, max: 5.0 }, unit: "px", mav: Some("GEO_PNP_DISP"), live: true,
            doc: "standard deviation assumed for the stereo disparity of a keyframe's features: PnP discounts the part of each reprojection error that the 3-D point's depth uncertainty (z² σ / (f b) along its ray) explains, for the inlier test and the fit alike, so that a revisit from another angle, which sees those depth errors sideways, keeps its true matches; 0: plain pixel error";
        pnp_iterations: u32 = 200,
            kind: Kind::Int { min: 10, max: 10000 }, unit: "iterations", mav: Some("GEO_PNP_ITER"), live: true,
            doc: "PnP RANSAC samples at most (fewer once a clean sample is 99.9 % certain)";
        min_pnp_inliers: u32 = 40,
            kind: Kind::Int { min: 6, max: 10000 }, unit: "correspondences", mav: Some("GEO_MIN_INLIERS"), live: true,
            doc: "PnP RANSAC inliers below which a candidate is rejected (paper: 200; this default suits about 1000 stored features, with the view agreement, the ICP check and pose_graph.merge_min_loops behind it)";
        guided_min_inliers: u32 = 15,
            kind: Kind::Int { min: 0, max: 10000 }, unit: "correspondences", mav: Some("GEO_GUIDE_MIN"), live: true,
            doc: "a first PnP pose with at least this many inliers but fewer than min_pnp_inliers seeds a guided search (the like ORB feature within 10 px of where the pose puts each 3-D feature) and PnP again on what it finds; the candidate still needs min_pnp_inliers, the view agreement and the ICP check. 0, or a value at or above min_pnp_inliers: no guided search";
        turn_yaw_deg: f64 = 45.0,
            kind: Kind::Real { min: 0.0, max: 80.0 }, unit: "deg", mav: Some("GEO_TURN_DEG"), live: true,
            doc: "for the relocalisation rule's queries, ORB also runs on the query's left image turned left and right by this yaw (a rotation homography; depth by a stereo patch search), and a candidate the plain check finds too few inliers for is checked again, as strictly, from the old keyframe's 3-D features to each turned view: a revisit at a large heading change sees the old place foreshortened, which ORB matches poorly. Costs two ORB runs per relocalising keyframe; 0: off (turn_yaw_inner_deg has its own pair)";
        turn_yaw_inner_deg: f64 = 25.0,
            kind: Kind::Real { min: 0.0, max: 80.0 }, unit: "deg", mav: Some("GEO_TURN2_DEG"), live: true,
            doc: "a second pair of turned views, left and right by this yaw, checked after those of turn_yaw_deg: a revisit turned by less than turn_yaw_deg is foreshortened the other way in those. Two more ORB runs per relocalising keyframe; 0: off";
        min_view_agreement: f64 = 0.33,
            kind: Kind::Real { min: 0.0, max: 1.0 }, unit: "share of features", mav: Some("GEO_VIEW_AGREE"), live: true,
            doc: "under the PnP pose, the share of the query's 3-D features inside the matched image that must land within 6 px of a like ORB feature there: a pose that explains one picture (hanging in another room too) and not the view around it is rejected";
        icp_error_px: f64 = 3.0,
            kind: Kind::Real { min: 0.1, max: 50.0 }, unit: "px", mav: Some("GEO_ICP_PX"), live: true,
            doc: "3-D-3-D inlier threshold: distance of the two stereo measurements (u, v, disparity) in keyframe B";
        icp_iterations: u32 = 200,
            kind: Kind::Int { min: 10, max: 10000 }, unit: "iterations", mav: Some("GEO_ICP_ITER"), live: true,
            doc: "RANSAC samples of the 3-D-3-D alignment at most (fewer once a clean sample is 99.9 % certain)";
        min_icp_inliers: u32 = 30,
            kind: Kind::Int { min: 3, max: 10000 }, unit: "correspondences", mav: Some("GEO_ICP_MIN_INL"), live: true,
            doc: "3-D-3-D inliers below which a candidate is rejected";
        max_disagree_m: f64 = 0.1,
            kind: Kind::Real { min: 0.0, max: 10.0 }, unit: "m", mav: Some("GEO_DISAGREE_M"), live: true,
            doc: "largest translation difference between the PnP and the 3-D-3-D solutions";
        max_disagree_deg: f64 = 3.0,
            kind: Kind::Real { min: 0.0, max: 180.0 }, unit: "deg", mav: Some("GEO_DISAGREE_DEG"), live: true,
            doc: "largest rotation difference between the PnP and the 3-D-3-D solutions";
    }
    /// Worlds and the pose graph.
    pose_graph: PoseGraphParams {
        dof: GraphDof = GraphDof::Four,
            kind: Kind::Choice(GraphDof::WORDS), unit: "", mav: Some("PG_DOF"), live: false,
            doc: "degrees of freedom of the optimised corrections (4dof keeps the VIO's gravity-observed roll and pitch, and updates about twice as fast)";
        reset_jump_m: f64 = 0.1,
            kind: Kind::Real { min: 0.0, max: 100.0 }, unit: "m", mav: Some("PG_RESET_M"), live: true,
            doc: "a correction that moves the sent position by more than this counts as a jump (reset_counter steps)";
        reset_jump_deg: f64 = 2.0,
            kind: Kind::Real { min: 0.0, max: 180.0 }, unit: "deg", mav: Some("PG_RESET_DEG"), live: true,
            doc: "a correction that turns the sent attitude by more than this counts as a jump (reset_counter steps)";
        odom_sigma_m: f64 = 0.01,
            kind: Kind::Real { min: 1e-6, max: 10.0 }, unit: "m", mav: Some("PG_ODOM_M"), live: false,
            doc: "VIO translation noise per keyframe step; a chain of n steps gets sqrt(n) times this";
        odom_sigma_deg: f64 = 0.1,
            kind: Kind::Real { min: 1e-6, max: 90.0 }, unit: "deg", mav: Some("PG_ODOM_DEG"), live: false,
            doc: "VIO rotation noise per keyframe step; a chain of n steps gets sqrt(n) times this";
        odom_drift_pct: f64 = 2.0,
            kind: Kind::Real { min: 0.0, max: 100.0 }, unit: "% of distance", mav: Some("PG_DRIFT_PCT"), live: false,
            doc: "systematic VIO translation drift; adds this share of the distance travelled to an odometry chain's noise";
        odom_yaw_drift_deg_per_m: f64 = 0.3,
            kind: Kind::Real { min: 0.0, max: 90.0 }, unit: "deg/m", mav: Some("PG_DRIFT_YAW"), live: false,
            doc: "systematic VIO rotation drift per metre travelled, added to an odometry chain's noise";
        loop_sigma_m: f64 = 0.05,
            kind: Kind::Real { min: 1e-6, max: 10.0 }, unit: "m", mav: Some("PG_LOOP_M"), live: false,
            doc: "translation noise of a verified loop's relative pose";
        loop_sigma_deg: f64 = 1.0,
            kind: Kind::Real { min: 1e-6, max: 90.0 }, unit: "deg", mav: Some("PG_LOOP_DEG"), live: false,
            doc: "rotation noise of a verified loop's relative pose";
        switch_prior_sigma: f64 = 1.0,
            kind: Kind::Real { min: 0.01, max: 100.0 }, unit: "", mav: Some("PG_SW_SIGMA"), live: false,
            doc: "std of the prior holding each loop's switch at 1 (Sunderhauf & Protzel: 1); smaller trusts loops more";
        switch_off_below: f64 = 0.5,
            kind: Kind::Real { min: 0.0, max: 1.0 }, unit: "", mav: Some("PG_SW_OFF"), live: false,
            doc: "a loop whose optimised switch falls below this is reported as switched off";
        max_iterations: u32 = 10,
            kind: Kind::Int { min: 1, max: 1000 }, unit: "iterations", mav: Some("PG_MAX_ITER"), live: false,
            doc: "Levenberg-Marquardt iterations per graph update (warm-started from the previous solution)";
        stop_rel_decrease: f64 = 1e-3,
            kind: Kind::Real { min: 0.0, max: 1.0 }, unit: "", mav: Some("PG_STOP_REL"), live: false,
            doc: "an update stops iterating once an iteration lowers the graph error by less than this fraction";
        node_merge_kf: u32 = 5,
            kind: Kind::Int { min: 0, max: 10000 }, unit: "keyframes", mav: Some("PG_NODE_MERGE"), live: false,
            doc: "a loop keyframe this close after a graph node is attached to that node (fewer nodes, faster updates); keep it below min_loop_gap";
        merge_min_loops: u32 = 2,
            kind: Kind::Int { min: 1, max: 10 }, unit: "loops", mav: Some("PG_MERGE_LOOPS"), live: false,
            doc: "verified loops, each from another query keyframe, that must agree on the world-to-world transform before two worlds are joined (a join is permanent); 1: the first loop joins";
        merge_min_support_m: f64 = 0.3,
            kind: Kind::Real { min: 0.0, max: 100.0 }, unit: "m", mav: Some("PG_MERGE_SPREAD"), live: false,
            doc: "how far the inlier 3-D points of the agreeing loops of a join must reach together (standard deviation along their main axis): loops that all rest on one small object, such as a poster that also hangs elsewhere, are not independent evidence; 0: no such test";
        merge_agree_m: f64 = 0.3,
            kind: Kind::Real { min: 0.0, max: 100.0 }, unit: "m", mav: Some("PG_MERGE_M"), live: false,
            doc: "largest distance between where two loops' world-to-world transforms put the newer loop's matched keyframe, for them to agree";
        merge_agree_deg: f64 = 3.0,
            kind: Kind::Real { min: 0.0, max: 180.0 }, unit: "deg", mav: Some("PG_MERGE_DEG"), live: false,
            doc: "largest rotation between two loops' world-to-world transforms, for them to agree";
        min_loop_gap: u32 = 20,
            kind: Kind::Int { min: 1, max: 1000000 }, unit: "keyframes", mav: Some("PG_MIN_GAP"), live: false,
            doc: "a loop inside one world must span at least this many keyframes (shorter ones repeat the odometry)";
    }
    /// The map: which keyframes it stores (admission, with or without a file) and the file
    /// that outlives a flight (docs/map_store.md).
    map: MapParams {
        path: String = String::new(),
            kind: Kind::Text { non_empty: false }, unit: "", mav: None, live: false,
            doc: "map file (SQLite): loaded at start-up when it exists, so that the flight relocalizes into it, and written as keyframes come; a relative path is in the state folder (--state-dir, /var/lib/relocd installed), not beside this file, since a map is state; empty: no map";
        on_corrupt: MapOnCorrupt = MapOnCorrupt::Stop,
            kind: Kind::Choice(MapOnCorrupt::WORDS), unit: "", mav: None, live: false,
            doc: "a damaged map file is never written; stop: refuse to run; fresh: start a new map beside it";
        keep: MapKeep = MapKeep::All,
            kind: Kind::Choice(MapKeep::WORDS), unit: "", mav: None, live: false,
            doc: "what this run adds to the map file: all (every keyframe the map stores, see map.admission, with its worlds, loops and corrections) or none (read only)";
        batch_s: f64 = 0.5,
            kind: Kind::Real { min: 0.0, max: 10.0 }, unit: "s", mav: None, live: false,
            doc: "longest wait before what is pending is committed; a power cut loses at most this much of the flight (0: every keyframe is its own transaction)";
        admission: MapAdmission = MapAdmission::Coverage,
            kind: Kind::Choice(MapAdmission::WORDS), unit: "", mav: None, live: false,
            doc: "which keyframes are stored (searched, kept for geometry and written to the map file): coverage (a view the map lacks, or a kidnapped world's before its first join) or all; every keyframe is still described, queried and in the pose graph (docs/map_store.md)";
        cover_distance_m: f64 = 0.3,
            kind: Kind::Real { min: 0.01, max: 100.0 }, unit: "m", mav: None, live: false,
            doc: "coverage admission, a place revisited: a view of the same joined worlds stored at least revisit_after_s earlier, closer than this (corrected body positions) and within cover_angle_deg, holds the same view";
        cover_angle_deg: f64 = 15.0,
            kind: Kind::Real { min: 0.1, max: 180.0 }, unit: "deg", mav: None, live: false,
            doc: "coverage admission, a place revisited: largest rotation between two corrected body attitudes that still counts as the same view";
        pass_distance_m: f64 = 0.01,
            kind: Kind::Real { min: 0.01, max: 100.0 }, unit: "m", mav: None, live: false,
            doc: "coverage admission, a place passed for the first time: only a view closer than this and within pass_angle_deg holds the same view (a hover adds nothing), so that the map keeps every view of a pass that a later relocalization from another heading may need";
        pass_angle_deg: f64 = 1.0,
            kind: Kind::Real { min: 0.1, max: 180.0 }, unit: "deg", mav: None, live: false,
            doc: "coverage admission, a place passed for the first time: largest rotation that still counts as the same view";
        revisit_after_s: f64 = 10.0,
            kind: Kind::Real { min: 0.0, max: 3600.0 }, unit: "s", mav: None, live: false,
            doc: "coverage admission: a stored view this much VIO time older than the keyframe (or of an earlier flight) makes it a revisit, judged by cover_*; newer views are the same pass, judged by pass_*";
        unstored_check_s: f64 = 1.0,
            kind: Kind::Real { min: 0.0, max: 60.0 }, unit: "s", mav: None, live: false,
            doc: "a keyframe that is not stored gets its ORB/stereo features only to check a loop candidate, at most once per this much VIO time in its world (its other candidates are dropped and counted); 0: every candidate is checked";
    }
    /// The fleet link over Zenoh (docs/fleet.md): vehicles relocalize in each other's keyframes
    /// and a station gathers the fleet's map. Off by default.
    fleet: FleetParams {
        enabled: bool = false,
            kind: Kind::Bool, unit: "", mav: None, live: false,
            doc: "join the fleet over Zenoh: announce stored keyframes and verified loops, serve their features on request, take accepted peers' keyframes as relocalization candidates";
        vehicle_id: u8 = 1,
            kind: Kind::Int { min: 1, max: 255 }, unit: "", mav: None, live: false,
            doc: "this vehicle's fleet id, unique in the fleet; it names its worlds, and the lowest world identity (vehicle id, then world) of a joined group anchors the group's frame";
        listen: String = String::new(),
            kind: Kind::Text { non_empty: false }, unit: "", mav: None, live: false,
            doc: "Zenoh endpoints this vehicle listens on, comma-separated (tcp/ADDRESS:PORT); empty: none (it only connects)";
        connect: String = String::new(),
            kind: Kind::Text { non_empty: false }, unit: "", mav: None, live: false,
            doc: "Zenoh endpoints of peers or routers to connect to, comma-separated (tcp/ADDRESS:PORT); multicast scouting is always off, so every link is named here or in listen";
        peers: String = String::new(),
            kind: Kind::Text { non_empty: false }, unit: "", mav: None, live: false,
            doc: "fleet ids (1..255) whose records are taken, comma-separated, checked when the fleet link starts; a record from any other sender (or naming another sender than its key) is dropped and counted";
        user: String = String::new(),
            kind: Kind::Text { non_empty: false }, unit: "", mav: None, live: false,
            doc: "Zenoh user-password authentication: this vehicle's user name in credentials_file; empty: no authentication (a closed network only)";
        credentials_file: String = String::new(),
            kind: Kind::FilePath, unit: "", mav: None, live: false,
            doc: "Zenoh user-password authentication: file of USER:PASSWORD lines, one per fleet member (this vehicle's included), readable by its owner only (chmod 600); a peer that does not present one of them cannot open a session";
        output_frame: FleetOutputFrame = FleetOutputFrame::Fleet,
            kind: Kind::Choice(FleetOutputFrame::WORDS), unit: "", mav: None, live: false,
            doc: "the frame of the autopilot output once this vehicle joins a peer: fleet (the group's anchor, the same for every vehicle; waypoints set in it mean the same place on every vehicle) or own (its first world's frame; its waypoints stay where they were, other vehicles' do not map onto them)";
        feature_requests_per_s: f64 = 2.0,
            kind: Kind::Real { min: 0.1, max: 100.0 }, unit: "1/s", mav: None, live: false,
            doc: "budget of feature requests to peers (each about 20-60 kB): candidates beyond it are dropped and counted";
        request_timeout_s: f64 = 0.5,
            kind: Kind::Real { min: 0.01, max: 10.0 }, unit: "s", mav: None, live: false,
            doc: "longest wait for a peer's features; the geometric check of that candidate is then dropped and counted";
        max_peer_frames: u32 = 8,
            kind: Kind::Int { min: 1, max: 64 }, unit: "frames", mav: None, live: false,
            doc: "peer frames (worlds of other vehicles) this vehicle keeps apart; records of further frames are dropped and counted";
        max_peer_keyframes: u32 = 20000,
            kind: Kind::Int { min: 1, max: 1000000 }, unit: "keyframes", mav: None, live: false,
            doc: "peers' keyframes this vehicle takes in all (each costs about 1 kB of descriptor); further ones are dropped and counted";
        station_write_s: f64 = 5.0,
            kind: Kind::Real { min: 0.1, max: 3600.0 }, unit: "s", mav: None, live: false,
            doc: "relocd station: the fleet's map file (map.path) is written anew at most this often while keyframes come, and when the station stops";
    }
    /// MAVLink link to the flight controller.
    mavlink: MavlinkParams {
        connection: String = "udpout:127.0.0.1:14540".to_string(),
            kind: Kind::Text { non_empty: true }, unit: "", mav: None, live: false,
            doc: "mavlink connection string: udpout:HOST:PORT, udpin:HOST:PORT, tcpout:HOST:PORT, tcpin:HOST:PORT, serial:DEVICE:BAUD";
        system_id: u8 = 1,
            kind: Kind::Int { min: 1, max: 255 }, unit: "", mav: None, live: false,
            doc: "MAVLink system id; the autopilot's own (normally 1), as a companion computer uses";
        component_id: u8 = 197,
            kind: Kind::Int { min: 1, max: 255 }, unit: "", mav: None, live: false,
            doc: "MAVLink component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)";
        autopilot_component_id: u8 = 1,
            kind: Kind::Int { min: 1, max: 255 }, unit: "", mav: None, live: false,
            doc: "the autopilot's component on system system_id (1 = MAV_COMP_ID_AUTOPILOT1): the only sender whose TIMESYNC replies are used and, with the ground station, whose PARAM_SET is applied";
        gcs_system_ids: String = "255".to_string(),
            kind: Kind::SystemIds, unit: "", mav: None, live: false,
            doc: "system ids of the ground stations that may set parameters (QGroundControl, Mission Planner and MAVProxy use 255); PARAM_SET from any other sender is ignored and counted";
        accept_mavlink1: bool = false,
            kind: Kind::Bool, unit: "", mav: None, live: false,
            doc: "take MAVLink 1 frames; off by default, since PX4 and ArduPilot speak MAVLink 2 and MAVLink 1 cannot be signed (always refused while signing is on)";
        bind_address: String = String::new(),
            kind: Kind::IpAddress, unit: "", mav: None, live: false,
            doc: "local address of a udpout or udpbcast socket; empty: the interface that reaches the destination (loopback for loopback), never every interface";
        signing_key_file: String = String::new(),
            kind: Kind::FilePath, unit: "", mav: None, live: false,
            doc: "MAVLink 2 signing: file holding the 32-byte secret key as 64 hex characters, readable by its owner only (chmod 600); empty: signing off. With signing on, every frame sent is signed and every frame received must be";
        signing_link_id: u8 = 0,
            kind: Kind::Int { min: 0, max: 255 }, unit: "", mav: None, live: false,
            doc: "MAVLink 2 signing: the link id put in relocd's signatures";
        signing_unsigned_heartbeat_radio: bool = false,
            kind: Kind::Bool, unit: "", mav: None, live: false,
            doc: "MAVLink 2 signing: still take unsigned HEARTBEAT and RADIO_STATUS (as PX4 does; a radio cannot sign what it inserts); relocd acts on neither";
        signing_max_ahead_s: f64 = 60.0,
            kind: Kind::Real { min: 1.0, max: 31_622_400.0 }, unit: "s", mav: None, live: false,
            doc: "MAVLink 2 signing: a signed frame stamped further than this ahead of relocd's clock is refused (counted future_timestamp), so that one wrong clock cannot move relocd's signing clock, and the persisted one, ahead of every honest peer; a companion without a real-time clock that learns the time from its peers needs at least the longest it may stay powered off";
        vio_timeout_s: f64 = 0.5,
            kind: Kind::Real { min: 0.1, max: 10.0 }, unit: "s", mav: Some("FC_VIO_TIMEOUT"), live: true,
            doc: "no pose from the VIO for this long turns the heartbeat from ACTIVE to CRITICAL, with a STATUSTEXT, until poses come again";
        pose_message: PoseMessage = PoseMessage::VisionPositionEstimate,
            kind: Kind::Choice(PoseMessage::WORDS), unit: "", mav: Some("FC_POSE_MSG"), live: true,
            doc: "message carrying the corrected pose";
        pose_rate_hz: f64 = 30.0,
            kind: Kind::Real { min: 1.0, max: 200.0 }, unit: "Hz", mav: Some("FC_POSE_RATE"), live: true,
            doc: "cap on the pose output rate (PX4 wants 30-50 Hz, ArduPilot at least 4 Hz)";
        kidnap_output: KidnapOutput = KidnapOutput::Stop,
            kind: Kind::Choice(KidnapOutput::WORDS), unit: "", mav: Some("FC_KIDNAP_OUT"), live: true,
            doc: "what is sent while kidnapped";
    }
    /// `relocd bridge ros2`: ROS 2 odometry and stereo images in, relocd's iceoryx2 services
    /// (the ipc section) out.
    ros2: Ros2Params {
        domain_id: u32 = 0,
            kind: Kind::Int { min: 0, max: 232 }, unit: "", mav: None, live: false,
            doc: "DDS domain (ROS_DOMAIN_ID) of the VIO's ROS 2 nodes";
        interface_address: String = "127.0.0.1".to_string(),
            kind: Kind::IpAddress, unit: "", mav: None, live: false,
            doc: "local IPv4 address DDS discovery and data use; 127.0.0.1 (the default) reaches ROS 2 nodes on this computer only; empty: every interface";
        allow_multicast: bool = false,
            kind: Kind::Bool, unit: "", mav: None, live: false,
            doc: "let DDS discover peers by multicast (239.255.0.1), needed for nodes on other computers; off: start-up fails if interface_address is multicast-capable (loopback is not), so nothing leaves the selected unicast interface";
        odometry_topic: String = "/odom".to_string(),
            kind: Kind::Text { non_empty: true }, unit: "", mav: None, live: false,
            doc: "nav_msgs/msg/Odometry topic of the VIO";
        left_image_topic: String = "/stereo/left/image_raw".to_string(),
            kind: Kind::Text { non_empty: true }, unit: "", mav: None, live: false,
            doc: "sensor_msgs/msg/Image topic of the left camera (mono8, bgr8 or rgb8), rectified or not as camera.calibration says";
        right_image_topic: String = "/stereo/right/image_raw".to_string(),
            kind: Kind::Text { non_empty: true }, unit: "", mav: None, live: false,
            doc: "sensor_msgs/msg/Image topic of the right camera";
        reliable: bool = false,
            kind: Kind::Bool, unit: "", mav: None, live: false,
            doc: "subscribe with RELIABLE QoS; off (BEST_EFFORT) matches both best-effort sensor-data publishers and reliable ones";
        body_x_m: f64 = 0.0,
            kind: Kind::Real { min: -10.0, max: 10.0 }, unit: "m", mav: None, live: false,
            doc: "x (forward) of the odometry's child frame in relocd's FLU body frame";
        body_y_m: f64 = 0.0,
            kind: Kind::Real { min: -10.0, max: 10.0 }, unit: "m", mav: None, live: false,
            doc: "y (left) of the odometry's child frame in relocd's FLU body frame";
        body_z_m: f64 = 0.0,
            kind: Kind::Real { min: -10.0, max: 10.0 }, unit: "m", mav: None, live: false,
            doc: "z (up) of the odometry's child frame in relocd's FLU body frame";
        body_roll_deg: f64 = 0.0,
            kind: Kind::Real { min: -180.0, max: 180.0 }, unit: "deg", mav: None, live: false,
            doc: "roll of the odometry's child frame in relocd's FLU body frame (Z-Y-X Euler angles; a camera frame, z forward, x right: roll -90, yaw -90)";
        body_pitch_deg: f64 = 0.0,
            kind: Kind::Real { min: -90.0, max: 90.0 }, unit: "deg", mav: None, live: false,
            doc: "pitch of the odometry's child frame in relocd's FLU body frame";
        body_yaw_deg: f64 = 0.0,
            kind: Kind::Real { min: -180.0, max: 180.0 }, unit: "deg", mav: None, live: false,
            doc: "yaw of the odometry's child frame in relocd's FLU body frame";
        tracked_features: u32 = 100,
            kind: Kind::Int { min: 1, max: 100000 }, unit: "features", mav: None, live: false,
            doc: "feature count reported while the VIO tracks (ROS odometry carries none); must be above vio.kidnap_min_feat";
        odometry_max_gap_s: f64 = 0.5,
            kind: Kind::Real { min: 0.01, max: 60.0 }, unit: "s", mav: None, live: false,
            doc: "no odometry for this long while images still come means the VIO lost track: one sample with 0 features is sent, and the next odometry starts a new session (a new world)";
        reinit_jump_m: f64 = 0.5,
            kind: Kind::Real { min: 0.01, max: 1000.0 }, unit: "m", mav: None, live: false,
            doc: "an odometry position this far from where the previous one's velocity predicts is a VIO re-initialisation: a new session";
        lost_position_variance_m2: f64 = 1.0,
            kind: Kind::Real { min: 1e-6, max: 1e6 }, unit: "m^2", mav: None, live: false,
            doc: "an odometry position variance above this (or NaN) is sent with 0 tracked features (the VIO reports it is lost)";
        keyframe_interval_s: f64 = 0.25,
            kind: Kind::Real { min: 0.01, max: 60.0 }, unit: "s", mav: None, live: false,
            doc: "a stereo pair this long after the last keyframe is a keyframe";
        keyframe_min_interval_s: f64 = 0.05,
            kind: Kind::Real { min: 0.0, max: 60.0 }, unit: "s", mav: None, live: false,
            doc: "no two keyframes closer in time than this, whatever the motion";
        keyframe_distance_m: f64 = 0.3,
            kind: Kind::Real { min: 0.01, max: 100.0 }, unit: "m", mav: None, live: false,
            doc: "a stereo pair this far from the last keyframe is a keyframe";
        keyframe_angle_deg: f64 = 10.0,
            kind: Kind::Real { min: 0.1, max: 180.0 }, unit: "deg", mav: None, live: false,
            doc: "a stereo pair turned this much from the last keyframe is a keyframe";
        stereo_tolerance_s: f64 = 0.002,
            kind: Kind::Real { min: 0.0, max: 0.1 }, unit: "s", mav: None, live: false,
            doc: "left and right stamps this close are one stereo pair";
        odometry_history_s: f64 = 2.0,
            kind: Kind::Real { min: 0.1, max: 60.0 }, unit: "s", mav: None, live: false,
            doc: "odometry kept to interpolate the pose at an image stamp; older images are dropped";
        pending_pairs: u32 = 8,
            kind: Kind::Int { min: 1, max: 64 }, unit: "pairs", mav: None, live: false,
            doc: "stereo pairs held while their second image or odometry past their stamp is awaited (each holds one shared-memory keyframe); the oldest is dropped and counted beyond this";
        max_image_pixels: u32 = 4194304,
            kind: Kind::Int { min: 1024, max: 67108864 }, unit: "px", mav: None, live: false,
            doc: "larger images are refused (and counted) before anything is allocated for them";
    }
    /// Flight recording as MCAP (`relocd run --record`, docs/recording.md).
    record: RecordParams {
        path: String = String::new(),
            kind: Kind::Text { non_empty: false }, unit: "", mav: None, live: false,
            doc: "MCAP file the flight is recorded into (what the daemon received and decided; opens in Foxglove, replays with relocd sitl --recording); {start} is replaced by the start time in UNIX seconds; a relative path is in the state folder; empty: no recording";
        image_every: u32 = 1,
            kind: Kind::Int { min: 0, max: 10000 }, unit: "keyframes", mav: None, live: false,
            doc: "the stereo images of every Nth accepted keyframe are recorded (1: all, which a replay needs to close the same loops; 0: none; headers are always recorded)";
        image_downscale: u32 = 1,
            kind: Kind::Int { min: 1, max: 8 }, unit: "factor", mav: None, live: false,
            doc: "recorded images are reduced by this factor in width and height (box average); 1: full size, which a replay needs";
        queue_mb: u32 = 256,
            kind: Kind::Int { min: 1, max: 16384 }, unit: "MiB", mav: None, live: false,
            doc: "bytes that may wait for the recorder's disk writes; an item that finds the queue full is dropped and counted, never waited for";
        compression: RecordCompression = RecordCompression::Lz4,
            kind: Kind::Choice(RecordCompression::WORDS), unit: "", mav: None, live: false,
            doc: "MCAP chunk compression: none, lz4 (fast, the default) or zstd (smaller, more CPU)";
    }
}

impl IpcParams {
    /// The progress service's name (`progress_service`, or derived from `vio_service`).
    pub fn progress_service_name(&self) -> String {
        if self.progress_service.trim().is_empty() {
            format!("{}/progress", self.vio_service)
        } else {
            self.progress_service.clone()
        }
    }
}

impl Params {
    /// Loads and validates a parameters file; its relative paths ([`Kind::FilePath`]) are
    /// made absolute against its folder.
    pub fn load(path: &Path) -> Result<Params, ParamsError> {
        let file = path.display().to_string();
        let text =
            crate::util::text_file::read_text(path, crate::util::text_file::CONFIG_MAX_BYTES)
                .map_err(|source| ParamsError::Read {
                    file: file.clone(),
                    source,
                })?;
        let mut params = Self::from_yaml_str(&text, &file)?;
        let folder = std::path::absolute(path)
            .ok()
            .and_then(|p| p.parent().map(Path::to_path_buf))
            .unwrap_or_default();
        params.resolve_paths(&folder);
        Ok(params)
    }

    /// Makes every relative [`Kind::FilePath`] parameter absolute against `folder`.
    pub fn resolve_paths(&mut self, folder: &Path) {
        for info in PARAMS.iter().filter(|p| matches!(p.kind, Kind::FilePath)) {
            if let Some(Value::Text(s)) = self.get(info.path)
                && !s.is_empty()
                && Path::new(&s).is_relative()
            {
                let abs = folder.join(&s).display().to_string();
                self.store(info.path, &Value::Text(abs));
            }
        }
    }

    /// Parses YAML text; `file` names the source in errors. Every problem in the text is
    /// reported, each with its dotted key path: wrong types, values out of range, unknown keys.
    /// Keys that are absent keep their defaults (a file may set only what it changes).
    pub fn from_yaml_str(text: &str, file: &str) -> Result<Params, ParamsError> {
        let mut params = Params::default();
        params.apply(&entries_from_yaml_str(text, file)?, file)?;
        Ok(params)
    }

    /// Sets validated entries (of a file named `file`) over these parameters.
    pub fn apply(&mut self, entries: &[Entry], file: &str) -> Result<(), ParamsError> {
        let problems: Vec<Problem> = entries
            .iter()
            .filter(|e| !self.store(e.info.path, &e.value))
            .map(|e| Problem {
                path: e.info.path.to_string(),
                message: format!("{} does not fit the parameter's type", e.value),
            })
            .collect();
        if problems.is_empty() {
            Ok(())
        } else {
            Err(ParamsError::Invalid {
                file: file.to_string(),
                problems,
            })
        }
    }

    /// Validates and stores one value by dotted path.
    pub fn set(&mut self, path: &str, v: &Value) -> Result<(), SetError> {
        let info = PARAMS
            .iter()
            .find(|p| p.path == path)
            .ok_or_else(|| SetError::Unknown(path.to_string()))?;
        let accepted = info.kind.accept(v).map_err(|message| SetError::Rejected {
            path: path.to_string(),
            message,
        })?;
        if self.store(info.path, &accepted) {
            Ok(())
        } else {
            Err(SetError::Rejected {
                path: path.to_string(),
                message: format!("{accepted} does not fit the parameter's type"),
            })
        }
    }

    /// The whole parameter set as a documented YAML file (what `params/default.yaml` holds for
    /// the defaults).
    pub fn to_documented_yaml(&self) -> String {
        let mut out = String::from(
            "# relocd parameters. Generated by `relocd params default`; edit values freely.\n\
             # Each key: value, then its unit, range and default. Keys absent from a file keep\n\
             # their defaults; unknown keys are errors. [MAV_ID] is the name a ground station\n\
             # sees (component 197); (live) marks parameters that change a running daemon.\n",
        );
        let defaults = Params::default();
        for (section, sdoc) in SECTIONS {
            out.push_str(&format!("\n# {}\n{section}:\n", sdoc.trim()));
            for info in PARAMS
                .iter()
                .filter(|p| p.path.split('.').next() == Some(section))
            {
                let key = info.path.rsplit('.').next().unwrap_or(info.path);
                let value = self.get(info.path).map(|v| value_to_yaml_text(&v));
                let default = defaults.get(info.path).map(|v| value_to_yaml_text(&v));
                out.push_str(&format!("  # {}\n", info.doc));
                let mut meta = Vec::new();
                if !info.unit.is_empty() {
                    meta.push(format!("unit: {}", info.unit));
                }
                meta.push(format!("range: {}", info.kind.range_text()));
                meta.push(format!("default: {}", default.unwrap_or_default()));
                if let Some(id) = info.mav_id {
                    meta.push(format!("[{id}]"));
                }
                if info.live {
                    meta.push("(live)".to_string());
                }
                out.push_str(&format!("  # {}\n", meta.join("; ")));
                out.push_str(&format!("  {key}: {}\n", value.unwrap_or_default()));
            }
        }
        out
    }

    /// Parameters a ground station sees, in MAVLink index order.
    pub fn mav_params() -> impl Iterator<Item = &'static ParamInfo> {
        PARAMS.iter().filter(|p| p.mav_id.is_some())
    }
}

/// One validated `key: value` of a parameters file.
#[derive(Clone, Debug)]
pub struct Entry {
    pub info: &'static ParamInfo,
    pub value: Value,
}

/// The validated `key: value` entries of a parameters text, in file order; `file` names the
/// source in errors. Every problem is reported with its dotted key path: wrong types, values
/// out of range, unknown keys.
pub fn entries_from_yaml_str(text: &str, file: &str) -> Result<Vec<Entry>, ParamsError> {
    crate::util::text_file::check_yaml_nesting(text).map_err(|(line, what)| {
        ParamsError::Syntax {
            file: file.to_string(),
            message: format!("line {line}: {what}"),
        }
    })?;
    let doc: Yaml = serde_norway::from_str(text).map_err(|e| ParamsError::Syntax {
        file: file.to_string(),
        message: e.to_string(),
    })?;
    let mut entries = Vec::new();
    let mut problems = Vec::new();
    let root = match &doc {
        Yaml::Null => return Ok(entries),
        Yaml::Mapping(m) => m,
        other => {
            return Err(ParamsError::Invalid {
                file: file.to_string(),
                problems: vec![Problem {
                    path: "(top level)".to_string(),
                    message: format!(
                        "expected a mapping of sections, found {}",
                        describe_yaml(other)
                    ),
                }],
            });
        }
    };
    for (skey, svalue) in root {
        let Some(section) = skey.as_str() else {
            problems.push(Problem {
                path: format!("{skey:?}"),
                message: "section names must be text".to_string(),
            });
            continue;
        };
        if !SECTIONS.iter().any(|(name, _)| *name == section) {
            problems.push(Problem {
                path: section.to_string(),
                message: format!(
                    "unknown section (known: {})",
                    SECTIONS
                        .iter()
                        .map(|(n, _)| *n)
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            });
            continue;
        }
        let fields = match svalue {
            Yaml::Mapping(m) => m,
            Yaml::Null => continue,
            other => {
                problems.push(Problem {
                    path: section.to_string(),
                    message: format!("expected a mapping of keys, found {}", describe_yaml(other)),
                });
                continue;
            }
        };
        for (fkey, fvalue) in fields {
            let key = fkey.as_str().unwrap_or("?");
            let path = format!("{section}.{key}");
            let Some(info) = PARAMS.iter().find(|p| p.path == path) else {
                problems.push(Problem {
                    path,
                    message: "unknown key".to_string(),
                });
                continue;
            };
            let accepted = yaml_to_value(fvalue)
                .ok_or_else(|| {
                    format!(
                        "expected {}, found {}",
                        info.kind.expected(),
                        describe_yaml(fvalue)
                    )
                })
                .and_then(|v| info.kind.accept(&v));
            match accepted {
                Ok(value) => entries.push(Entry { info, value }),
                Err(message) => problems.push(Problem { path, message }),
            }
        }
    }
    if problems.is_empty() {
        Ok(entries)
    } else {
        Err(ParamsError::Invalid {
            file: file.to_string(),
            problems,
        })
    }
}

/// Finds a parameter by its MAVLink `param_id`.
pub fn by_mav_id(id: &str) -> Option<&'static ParamInfo> {
    PARAMS.iter().find(|p| p.mav_id == Some(id))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mav_ids_fit_and_are_unique() {
        let mut seen = std::collections::HashSet::new();
        for p in Params::mav_params() {
            let id = p.mav_id.unwrap_or_default();
            assert!(id.len() <= MAV_PARAM_ID_LEN, "{id} is longer than 16");
            assert!(seen.insert(id), "{id} is used twice");
            assert!(
                !matches!(
                    p.kind,
                    Kind::Text { .. } | Kind::SystemIds | Kind::IpAddress | Kind::FilePath
                ),
                "{} is text and cannot be a MAVLink parameter",
                p.path
            );
        }
    }

    #[test]
    fn every_default_is_within_its_own_range() {
        let d = Params::default();
        for p in PARAMS {
            let v = d.get(p.path).unwrap_or(Value::Bool(false));
            assert!(p.kind.accept(&v).is_ok(), "{} default {v} rejected", p.path);
        }
    }

    #[test]
    fn a_files_relative_paths_are_taken_from_its_folder() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("conf/relocd.yaml");
        std::fs::create_dir_all(file.parent().unwrap()).unwrap();
        std::fs::write(
            &file,
            "camera:\n  calibration: cal/camchain.yaml\ndescriptor:\n  model_path: /opt/m.onnx\nmap:\n  path: flights.rlmap\n",
        )
        .unwrap();
        let p = Params::load(&file).unwrap();
        let folder = std::path::absolute(dir.path().join("conf")).unwrap();
        assert_eq!(
            Path::new(&p.camera.calibration),
            folder.join("cal/camchain.yaml")
        );
        assert_eq!(p.descriptor.model_path, "/opt/m.onnx", "absolute stays");
        assert_eq!(p.descriptor.ort_library, "", "empty stays empty");
        // A map is state: its relative path is the state folder's, not the file's.
        assert_eq!(p.map.path, "flights.rlmap");
    }

    #[test]
    fn documented_yaml_round_trips() {
        let mut p = Params::default();
        p.place_recognition.threshold = 0.55;
        p.mavlink.pose_message = PoseMessage::Odometry;
        let back = Params::from_yaml_str(&p.to_documented_yaml(), "generated").ok();
        assert_eq!(back, Some(p));
    }

    #[test]
    fn set_rejects_out_of_range_and_keeps_value() {
        let mut p = Params::default();
        let r = p.set("place_recognition.threshold", &Value::Real(1.5));
        assert!(matches!(r, Err(SetError::Rejected { .. })));
        assert_eq!(p.place_recognition.threshold, 0.8);
        assert!(p.set("place_recognition.threshold", &Value::Int(1)).is_ok());
        assert_eq!(p.place_recognition.threshold, 1.0);
    }
}
