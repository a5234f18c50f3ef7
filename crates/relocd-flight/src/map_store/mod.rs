//! The map store (#18): what later loop detection and verification need of a flight, kept in
//! one SQLite file so that a map outlives the process and survives a power cut. SQLite in WAL
//! mode commits each batch atomically; a crash loses at most the batch being written, never
//! the file. The schema is in `docs/map_store.md`.
//!
//! A store records its format version and the identity (SHA-256) of the descriptor model that
//! made its descriptors: a map of another model is refused, not mixed. A store that fails
//! SQLite's integrity check is reported with its file and never written.
//!
//! The map frame is the frame of world 0, the first world the file ever held: a keyframe is in
//! the map when its world joined world 0's set, and its map pose is the last correction written
//! for it (or for its world).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use rusqlite::{Connection, OpenFlags, OptionalExtension, params};

use crate::geometry::{KeyframeFeatures, RectifiedCamera};

mod compact;
pub use compact::CompactReport;

/// Version of the schema below; a store of another version is refused.
pub const FORMAT_VERSION: i64 = 1;
/// `application_id` of relocd map files (ASCII "RLMP"), so that `file(1)`-like tools and relocd
/// can tell one from any other SQLite database.
const APPLICATION_ID: i64 = 0x524c_4d50;

const SCHEMA: &str = "
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL) STRICT;
CREATE TABLE camera (
    id INTEGER PRIMARY KEY CHECK (id = 0),
    width_px INTEGER NOT NULL, height_px INTEGER NOT NULL,
    f_px REAL NOT NULL, cx_px REAL NOT NULL, cy_px REAL NOT NULL, baseline_m REAL NOT NULL,
    body_from_cam_xyz BLOB NOT NULL, body_from_cam_xyzw BLOB NOT NULL
) STRICT;
CREATE TABLE flights (
    id INTEGER PRIMARY KEY,
    started_unix_ns INTEGER NOT NULL,
    relocd_version TEXT NOT NULL
) STRICT;
CREATE TABLE worlds (
    id INTEGER PRIMARY KEY,
    flight INTEGER NOT NULL,
    t_ns INTEGER NOT NULL,
    cause TEXT NOT NULL,
    reference INTEGER NOT NULL,
    ref_from_world_xyz BLOB NOT NULL,
    ref_from_world_xyzw BLOB NOT NULL
) STRICT;
CREATE TABLE keyframes (
    id INTEGER PRIMARY KEY,
    t_ns INTEGER NOT NULL,
    world INTEGER NOT NULL,
    world_from_body_xyz BLOB NOT NULL,
    world_from_body_xyzw BLOB NOT NULL,
    descriptor BLOB NOT NULL,
    keypoints_px BLOB NOT NULL,
    orb BLOB NOT NULL,
    depth_m BLOB NOT NULL,
    checksum INTEGER NOT NULL
) STRICT;
CREATE TABLE loops (
    query INTEGER NOT NULL,
    matched INTEGER NOT NULL,
    query_from_matched_xyz BLOB NOT NULL,
    query_from_matched_xyzw BLOB NOT NULL,
    inliers INTEGER NOT NULL,
    switch REAL,
    PRIMARY KEY (query, matched)
) STRICT;
CREATE TABLE corrected (
    id INTEGER PRIMARY KEY,
    reference INTEGER NOT NULL,
    ref_from_body_xyz BLOB NOT NULL,
    ref_from_body_xyzw BLOB NOT NULL
) STRICT;
";

#[derive(Debug, thiserror::Error)]
pub enum MapStoreError {
    #[error("map {file}: {source}")]
    Sqlite {
        file: PathBuf,
        source: rusqlite::Error,
    },
    #[error(
        "map {file} is not a relocd map (application id {found:#x}, expected {APPLICATION_ID:#x})"
    )]
    NotAMap { file: PathBuf, found: i64 },
    #[error("map {file} has format version {found}; this relocd reads version {FORMAT_VERSION}")]
    Version { file: PathBuf, found: i64 },
    #[error(
        "map {file} was built with descriptor model {stored}, not the loaded {expected}: its descriptors cannot be compared; use another map file or the model that built it"
    )]
    Model {
        file: PathBuf,
        stored: String,
        expected: String,
    },
    #[error("map {file} is corrupt ({detail}); it was left untouched")]
    Corrupt { file: PathBuf, detail: String },
    #[error("map {file} does not exist")]
    Missing { file: PathBuf },
    #[error("map {file} is {kind}, not a map file")]
    NotAFile { file: PathBuf, kind: &'static str },
    #[error("map {file} cannot be looked at: {source}")]
    Stat {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("map {file} exists already; a new map never replaces a file")]
    Exists { file: PathBuf },
    #[error("map {file}: {table} row {id}: {what}")]
    Record {
        file: PathBuf,
        table: &'static str,
        id: i64,
        what: String,
    },
}

/// A map must be a regular file (links followed): a folder or a device (`/dev/zero`) is
/// named for what it is, not reported missing.
fn check_regular_file(path: &Path) -> Result<(), MapStoreError> {
    use std::os::unix::fs::FileTypeExt;
    let file = path.to_path_buf();
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(MapStoreError::Missing { file });
        }
        Err(source) => return Err(MapStoreError::Stat { file, source }),
    };
    let t = meta.file_type();
    let kind = if t.is_file() {
        return Ok(());
    } else if t.is_dir() {
        "a folder"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_fifo() {
        "a named pipe"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    };
    Err(MapStoreError::NotAFile { file, kind })
}

impl MapStoreError {
    /// Whether the file itself is unusable (corrupt, truncated, foreign, another version), as
    /// opposed to usable but refused (another model) or an I/O failure.
    pub fn is_damage(&self) -> bool {
        matches!(
            self,
            MapStoreError::NotAMap { .. }
                | MapStoreError::Version { .. }
                | MapStoreError::Corrupt { .. }
                | MapStoreError::Record { .. }
        ) || matches!(
            self,
            MapStoreError::Sqlite { source: rusqlite::Error::SqliteFailure(e, _), .. }
                if matches!(e.code, rusqlite::ErrorCode::DatabaseCorrupt | rusqlite::ErrorCode::NotADatabase)
        )
    }
}

/// One keyframe as the store holds it.
#[derive(Clone, Debug)]
pub struct MapKeyframe {
    pub id: u64,
    pub t_ns: i64,
    pub world: u32,
    /// VIO world ← FLU body at the keyframe.
    pub world_from_body: Isometry3<f64>,
    /// The whole-image descriptor (unit length).
    pub descriptor: Vec<f32>,
    pub features: KeyframeFeatures,
}

/// One world (a VIO frame) and its newest correction.
#[derive(Clone, Debug, PartialEq)]
pub struct MapWorld {
    pub id: u32,
    pub flight: u32,
    /// When it started (ns, VIO clock of its flight).
    pub t_ns: i64,
    /// Why it started (`start`, `feature_collapse`, `session_change`).
    pub cause: String,
    /// The oldest world of its set: the frame its corrected poses are in.
    pub reference: u32,
    /// `T_reference←world` at its newest graph node.
    pub ref_from_world: Isometry3<f64>,
}

/// A verified loop between two stored keyframes.
#[derive(Clone, Debug, PartialEq)]
pub struct MapLoop {
    pub query: u64,
    pub matched: u64,
    /// Matched FLU body in the query FLU body.
    pub query_from_matched: Isometry3<f64>,
    pub inliers: u32,
    /// The switch variable after the flight's last solve (1: fully on); `None` until then.
    pub switch: Option<f64>,
}

/// A keyframe's corrected pose in the frame of its world's reference.
#[derive(Clone, Debug, PartialEq)]
pub struct MapCorrection {
    pub id: u64,
    pub reference: u32,
    pub ref_from_body: Isometry3<f64>,
}

/// A world's newest correction: the reference of its set and `T_reference←world`.
#[derive(Clone, Debug, PartialEq)]
pub struct WorldCorrection {
    pub world: u32,
    pub reference: u32,
    pub ref_from_world: Isometry3<f64>,
}

/// What one transaction writes: all of it is in the file afterwards, or (after a crash) none.
/// Records are applied in the order of the fields.
#[derive(Clone, Debug, Default)]
pub struct WriteBatch {
    pub keyframes: Vec<MapKeyframe>,
    /// New worlds (a world known already keeps its correction).
    pub worlds: Vec<MapWorld>,
    pub world_corrections: Vec<WorldCorrection>,
    pub loops: Vec<MapLoop>,
    /// `(query, matched, switch)` of loops already written.
    pub loop_switches: Vec<(u64, u64, f64)>,
    pub corrections: Vec<MapCorrection>,
    /// What a flight saw and spent, added to the file's totals (meta table).
    pub flight: FlightTotals,
}

/// A flight's totals, kept summed over the flights in the meta table: `keyframes_seen`,
/// `flown_s` and `cpu_s.STAGE`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FlightTotals {
    /// Keyframes seen, stored or not.
    pub keyframes_seen: u64,
    /// VIO time from the first keyframe to the last (s).
    pub flown_s: f64,
    /// CPU time of the image stages by stage (s).
    pub cpu_s: std::collections::BTreeMap<String, f64>,
}

impl WriteBatch {
    pub fn is_empty(&self) -> bool {
        self.flight == FlightTotals::default()
            && self.keyframes.is_empty()
            && self.worlds.is_empty()
            && self.world_corrections.is_empty()
            && self.loops.is_empty()
            && self.loop_switches.is_empty()
            && self.corrections.is_empty()
    }
}

/// A stored keyframe in the map frame, for relocalization.
#[derive(Clone, Debug)]
pub struct PriorKeyframe {
    pub id: u64,
    pub t_ns: i64,
    /// Map (world 0's reference frame) ← FLU body.
    pub map_from_body: Isometry3<f64>,
    pub descriptor: Vec<f32>,
    pub features: KeyframeFeatures,
}

/// What a daemon loads of a map at start-up.
#[derive(Debug, Default)]
pub struct PriorMap {
    /// Keyframes in the map frame, in file order.
    pub keyframes: Vec<PriorKeyframe>,
    /// Keyframes of worlds that never joined the map (not loaded).
    pub unmerged_keyframes: usize,
    /// The first world id a new flight may use.
    pub next_world: u32,
    /// The first keyframe id a new flight may use.
    pub next_keyframe_id: u64,
}

/// What `relocd map info` reports.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MapInfo {
    pub file: String,
    pub format_version: i64,
    pub model_sha256: String,
    pub flights: u64,
    pub keyframes: u64,
    pub worlds: u64,
    /// Keyframes whose world joined the map frame (world 0's set).
    pub keyframes_in_map: u64,
    pub loops: u64,
    pub first_t_ns: Option<i64>,
    pub last_t_ns: Option<i64>,
    pub file_bytes: u64,
    pub bytes_per_keyframe: Option<f64>,
    /// Keyframes the flights saw, stored or not, and their VIO time (`None` for a map written
    /// before relocd kept the counts).
    pub keyframes_seen: Option<u64>,
    pub flown_s: Option<f64>,
    /// The image stages' CPU time per second of the flights, by stage (s/s).
    pub cpu_per_flight_s: std::collections::BTreeMap<String, f64>,
    /// Ground-plane area the keyframes cover: 0.5 m cells holding a keyframe position, each
    /// world's set in its own frame (m²); and the file's bytes per m² of it.
    pub area_m2: f64,
    pub bytes_per_m2: Option<f64>,
}

/// Side of the ground-plane cells `relocd map info` counts for the area covered (m).
pub const AREA_CELL_M: f64 = 0.5;

/// A keyframe row as SQLite gave it, before its checksum and contents are checked.
struct RawKeyframe {
    id: i64,
    t_ns: i64,
    world: u32,
    /// `world_from_body_xyz`, `_xyzw`, `descriptor`, `keypoints_px`, `orb`, `depth_m`.
    blobs: [Vec<u8>; 6],
    checksum: i64,
}

impl RawKeyframe {
    fn read(r: &rusqlite::Row<'_>) -> rusqlite::Result<RawKeyframe> {
        Ok(RawKeyframe {
            id: r.get(0)?,
            t_ns: r.get(1)?,
            world: r.get(2)?,
            blobs: [
                r.get(3)?,
                r.get(4)?,
                r.get(5)?,
                r.get(6)?,
                r.get(7)?,
                r.get(8)?,
            ],
            checksum: r.get(9)?,
        })
    }

    fn decode(self, file: &Path, camera: &RectifiedCamera) -> Result<MapKeyframe, MapStoreError> {
        let id = self.id;
        let bad = |what: &str| MapStoreError::Record {
            file: file.to_path_buf(),
            table: "keyframes",
            id,
            what: what.to_string(),
        };
        let [xyz, q, desc, kp, orb, depth] = &self.blobs;
        let refs: [&[u8]; 6] = [xyz, q, desc, kp, orb, depth];
        if row_checksum(id, self.t_ns, self.world, &refs) != self.checksum {
            return Err(MapStoreError::Corrupt {
                file: file.to_path_buf(),
                detail: format!("keyframe {id} does not match its checksum"),
            });
        }
        let kp = blob_f32s(kp).ok_or_else(|| bad("keypoints are not f32 pairs"))?;
        if !kp.len().is_multiple_of(2) || !orb.len().is_multiple_of(32) {
            return Err(bad("keypoints or ORB descriptors have a partial entry"));
        }
        let keypoints: Vec<[f32; 2]> = kp.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
        let descriptors: Vec<[u8; 32]> = orb
            .chunks_exact(32)
            .filter_map(|c| c.try_into().ok())
            .collect();
        let depth = blob_f32s(depth).ok_or_else(|| bad("depths are not f32"))?;
        let features = KeyframeFeatures::from_parts(camera.clone(), keypoints, descriptors, depth)
            .map_err(|e| bad(&e.to_string()))?;
        let descriptor = blob_f32s(desc).ok_or_else(|| bad("descriptor is not f32"))?;
        if descriptor.is_empty() || descriptor.iter().any(|x| !x.is_finite()) {
            return Err(bad("descriptor is empty or not finite"));
        }
        Ok(MapKeyframe {
            id: id as u64,
            t_ns: self.t_ns,
            world: self.world,
            world_from_body: blobs_pose(xyz, q).ok_or_else(|| bad("world_from_body"))?,
            descriptor,
            features,
        })
    }
}

/// An open map file.
pub struct MapStore {
    conn: Connection,
    file: PathBuf,
}

/// CRC-32 (IEEE 802.3, as zlib's `crc32`) of a keyframe row's values: SQLite's integrity
/// check covers the file's structure, this covers the contents (a flipped bit inside a
/// descriptor). A CRC, not a cryptographic hash: it finds damage, and at several GB/s it keeps
/// a 20,000-keyframe map loading within its time budget.
fn row_checksum(id: i64, t_ns: i64, world: u32, blobs: &[&[u8]]) -> i64 {
    let mut h = crc32fast::Hasher::new();
    h.update(&id.to_le_bytes());
    h.update(&t_ns.to_le_bytes());
    h.update(&world.to_le_bytes());
    for b in blobs {
        h.update(&(b.len() as u64).to_le_bytes());
        h.update(b);
    }
    i64::from(h.finalize())
}

fn f64s_blob(xs: &[f64]) -> Vec<u8> {
    xs.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f32s_blob(xs: &[f32]) -> Vec<u8> {
    xs.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn blob_f64s<const N: usize>(b: &[u8]) -> Option<[f64; N]> {
    if b.len() != 8 * N {
        return None;
    }
    let mut out = [0.0; N];
    for (o, c) in out.iter_mut().zip(b.chunks_exact(8)) {
        *o = f64::from_le_bytes(c.try_into().ok()?);
    }
    Some(out)
}

fn blob_f32s(b: &[u8]) -> Option<Vec<f32>> {
    if !b.len().is_multiple_of(4) {
        return None;
    }
    b.chunks_exact(4)
        .map(|c| c.try_into().ok().map(f32::from_le_bytes))
        .collect()
}

fn isometry(xyz: [f64; 3], xyzw: [f64; 4]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(xyzw[3], xyzw[0], xyzw[1], xyzw[2])),
    )
}

fn xyzw(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.i, q.j, q.k, q.w]
}

/// A pose as its two BLOBs.
fn pose_blobs(p: &Isometry3<f64>) -> (Vec<u8>, Vec<u8>) {
    let t = p.translation.vector;
    (f64s_blob(&[t.x, t.y, t.z]), f64s_blob(&xyzw(&p.rotation)))
}

/// A pose from its two BLOBs; `None` when they have the wrong length or are not finite.
fn blobs_pose(xyz: &[u8], q: &[u8]) -> Option<Isometry3<f64>> {
    let (t, q) = (blob_f64s::<3>(xyz)?, blob_f64s::<4>(q)?);
    let finite = t.iter().chain(q.iter()).all(|x| x.is_finite());
    let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    (finite && (norm - 1.0).abs() < 1e-3).then(|| isometry(t, q))
}

fn now_unix_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

impl MapStore {
    fn sqlite(&self) -> impl Fn(rusqlite::Error) -> MapStoreError + '_ {
        |source| MapStoreError::Sqlite {
            file: self.file.clone(),
            source,
        }
    }

    pub fn file(&self) -> &Path {
        &self.file
    }

    /// Creates a new map file for descriptors of the model `model_sha256`; an existing file is
    /// never replaced.
    pub fn create(
        path: &Path,
        model_sha256: &str,
        camera: &RectifiedCamera,
    ) -> Result<MapStore, MapStoreError> {
        let file = path.to_path_buf();
        let err = |source| MapStoreError::Sqlite {
            file: file.clone(),
            source,
        };
        if path.exists() {
            return Err(MapStoreError::Exists { file });
        }
        let flags = OpenFlags::SQLITE_OPEN_READ_WRITE
            | OpenFlags::SQLITE_OPEN_CREATE
            | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let conn = Connection::open_with_flags(path, flags).map_err(err)?;
        // Everything, identity included, in one transaction: a file cut off here holds no
        // tables and is refused as not a map rather than read half-made.
        let t = camera.body_from_cam.translation.vector;
        conn.execute_batch(&format!(
            "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL;
             BEGIN; PRAGMA application_id = {APPLICATION_ID}; {SCHEMA}"
        ))
        .map_err(err)?;
        conn.execute(
            "INSERT INTO meta (key, value) VALUES ('format_version', ?1), ('model_sha256', ?2)",
            params![FORMAT_VERSION.to_string(), model_sha256],
        )
        .map_err(err)?;
        conn.execute(
            "INSERT INTO camera VALUES (0, ?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
            params![
                camera.width_px,
                camera.height_px,
                camera.f_px,
                camera.cx_px,
                camera.cy_px,
                camera.baseline_m,
                f64s_blob(&[t.x, t.y, t.z]),
                f64s_blob(&xyzw(&camera.body_from_cam.rotation)),
            ],
        )
        .map_err(err)?;
        conn.execute_batch("COMMIT").map_err(err)?;
        Ok(MapStore { conn, file })
    }

    /// Opens a map file read-only and checks it: a relocd map, this format version, SQLite's
    /// integrity check. The file is not modified, whatever it holds.
    pub fn open_read_only(path: &Path) -> Result<MapStore, MapStoreError> {
        let store = Self::open_header(path, false)?;
        store.check()?;
        Ok(store)
    }

    /// Opens a map file after the quick checks only (a relocd map of this format version):
    /// [`MapStore::check`] and the keyframes' checksums, which read the whole file, come later.
    /// `writable` opens it to add to it; nothing is written until then.
    pub fn open_header(path: &Path, writable: bool) -> Result<MapStore, MapStoreError> {
        let mode = if writable {
            OpenFlags::SQLITE_OPEN_READ_WRITE
        } else {
            OpenFlags::SQLITE_OPEN_READ_ONLY
        };
        let file = path.to_path_buf();
        check_regular_file(path)?;
        let conn = Connection::open_with_flags(path, mode | OpenFlags::SQLITE_OPEN_NO_MUTEX)
            .map_err(|source| MapStoreError::Sqlite {
                file: file.clone(),
                source,
            })?;
        // Reads through a memory map: a large map is read page by page, and a system call per
        // 4 KiB page costs more than the copy.
        conn.execute_batch("PRAGMA mmap_size = 4294967296;")
            .map_err(|source| MapStoreError::Sqlite {
                file: file.clone(),
                source,
            })?;
        let store = MapStore { conn, file };
        store.check_header()?;
        if writable {
            store
                .conn
                .execute_batch("PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL;")
                .map_err(store.sqlite())?;
        }
        Ok(store)
    }

    /// A relocd map of this format version.
    fn check_header(&self) -> Result<(), MapStoreError> {
        let corrupt = |detail: String| MapStoreError::Corrupt {
            file: self.file.clone(),
            detail,
        };
        let app: i64 = self
            .conn
            .query_row("PRAGMA application_id", [], |r| r.get(0))
            .map_err(|e| corrupt(e.to_string()))?;
        if app != APPLICATION_ID {
            return Err(MapStoreError::NotAMap {
                file: self.file.clone(),
                found: app,
            });
        }
        let version = self.meta("format_version")?;
        let found = version.parse::<i64>().unwrap_or(-1);
        if found != FORMAT_VERSION {
            return Err(MapStoreError::Version {
                file: self.file.clone(),
                found,
            });
        }
        Ok(())
    }

    /// The quick checks, then SQLite's integrity check of the whole file.
    pub fn check(&self) -> Result<(), MapStoreError> {
        self.check_header()?;
        let verdict: String = self
            .conn
            .query_row("PRAGMA integrity_check(1)", [], |r| r.get(0))
            .map_err(|e| MapStoreError::Corrupt {
                file: self.file.clone(),
                detail: e.to_string(),
            })?;
        if verdict != "ok" {
            return Err(MapStoreError::Corrupt {
                file: self.file.clone(),
                detail: verdict,
            });
        }
        Ok(())
    }

    /// The first world id and the keyframe id base a new flight may use: worlds are numbered
    /// after every world that holds keyframes (a world without any, such as one a kidnap
    /// started just before the daemon stopped, is reused), keyframes are stored as
    /// `seq + base` (`seq` counts from 1).
    pub fn next_ids(&self) -> Result<(u32, u64), MapStoreError> {
        let corrupt = |e: rusqlite::Error| MapStoreError::Corrupt {
            file: self.file.clone(),
            detail: e.to_string(),
        };
        let max_world: Option<i64> = self
            .conn
            .query_row("SELECT MAX(world) FROM keyframes", [], |r| r.get(0))
            .map_err(corrupt)?;
        let max_id: Option<i64> = self
            .conn
            .query_row("SELECT MAX(id) FROM keyframes", [], |r| r.get(0))
            .map_err(corrupt)?;
        Ok((
            max_world.map_or(0, |w| w as u32 + 1),
            max_id.map_or(0, |i| i as u64),
        ))
    }

    fn meta(&self, key: &str) -> Result<String, MapStoreError> {
        self.conn
            .query_row("SELECT value FROM meta WHERE key = ?1", [key], |r| r.get(0))
            .optional()
            .map_err(|e| MapStoreError::Corrupt {
                file: self.file.clone(),
                detail: e.to_string(),
            })?
            .ok_or_else(|| MapStoreError::Corrupt {
                file: self.file.clone(),
                detail: format!("no {key} in its meta table"),
            })
    }

    /// The descriptor model's identity the map was built with.
    pub fn model(&self) -> Result<String, MapStoreError> {
        self.meta("model_sha256")
    }

    /// Refuses a map whose descriptors come from another model.
    pub fn require_model(&self, model_sha256: &str) -> Result<(), MapStoreError> {
        let stored = self.model()?;
        if stored != model_sha256 {
            return Err(MapStoreError::Model {
                file: self.file.clone(),
                stored,
                expected: model_sha256.to_string(),
            });
        }
        Ok(())
    }

    /// Records a new flight (one daemon run that writes) and returns its id.
    pub fn begin_flight(&mut self) -> Result<u32, MapStoreError> {
        let e = self.sqlite();
        self.conn
            .execute(
                "INSERT INTO flights (started_unix_ns, relocd_version) VALUES (?1, ?2)",
                params![now_unix_ns(), env!("CARGO_PKG_VERSION")],
            )
            .map_err(&e)?;
        Ok(self.conn.last_insert_rowid() as u32)
    }

    /// Writes a batch in one transaction.
    pub fn write(&mut self, batch: &WriteBatch) -> Result<(), MapStoreError> {
        let file = self.file.clone();
        let err = |source| MapStoreError::Sqlite {
            file: file.clone(),
            source,
        };
        let tx = self.conn.transaction().map_err(err)?;
        {
            let mut insert = tx
                .prepare_cached(
                    "INSERT INTO keyframes VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10)",
                )
                .map_err(err)?;
            for k in &batch.keyframes {
                let kp: Vec<f32> = k
                    .features
                    .keypoints_px()
                    .iter()
                    .flatten()
                    .copied()
                    .collect();
                let (xyz, q) = pose_blobs(&k.world_from_body);
                let blobs = [
                    xyz,
                    q,
                    f32s_blob(&k.descriptor),
                    f32s_blob(&kp),
                    k.features.descriptors().iter().flatten().copied().collect(),
                    f32s_blob(k.features.depths_m()),
                ];
                let refs: Vec<&[u8]> = blobs.iter().map(Vec::as_slice).collect();
                let checksum = row_checksum(k.id as i64, k.t_ns, k.world, &refs);
                let [xyz, q, desc, kp, orb, depth] = blobs;
                insert
                    .execute(params![
                        k.id as i64,
                        k.t_ns,
                        k.world,
                        xyz,
                        q,
                        desc,
                        kp,
                        orb,
                        depth,
                        checksum
                    ])
                    .map_err(err)?;
            }
            let mut world = tx
                .prepare_cached(
                    "INSERT INTO worlds VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7) ON CONFLICT (id) DO UPDATE
                     SET flight = excluded.flight, t_ns = excluded.t_ns, cause = excluded.cause",
                )
                .map_err(err)?;
            for w in &batch.worlds {
                let (xyz, q) = pose_blobs(&w.ref_from_world);
                world
                    .execute(params![
                        w.id,
                        w.flight,
                        w.t_ns,
                        w.cause,
                        w.reference,
                        xyz,
                        q
                    ])
                    .map_err(err)?;
            }
            let mut world_correction = tx
                .prepare_cached(
                    "UPDATE worlds SET reference = ?2, ref_from_world_xyz = ?3,
                     ref_from_world_xyzw = ?4 WHERE id = ?1",
                )
                .map_err(err)?;
            for w in &batch.world_corrections {
                let (xyz, q) = pose_blobs(&w.ref_from_world);
                world_correction
                    .execute(params![w.world, w.reference, xyz, q])
                    .map_err(err)?;
            }
            let mut lp = tx
                .prepare_cached("INSERT OR REPLACE INTO loops VALUES (?1, ?2, ?3, ?4, ?5, ?6)")
                .map_err(err)?;
            for l in &batch.loops {
                let (xyz, q) = pose_blobs(&l.query_from_matched);
                lp.execute(params![
                    l.query as i64,
                    l.matched as i64,
                    xyz,
                    q,
                    l.inliers,
                    l.switch
                ])
                .map_err(err)?;
            }
            let mut switch = tx
                .prepare_cached("UPDATE loops SET switch = ?3 WHERE query = ?1 AND matched = ?2")
                .map_err(err)?;
            for (q, m, s) in &batch.loop_switches {
                switch
                    .execute(params![*q as i64, *m as i64, s])
                    .map_err(err)?;
            }
            let mut corrected = tx
                .prepare_cached("INSERT OR REPLACE INTO corrected VALUES (?1, ?2, ?3, ?4)")
                .map_err(err)?;
            for c in &batch.corrections {
                let (xyz, q) = pose_blobs(&c.ref_from_body);
                corrected
                    .execute(params![c.id as i64, c.reference, xyz, q])
                    .map_err(err)?;
            }
            let f = &batch.flight;
            if *f != FlightTotals::default() {
                let mut add = tx
                    .prepare_cached(
                        "INSERT INTO meta (key, value) VALUES (?1, ?2) ON CONFLICT (key)
                         DO UPDATE SET value = CAST(CAST(value AS REAL) + ?2 AS TEXT)",
                    )
                    .map_err(err)?;
                add.execute(params!["keyframes_seen", f.keyframes_seen as f64])
                    .map_err(err)?;
                add.execute(params!["flown_s", f.flown_s]).map_err(err)?;
                for (stage, s) in &f.cpu_s {
                    add.execute(params![format!("cpu_s.{stage}"), s])
                        .map_err(err)?;
                }
            }
        }
        tx.commit().map_err(err)
    }

    /// Folds the write-ahead log into the file (a clean shutdown does this).
    pub fn checkpoint(&self) -> Result<(), MapStoreError> {
        self.conn
            .execute_batch("PRAGMA wal_checkpoint(TRUNCATE);")
            .map_err(self.sqlite())
    }

    fn camera(&self) -> Result<RectifiedCamera, MapStoreError> {
        let bad = |what: &str| MapStoreError::Corrupt {
            file: self.file.clone(),
            detail: format!("camera: {what}"),
        };
        let row = self
            .conn
            .query_row("SELECT * FROM camera WHERE id = 0", [], |r| {
                Ok((
                    r.get::<_, u32>(1)?,
                    r.get::<_, u32>(2)?,
                    r.get::<_, f64>(3)?,
                    r.get::<_, f64>(4)?,
                    r.get::<_, f64>(5)?,
                    r.get::<_, f64>(6)?,
                    r.get::<_, Vec<u8>>(7)?,
                    r.get::<_, Vec<u8>>(8)?,
                ))
            })
            .optional()
            .map_err(self.sqlite())?
            .ok_or_else(|| bad("no row"))?;
        let (width_px, height_px, f_px, cx_px, cy_px, baseline_m, xyz, q) = row;
        Ok(RectifiedCamera {
            width_px,
            height_px,
            f_px,
            cx_px,
            cy_px,
            baseline_m,
            body_from_cam: blobs_pose(&xyz, &q).ok_or_else(|| bad("body_from_cam"))?,
        })
    }

    /// Every keyframe, in id order, each checked against its checksum. SQLite reads the rows
    /// on this thread while the others check and decode them, a chunk at a time.
    pub fn keyframes(&self) -> Result<Vec<MapKeyframe>, MapStoreError> {
        const CHUNK: usize = 128;
        let camera = self.camera()?;
        let mut stmt = self
            .conn
            .prepare("SELECT * FROM keyframes ORDER BY id")
            .map_err(self.sqlite())?;
        let mut rows = stmt.query([]).map_err(self.sqlite())?;
        let file = self.file.as_path();
        std::thread::scope(|scope| {
            let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<RawKeyframe>>(2);
            let camera = &camera;
            let decoder = scope.spawn(move || {
                use rayon::prelude::*;
                let mut out = Vec::new();
                for chunk in rx {
                    let decoded: Result<Vec<MapKeyframe>, MapStoreError> = chunk
                        .into_par_iter()
                        .map(|raw| raw.decode(file, camera))
                        .collect();
                    out.extend(decoded?);
                }
                Ok(out)
            });
            let mut chunk = Vec::with_capacity(CHUNK);
            let read: Result<(), MapStoreError> = (|| {
                while let Some(r) = rows.next().map_err(self.sqlite())? {
                    chunk.push(RawKeyframe::read(r).map_err(self.sqlite())?);
                    if chunk.len() == CHUNK && tx.send(std::mem::take(&mut chunk)).is_err() {
                        // The decoder stopped at a bad row: its error is the one to report.
                        return Ok(());
                    }
                }
                let _ = tx.send(chunk);
                Ok(())
            })();
            drop(tx);
            let decoded = decoder.join().map_err(|_| MapStoreError::Corrupt {
                file: file.to_path_buf(),
                detail: "the keyframe decoder panicked".to_string(),
            })?;
            read?;
            decoded
        })
    }

    /// Every world, in id order.
    pub fn worlds(&self) -> Result<Vec<MapWorld>, MapStoreError> {
        let mut stmt = self
            .conn
            .prepare("SELECT * FROM worlds ORDER BY id")
            .map_err(self.sqlite())?;
        let rows = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, u32>(0)?,
                    r.get::<_, u32>(1)?,
                    r.get::<_, i64>(2)?,
                    r.get::<_, String>(3)?,
                    r.get::<_, u32>(4)?,
                    r.get::<_, Vec<u8>>(5)?,
                    r.get::<_, Vec<u8>>(6)?,
                ))
            })
            .map_err(self.sqlite())?;
        let mut out = Vec::new();
        for row in rows {
            let (id, flight, t_ns, cause, reference, xyz, q) = row.map_err(self.sqlite())?;
            let ref_from_world = blobs_pose(&xyz, &q).ok_or_else(|| MapStoreError::Record {
                file: self.file.clone(),
                table: "worlds",
                id: i64::from(id),
                what: "ref_from_world is not a finite pose".to_string(),
            })?;
            out.push(MapWorld {
                id,
                flight,
                t_ns,
                cause,
                reference,
                ref_from_world,
            });
        }
        Ok(out)
    }

    /// The newest corrected pose of every keyframe that has one.
    pub fn corrections(&self) -> Result<HashMap<u64, MapCorrection>, MapStoreError> {
        let mut stmt = self
            .conn
            .prepare("SELECT * FROM corrected")
            .map_err(self.sqlite())?;
        let rows = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, u32>(1)?,
                    r.get::<_, Vec<u8>>(2)?,
                    r.get::<_, Vec<u8>>(3)?,
                ))
            })
            .map_err(self.sqlite())?;
        let mut out = HashMap::new();
        for row in rows {
            let (id, reference, xyz, q) = row.map_err(self.sqlite())?;
            let ref_from_body = blobs_pose(&xyz, &q).ok_or_else(|| MapStoreError::Record {
                file: self.file.clone(),
                table: "corrected",
                id,
                what: "ref_from_body is not a finite pose".to_string(),
            })?;
            out.insert(
                id as u64,
                MapCorrection {
                    id: id as u64,
                    reference,
                    ref_from_body,
                },
            );
        }
        Ok(out)
    }

    /// Every keyframe's pose in the map frame, or `None` for keyframes whose world never
    /// joined world 0's set: its corrected pose when written, otherwise its world's newest
    /// correction applied to its VIO pose.
    pub fn map_poses(
        &self,
        keyframes: &[MapKeyframe],
    ) -> Result<Vec<Option<Isometry3<f64>>>, MapStoreError> {
        let worlds: HashMap<u32, MapWorld> =
            self.worlds()?.into_iter().map(|w| (w.id, w)).collect();
        let corrected = self.corrections()?;
        Ok(keyframes
            .iter()
            .map(|k| {
                if let Some(c) = corrected.get(&k.id).filter(|c| c.reference == 0) {
                    return Some(c.ref_from_body);
                }
                match worlds.get(&k.world) {
                    Some(w) if w.reference == 0 => Some(w.ref_from_world * k.world_from_body),
                    None if k.world == 0 => Some(k.world_from_body),
                    _ => None,
                }
            })
            .collect())
    }

    /// What a new flight loads: the keyframes in the map frame, and the ids it may use.
    pub fn prior_map(&self) -> Result<PriorMap, MapStoreError> {
        let keyframes = self.keyframes()?;
        let poses = self.map_poses(&keyframes)?;
        let (next_world, next_keyframe_id) = self.next_ids()?;
        let mut prior = PriorMap {
            next_world,
            next_keyframe_id,
            ..PriorMap::default()
        };
        for (k, pose) in keyframes.into_iter().zip(poses) {
            match pose {
                Some(map_from_body) => prior.keyframes.push(PriorKeyframe {
                    id: k.id,
                    t_ns: k.t_ns,
                    map_from_body,
                    descriptor: k.descriptor,
                    features: k.features,
                }),
                None => prior.unmerged_keyframes += 1,
            }
        }
        Ok(prior)
    }

    /// Counts, span and size, for `relocd map info`.
    pub fn info(&self) -> Result<MapInfo, MapStoreError> {
        let e = self.sqlite();
        let (keyframes, first, last): (i64, Option<i64>, Option<i64>) = self
            .conn
            .query_row(
                "SELECT COUNT(*), MIN(t_ns), MAX(t_ns) FROM keyframes",
                [],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
            )
            .map_err(&e)?;
        let count = |sql: &str| -> Result<i64, MapStoreError> {
            self.conn.query_row(sql, [], |r| r.get(0)).map_err(&e)
        };
        let flights = count("SELECT COUNT(*) FROM flights")?;
        let worlds = count(
            "SELECT COUNT(*) FROM (SELECT id FROM worlds UNION SELECT DISTINCT world FROM keyframes)",
        )?;
        let loops = count("SELECT COUNT(*) FROM loops")?;
        // The rule of `map_poses`, counted in SQL so that `map info` need not read keyframes.
        let keyframes_in_map = count(
            "SELECT COUNT(*) FROM keyframes k LEFT JOIN worlds w ON w.id = k.world
             LEFT JOIN corrected c ON c.id = k.id
             WHERE c.reference = 0 OR w.reference = 0 OR (w.id IS NULL AND k.world = 0)",
        )?;
        let file_bytes = std::fs::metadata(&self.file).map(|m| m.len()).unwrap_or(0);
        let mut totals = std::collections::BTreeMap::new();
        {
            let mut stmt = self
                .conn
                .prepare(
                    "SELECT key, value FROM meta WHERE key IN ('keyframes_seen', 'flown_s')
                     OR key LIKE 'cpu_s.%'",
                )
                .map_err(&e)?;
            let rows = stmt
                .query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?)))
                .map_err(&e)?;
            for row in rows {
                let (key, value) = row.map_err(&e)?;
                if let Ok(v) = value.parse::<f64>() {
                    totals.insert(key, v);
                }
            }
        }
        let keyframes_seen = totals.get("keyframes_seen").map(|v| v.round() as u64);
        let flown_s = totals.get("flown_s").copied();
        let cpu_per_flight_s = totals
            .iter()
            .filter_map(|(k, v)| Some((k.strip_prefix("cpu_s.")?.to_string(), *v)))
            .filter_map(|(k, v)| Some((k, v / flown_s.filter(|f| *f > 0.0)?)))
            .collect();
        let cells: std::collections::HashSet<(u32, i64, i64)> = self
            .placed_keyframes()?
            .iter()
            .map(|(_, set, p)| {
                let v = p.translation.vector / AREA_CELL_M;
                (*set, v.x.floor() as i64, v.y.floor() as i64)
            })
            .collect();
        let area_m2 = cells.len() as f64 * AREA_CELL_M * AREA_CELL_M;
        Ok(MapInfo {
            file: self.file.display().to_string(),
            format_version: FORMAT_VERSION,
            model_sha256: self.model()?,
            flights: flights as u64,
            keyframes: keyframes as u64,
            worlds: worlds as u64,
            keyframes_in_map: keyframes_in_map as u64,
            loops: loops as u64,
            first_t_ns: first,
            last_t_ns: last,
            file_bytes,
            bytes_per_keyframe: (keyframes > 0).then(|| file_bytes as f64 / keyframes as f64),
            keyframes_seen,
            flown_s,
            cpu_per_flight_s,
            area_m2,
            bytes_per_m2: (area_m2 > 0.0).then(|| file_bytes as f64 / area_m2),
        })
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    pub(super) fn camera() -> RectifiedCamera {
        RectifiedCamera {
            width_px: 752,
            height_px: 480,
            f_px: 435.2,
            cx_px: 367.2,
            cy_px: 252.2,
            baseline_m: 0.11,
            body_from_cam: isometry([0.1, 0.0, 0.0], [0.5, -0.5, 0.5, -0.5]),
        }
    }

    pub(super) fn keyframe(id: u64) -> MapKeyframe {
        let n = 300;
        let features = KeyframeFeatures::from_parts(
            camera(),
            (0..n)
                .map(|i| [(2 * i) as f32, (i % 400) as f32 + 0.5])
                .collect(),
            (0..n).map(|i| [i as u8; 32]).collect(),
            (0..n)
                .map(|i| if i % 3 == 0 { f32::NAN } else { 1.5 })
                .collect(),
        )
        .expect("features");
        MapKeyframe {
            id,
            t_ns: 1_000_000_000 + id as i64 * 100_000_000,
            world: (id / 10) as u32,
            world_from_body: isometry([id as f64, 2.0, 3.0], [0.0, 0.0, 0.38268343, 0.9238795]),
            descriptor: (0..512).map(|i| (i as f32).sin() / 16.0).collect(),
            features,
        }
    }

    fn write_map(path: &Path, n: u64) {
        let mut m = MapStore::create(path, "abc123", &camera()).expect("create");
        let batch = WriteBatch {
            keyframes: (0..n).map(keyframe).collect(),
            ..WriteBatch::default()
        };
        m.write(&batch).expect("write");
    }

    #[test]
    fn keyframes_round_trip_with_their_features_and_pose() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir.path().join("map.relocd");
        write_map(&path, 25);
        let m = MapStore::open_read_only(&path).expect("open");
        m.require_model("abc123").expect("same model");
        let back = m.keyframes().expect("keyframes");
        assert_eq!(back.len(), 25);
        let (a, b) = (&back[7], keyframe(7));
        assert_eq!(a.id, 7);
        assert_eq!(a.world, 0);
        assert_eq!(a.descriptor, b.descriptor);
        assert!(
            (a.world_from_body.translation.vector - b.world_from_body.translation.vector).norm()
                < 1e-12
        );
        assert!(
            a.world_from_body
                .rotation
                .angle_to(&b.world_from_body.rotation)
                < 1e-9
        );
        assert_eq!(a.features.keypoints_px(), b.features.keypoints_px());
        assert_eq!(a.features.descriptors(), b.features.descriptors());
        assert_eq!(a.features.with_depth(), b.features.with_depth());
        assert_eq!(a.features.camera(), &camera());
        let info = m.info().expect("info");
        assert_eq!(
            (info.keyframes, info.worlds, info.keyframes_in_map),
            (25, 3, 10)
        );
        // The size budget of #18: at most 64 KB per keyframe (300 features here).
        assert!(
            info.bytes_per_keyframe.unwrap_or(f64::MAX) < 64.0 * 1024.0,
            "{info:?}"
        );
        // An existing file is never replaced.
        assert!(MapStore::create(&path, "abc123", &camera()).is_err());
    }

    #[test]
    fn another_model_is_refused_with_both_hashes_named() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir.path().join("map.relocd");
        write_map(&path, 2);
        let m = MapStore::open_read_only(&path).expect("open");
        let e = m.require_model("def456").expect_err("other model");
        let text = e.to_string();
        assert!(text.contains("abc123") && text.contains("def456"), "{text}");
    }

    #[test]
    fn truncated_bit_flipped_and_foreign_files_are_refused_and_left_untouched() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir.path().join("map.relocd");
        write_map(&path, 200);
        {
            // Fold the write-ahead log into the file, as a clean shutdown does.
            let c = Connection::open(&path).expect("open");
            c.execute_batch("PRAGMA wal_checkpoint(TRUNCATE); PRAGMA journal_mode = DELETE;")
                .expect("checkpoint");
        }
        let good = std::fs::read(&path).expect("read");
        let cases: Vec<(&str, Vec<u8>)> = vec![
            ("truncated", good[..good.len() / 2].to_vec()),
            ("bit-flipped", {
                let mut b = good.clone();
                let at = b.len() * 3 / 4;
                b[at] ^= 0x40;
                b[at + 4096] ^= 0x01;
                b
            }),
            ("not sqlite", b"hello, this is not a map".repeat(100)),
        ];
        for (name, bytes) in cases {
            let p = dir.path().join(format!("{name}.relocd"));
            std::fs::write(&p, &bytes).expect("write");
            let r = MapStore::open_read_only(&p).and_then(|m| m.keyframes().map(|_| ()));
            let e = r.expect_err(name);
            assert!(
                e.to_string().contains(&p.display().to_string()),
                "{name}: {e}"
            );
            assert_eq!(
                std::fs::read(&p).expect("read"),
                bytes,
                "{name}: file was modified"
            );
        }
        // A SQLite database that is not a map.
        let other = dir.path().join("other.db");
        Connection::open(&other)
            .and_then(|c| c.execute_batch("CREATE TABLE t (x INTEGER);"))
            .expect("other db");
        assert!(matches!(
            MapStore::open_read_only(&other),
            Err(MapStoreError::NotAMap { .. })
        ));
    }
}
