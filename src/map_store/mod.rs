//! The map store (#18): what later loop detection and verification need of a flight, kept in
//! one SQLite file so that a map outlives the process and survives a power cut. SQLite in WAL
//! mode commits each batch atomically; a crash loses at most the batch being written, never
//! the file. The schema is in `docs/map_store.md`.
//!
//! A store records its format version and the identity (SHA-256) of the descriptor model that
//! made its descriptors: a map of another model is refused, not mixed. A store that fails
//! SQLite's integrity check is reported with its file and never written.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use rusqlite::{Connection, OpenFlags, OptionalExtension, params};

use crate::geometry::{KeyframeFeatures, RectifiedCamera};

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
    #[error("map {file}: keyframe {id}: {what}")]
    Record {
        file: PathBuf,
        id: i64,
        what: String,
    },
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

/// What `relocd map info` reports.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MapInfo {
    pub file: String,
    pub format_version: i64,
    pub model_sha256: String,
    pub keyframes: u64,
    pub worlds: u64,
    pub first_t_ns: Option<i64>,
    pub last_t_ns: Option<i64>,
    pub file_bytes: u64,
    pub bytes_per_keyframe: Option<f64>,
}

/// An open map file.
pub struct MapStore {
    conn: Connection,
    file: PathBuf,
}

/// First 8 bytes of the SHA-256 of a keyframe row's values: SQLite's integrity check covers
/// the file's structure, this covers the contents (a flipped bit inside a descriptor).
fn row_checksum(id: i64, t_ns: i64, world: u32, blobs: &[&[u8]]) -> i64 {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(id.to_le_bytes());
    h.update(t_ns.to_le_bytes());
    h.update(world.to_le_bytes());
    for b in blobs {
        h.update((b.len() as u64).to_le_bytes());
        h.update(b);
    }
    let d = h.finalize();
    let mut first = [0u8; 8];
    first.copy_from_slice(&d[..8]);
    i64::from_le_bytes(first)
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

impl MapStore {
    fn sqlite(&self) -> impl Fn(rusqlite::Error) -> MapStoreError + '_ {
        |source| MapStoreError::Sqlite {
            file: self.file.clone(),
            source,
        }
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
        let flags = OpenFlags::SQLITE_OPEN_READ_WRITE
            | OpenFlags::SQLITE_OPEN_CREATE
            | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        if path.exists() {
            return Err(MapStoreError::Corrupt {
                file,
                detail: "a file of that name exists already".to_string(),
            });
        }
        let conn = Connection::open_with_flags(path, flags).map_err(err)?;
        conn.execute_batch(&format!(
            "PRAGMA application_id = {APPLICATION_ID}; PRAGMA journal_mode = WAL;
             PRAGMA synchronous = NORMAL; BEGIN; {SCHEMA} COMMIT;"
        ))
        .map_err(err)?;
        let store = MapStore { conn, file };
        let e = store.sqlite();
        store
            .conn
            .execute(
                "INSERT INTO meta (key, value) VALUES ('format_version', ?1), ('model_sha256', ?2)",
                params![FORMAT_VERSION.to_string(), model_sha256],
            )
            .map_err(&e)?;
        let t = camera.body_from_cam.translation.vector;
        store
            .conn
            .execute(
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
            .map_err(&e)?;
        drop(e);
        Ok(store)
    }

    /// Opens a map file read-only and checks it: a relocd map, this format version, SQLite's
    /// integrity check. The file is not modified, whatever it holds.
    pub fn open_read_only(path: &Path) -> Result<MapStore, MapStoreError> {
        let file = path.to_path_buf();
        let conn = Connection::open_with_flags(
            path,
            OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(|source| MapStoreError::Sqlite {
            file: file.clone(),
            source,
        })?;
        let store = MapStore { conn, file };
        store.check()?;
        Ok(store)
    }

    /// The checks of [`MapStore::open_read_only`].
    pub fn check(&self) -> Result<(), MapStoreError> {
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
        let verdict: String = self
            .conn
            .query_row("PRAGMA integrity_check(1)", [], |r| r.get(0))
            .map_err(|e| corrupt(e.to_string()))?;
        if verdict != "ok" {
            return Err(corrupt(verdict));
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

    fn meta(&self, key: &str) -> Result<String, MapStoreError> {
        self.conn
            .query_row("SELECT value FROM meta WHERE key = ?1", [key], |r| r.get(0))
            .optional()
            .map_err(self.sqlite())?
            .ok_or_else(|| MapStoreError::Corrupt {
                file: self.file.clone(),
                detail: format!("no {key} in its meta table"),
            })
    }

    /// Refuses a map whose descriptors come from another model.
    pub fn require_model(&self, model_sha256: &str) -> Result<(), MapStoreError> {
        let stored = self.meta("model_sha256")?;
        if stored != model_sha256 {
            return Err(MapStoreError::Model {
                file: self.file.clone(),
                stored,
                expected: model_sha256.to_string(),
            });
        }
        Ok(())
    }

    /// Appends keyframes in one transaction: all of them are in the file afterwards, or (after
    /// a crash) none.
    pub fn append(&mut self, keyframes: &[MapKeyframe]) -> Result<(), MapStoreError> {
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
            for k in keyframes {
                let t = k.world_from_body.translation.vector;
                let kp: Vec<f32> = k
                    .features
                    .keypoints_px()
                    .iter()
                    .flatten()
                    .copied()
                    .collect();
                let blobs = [
                    f64s_blob(&[t.x, t.y, t.z]),
                    f64s_blob(&xyzw(&k.world_from_body.rotation)),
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
        }
        tx.commit().map_err(err)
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
            .map_err(self.sqlite())?;
        let (width_px, height_px, f_px, cx_px, cy_px, baseline_m, xyz, q) = row;
        Ok(RectifiedCamera {
            width_px,
            height_px,
            f_px,
            cx_px,
            cy_px,
            baseline_m,
            body_from_cam: isometry(
                blob_f64s(&xyz).ok_or_else(|| bad("translation"))?,
                blob_f64s(&q).ok_or_else(|| bad("rotation"))?,
            ),
        })
    }

    /// Every keyframe, in id order.
    pub fn keyframes(&self) -> Result<Vec<MapKeyframe>, MapStoreError> {
        let camera = self.camera()?;
        let mut stmt = self
            .conn
            .prepare("SELECT * FROM keyframes ORDER BY id")
            .map_err(self.sqlite())?;
        let rows = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, i64>(1)?,
                    r.get::<_, u32>(2)?,
                    r.get::<_, Vec<u8>>(3)?,
                    r.get::<_, Vec<u8>>(4)?,
                    r.get::<_, Vec<u8>>(5)?,
                    r.get::<_, Vec<u8>>(6)?,
                    r.get::<_, Vec<u8>>(7)?,
                    r.get::<_, Vec<u8>>(8)?,
                    r.get::<_, i64>(9)?,
                ))
            })
            .map_err(self.sqlite())?;
        let mut out = Vec::new();
        for row in rows {
            let (id, t_ns, world, xyz, q, desc, kp, orb, depth, checksum) =
                row.map_err(self.sqlite())?;
            let bad = |what: &str| MapStoreError::Record {
                file: self.file.clone(),
                id,
                what: what.to_string(),
            };
            let blobs: [&[u8]; 6] = [&xyz, &q, &desc, &kp, &orb, &depth];
            if row_checksum(id, t_ns, world, &blobs) != checksum {
                return Err(MapStoreError::Corrupt {
                    file: self.file.clone(),
                    detail: format!("keyframe {id} does not match its checksum"),
                });
            }
            let kp = blob_f32s(&kp).ok_or_else(|| bad("keypoints are not f32 pairs"))?;
            if !kp.len().is_multiple_of(2) || !orb.len().is_multiple_of(32) {
                return Err(bad("keypoints or ORB descriptors have a partial entry"));
            }
            let keypoints: Vec<[f32; 2]> = kp.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
            let descriptors: Vec<[u8; 32]> = orb
                .chunks_exact(32)
                .filter_map(|c| c.try_into().ok())
                .collect();
            let depth = blob_f32s(&depth).ok_or_else(|| bad("depths are not f32"))?;
            let features =
                KeyframeFeatures::from_parts(camera.clone(), keypoints, descriptors, depth)
                    .map_err(|e| bad(&e.to_string()))?;
            out.push(MapKeyframe {
                id: id as u64,
                t_ns,
                world,
                world_from_body: isometry(
                    blob_f64s(&xyz).ok_or_else(|| bad("position"))?,
                    blob_f64s(&q).ok_or_else(|| bad("orientation"))?,
                ),
                descriptor: blob_f32s(&desc).ok_or_else(|| bad("descriptor is not f32"))?,
                features,
            });
        }
        Ok(out)
    }

    /// Counts, span and size, for `relocd map info`.
    pub fn info(&self) -> Result<MapInfo, MapStoreError> {
        let (keyframes, worlds, first, last): (i64, i64, Option<i64>, Option<i64>) = self
            .conn
            .query_row(
                "SELECT COUNT(*), COUNT(DISTINCT world), MIN(t_ns), MAX(t_ns) FROM keyframes",
                [],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)),
            )
            .map_err(self.sqlite())?;
        let file_bytes = std::fs::metadata(&self.file).map(|m| m.len()).unwrap_or(0);
        Ok(MapInfo {
            file: self.file.display().to_string(),
            format_version: FORMAT_VERSION,
            model_sha256: self.meta("model_sha256")?,
            keyframes: keyframes as u64,
            worlds: worlds as u64,
            first_t_ns: first,
            last_t_ns: last,
            file_bytes,
            bytes_per_keyframe: (keyframes > 0).then(|| file_bytes as f64 / keyframes as f64),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> RectifiedCamera {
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

    fn keyframe(id: u64) -> MapKeyframe {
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
        let kfs: Vec<MapKeyframe> = (0..n).map(keyframe).collect();
        m.append(&kfs).expect("append");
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
        assert_eq!((info.keyframes, info.worlds), (25, 3));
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
