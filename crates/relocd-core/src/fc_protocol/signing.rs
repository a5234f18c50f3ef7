//! MAVLink 2 message signing (<https://mavlink.io/en/guide/message_signing.html>): outgoing
//! frames carry a 48-bit SHA-256 signature over the secret key, the frame, the link id and a
//! timestamp; incoming ones are accepted only with a good signature and a timestamp newer than
//! the last one of their stream (link id, system, component), and a new stream only within a
//! minute of our own clock. Timestamps count 10 µs since 2015-01-01 00:00 UTC. A companion
//! without a real-time clock may boot in 1970, so the last timestamp is persisted and the
//! clock never starts below it.
//!
//! A timestamp from the future is as harmful as a replayed one: taken, it moves our clock (and
//! the persisted file) ahead, and every honest peer's new stream is then "old", across
//! restarts. So a frame stamped more than `max_ahead` past our clock (the system clock, or the
//! persisted start where that is later) is refused, and our clock moves at most that far per
//! start-up.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::wire::{RawFrame, SIGNATURE_LEN};

/// A new stream whose timestamp is this far behind ours is refused (the spec's one minute).
const NEW_STREAM_MAX_AGE: u64 = 60 * 100_000;
/// Streams remembered at most; only frames with a good signature add one.
const MAX_STREAMS: usize = 1024;
/// How often the timestamp is persisted, in ticks (10 s). A restart starts this far past the
/// persisted value, so a crash between two saves cannot reuse a timestamp.
pub const PERSIST_EVERY: u64 = 10 * 100_000;
/// Seconds from the UNIX epoch to the signing epoch (2015-01-01 00:00 UTC).
const EPOCH_2015_S: u64 = 1_420_070_400;

/// The 32-byte secret key. Its `Debug` never shows it.
#[derive(Clone)]
pub struct SecretKey([u8; 32]);

impl std::fmt::Debug for SecretKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SecretKey(..)")
    }
}

#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("signing key file {file}: {source}")]
    Read {
        file: String,
        source: std::io::Error,
    },
    #[error("signing key file {file} is readable by group or others (mode {mode:o}); chmod 600 it")]
    Mode { file: String, mode: u32 },
    #[error("signing key file {file}: expected 64 hexadecimal characters (32 bytes)")]
    Format { file: String },
}

impl SecretKey {
    /// Reads a key file: 64 hexadecimal characters (surrounding white space allowed), a
    /// regular file that only its owner may read.
    pub fn load(path: &Path) -> Result<SecretKey, KeyError> {
        use std::os::unix::fs::PermissionsExt;
        let file = path.display().to_string();
        let meta = std::fs::metadata(path).map_err(|source| KeyError::Read {
            file: file.clone(),
            source,
        })?;
        let mode = meta.permissions().mode() & 0o777;
        if meta.is_file() && mode & 0o077 != 0 {
            return Err(KeyError::Mode { file, mode });
        }
        let text =
            crate::util::text_file::read_text(path, 4096).map_err(|source| KeyError::Read {
                file: file.clone(),
                source,
            })?;
        Self::from_hex(text.trim()).ok_or(KeyError::Format { file })
    }

    pub fn from_hex(hex: &str) -> Option<SecretKey> {
        if hex.len() != 64 || !hex.is_ascii() {
            return None;
        }
        let mut key = [0u8; 32];
        for (i, b) in key.iter_mut().enumerate() {
            *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok()?;
        }
        Some(SecretKey(key))
    }
}

/// Why a frame was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refusal {
    /// No signature where one is required (MAVLink 1 frames are always unsigned).
    Unsigned,
    /// The signature does not match the key.
    BadSignature,
    /// The timestamp is not newer than the last one of its stream.
    Replayed,
    /// A new stream whose timestamp is more than a minute behind ours.
    Old,
    /// A timestamp further ahead of our clock than the signer allows.
    Future,
}

/// Which unsigned frames are taken while signing is on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UnsignedPolicy {
    None,
    /// HEARTBEAT and RADIO_STATUS only, as PX4 accepts them unsigned (a radio inserts
    /// RADIO_STATUS and cannot sign it).
    HeartbeatRadio,
}

/// Signing state of one link.
#[derive(Debug)]
pub struct Signer {
    key: SecretKey,
    link_id: u8,
    unsigned: UnsignedPolicy,
    timestamp: u64,
    /// Where our clock started: the persisted value's successor, or 0.
    start: u64,
    /// How far past `max(system clock, start)` a received timestamp may be, in ticks.
    max_ahead: u64,
    streams: HashMap<(u8, u8, u8), u64>,
    store: Option<PathBuf>,
    persisted: u64,
}

/// The signing clock now, from the system clock (0 when it reads before 2015).
fn clock_now() -> u64 {
    let us = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0);
    us.saturating_sub(EPOCH_2015_S * 1_000_000) / 10
}

fn signature(key: &SecretKey, signed_part: &[u8]) -> [u8; 6] {
    let mut h = Sha256::new();
    h.update(key.0);
    h.update(signed_part);
    let d = h.finalize();
    let mut s = [0u8; 6];
    s.copy_from_slice(&d[..6]);
    s
}

/// Converts seconds to signing ticks (10 µs), saturating.
pub fn ticks_of_s(s: f64) -> u64 {
    (s.max(0.0) * 100_000.0).min(u64::MAX as f64) as u64
}

impl Signer {
    /// A signer whose timestamp starts past the one persisted in `store` (if any), refusing
    /// received timestamps more than `max_ahead` ticks past its clock.
    pub fn new(
        key: SecretKey,
        link_id: u8,
        unsigned: UnsignedPolicy,
        max_ahead: u64,
        store: Option<PathBuf>,
    ) -> Signer {
        let persisted = store
            .as_deref()
            .and_then(|p| crate::util::text_file::read_text(p, 64).ok())
            .and_then(|t| t.trim().parse::<u64>().ok())
            .unwrap_or(0);
        let start = if persisted > 0 {
            persisted + PERSIST_EVERY
        } else {
            0
        };
        let now = clock_now();
        if start > now.saturating_add(max_ahead)
            && let Some(p) = &store
        {
            tracing::warn!(
                file = %p.display(),
                ahead_s = (start - now) as f64 / 1e5,
                "the persisted signing timestamp is ahead of the system clock by more than \
                 mavlink.signing_max_ahead_s; peers with a correct clock are refused until it \
                 is reached (docs/security.md: delete the file to recover)"
            );
        }
        Signer {
            key,
            link_id,
            unsigned,
            timestamp: start.max(now),
            start,
            max_ahead,
            streams: HashMap::new(),
            store,
            persisted,
        }
    }

    pub fn timestamp(&self) -> u64 {
        self.timestamp
    }

    /// Fills the signature block of a frame encoded with room for it.
    pub fn sign(&mut self, frame: &mut [u8]) {
        self.timestamp = (self.timestamp + 1).max(clock_now());
        self.sign_at(frame, self.timestamp);
    }

    fn sign_at(&self, frame: &mut [u8], timestamp: u64) {
        let n = frame.len();
        let block = &mut frame[n - SIGNATURE_LEN..];
        block[0] = self.link_id;
        block[1..7].copy_from_slice(&timestamp.to_le_bytes()[..6]);
        let s = signature(&self.key, &frame[..n - 6]);
        frame[n - 6..].copy_from_slice(&s);
    }

    /// Checks a received frame; on success its stream's timestamp advances.
    pub fn verify(&mut self, frame: &RawFrame) -> Result<(), Refusal> {
        let Some(block) = frame.signature() else {
            // HEARTBEAT is message 0, RADIO_STATUS 109.
            let harmless = matches!(frame.message_id(), 0 | 109);
            return if self.unsigned == UnsignedPolicy::HeartbeatRadio && harmless {
                Ok(())
            } else {
                Err(Refusal::Unsigned)
            };
        };
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&block[1..7]);
        let ts = u64::from_le_bytes(ts);
        let bytes = frame.bytes();
        if signature(&self.key, &bytes[..bytes.len() - 6]) != block[7..13] {
            return Err(Refusal::BadSignature);
        }
        let stream = (block[0], frame.system_id(), frame.component_id());
        let now = clock_now();
        self.timestamp = self.timestamp.max(now);
        if ts > now.max(self.start).saturating_add(self.max_ahead) {
            return Err(Refusal::Future);
        }
        match self.streams.get(&stream) {
            Some(&last) if ts <= last => return Err(Refusal::Replayed),
            None if ts + NEW_STREAM_MAX_AGE < self.timestamp => return Err(Refusal::Old),
            None if self.streams.len() >= MAX_STREAMS => return Err(Refusal::Old),
            _ => {}
        }
        self.streams.insert(stream, ts);
        self.timestamp = self.timestamp.max(ts);
        Ok(())
    }

    /// The timestamp to persist, when it moved [`PERSIST_EVERY`] past the last one persisted
    /// (or `force`); the caller writes it with [`persist`] off the link task.
    pub fn due_for_persisting(&mut self, force: bool) -> Option<(PathBuf, u64)> {
        let path = self.store.clone()?;
        if force || self.timestamp >= self.persisted + PERSIST_EVERY {
            self.persisted = self.timestamp;
            return Some((path, self.timestamp));
        }
        None
    }
}

/// Writes a signing timestamp atomically.
pub fn persist(path: &Path, timestamp: u64) -> std::io::Result<()> {
    crate::util::text_file::write_atomic(path, format!("{timestamp}\n").as_bytes(), 0o600)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fc_protocol::wire::{encode_v2, frames_of_datagram};
    use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};

    /// The default `mavlink.signing_max_ahead_s` (60 s), in ticks.
    const AHEAD: u64 = 60 * 100_000;

    fn key(b: u8) -> SecretKey {
        SecretKey([b; 32])
    }

    fn signed_frame(s: &mut Signer) -> RawFrame {
        let msg = MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::default());
        let mut bytes = encode_v2(1, 1, 0, &msg, true);
        s.sign(&mut bytes);
        frames_of_datagram(&bytes, None).0.remove(0)
    }

    #[test]
    fn good_signatures_pass_once_and_wrong_keys_replays_and_old_streams_do_not() {
        let mut tx = Signer::new(key(7), 3, UnsignedPolicy::None, AHEAD, None);
        let mut rx = Signer::new(key(7), 0, UnsignedPolicy::None, AHEAD, None);
        let f = signed_frame(&mut tx);
        assert_eq!(rx.verify(&f), Ok(()));
        assert_eq!(rx.verify(&f), Err(Refusal::Replayed));
        let mut wrong = Signer::new(key(8), 3, UnsignedPolicy::None, AHEAD, None);
        assert_eq!(
            rx.verify(&signed_frame(&mut wrong)),
            Err(Refusal::BadSignature)
        );
        // A new stream (link id 4) from two minutes ago.
        let old = Signer::new(key(7), 4, UnsignedPolicy::None, AHEAD, None);
        let msg = MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::default());
        let mut bytes = encode_v2(1, 1, 0, &msg, true);
        old.sign_at(&mut bytes, clock_now() - 2 * 60 * 100_000);
        let f = frames_of_datagram(&bytes, None).0.remove(0);
        assert_eq!(rx.verify(&f), Err(Refusal::Old));
        let unsigned = frames_of_datagram(
            &encode_v2(
                1,
                1,
                0,
                &MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::default()),
                false,
            ),
            None,
        )
        .0
        .remove(0);
        assert_eq!(rx.verify(&unsigned), Err(Refusal::Unsigned));
        let mut lenient = Signer::new(key(7), 0, UnsignedPolicy::HeartbeatRadio, AHEAD, None);
        assert_eq!(lenient.verify(&unsigned), Ok(()));
    }

    #[test]
    fn a_persisted_timestamp_keeps_the_clock_ahead_of_a_clock_that_went_back() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let store = dir.path().join("signing_timestamp");
        let future = clock_now() + 1_000_000_000;
        persist(&store, future).expect("persist");
        let s = Signer::new(key(1), 0, UnsignedPolicy::None, AHEAD, Some(store));
        assert_eq!(s.timestamp(), future + PERSIST_EVERY);
    }

    #[test]
    fn a_timestamp_from_the_future_is_refused_and_moves_nothing() {
        // #37: one signed frame stamped 116 days ahead was taken and persisted, and honest
        // peers were "old" after the next restart.
        let dir = tempfile::tempdir().expect("temporary folder");
        let store = dir.path().join("signing_timestamp");
        let mut rx = Signer::new(key(7), 0, UnsignedPolicy::None, AHEAD, Some(store.clone()));
        let tx = Signer::new(key(7), 3, UnsignedPolicy::None, AHEAD, None);
        let frame_at = |ts: u64| {
            let msg = MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::default());
            let mut bytes = encode_v2(1, 1, 0, &msg, true);
            tx.sign_at(&mut bytes, ts);
            frames_of_datagram(&bytes, None).0.remove(0)
        };
        let before = rx.timestamp();
        let far = clock_now() + 1_000_000_000_000;
        assert_eq!(rx.verify(&frame_at(far)), Err(Refusal::Future));
        assert!(rx.timestamp() < before + AHEAD, "the clock moved");
        assert!(
            rx.due_for_persisting(true).expect("a store").1 < far,
            "the refused timestamp would be saved"
        );
        // Within the bound (30 s ahead) is taken, as the spec asks of a clock behind a peer's.
        let near = clock_now() + AHEAD / 2;
        assert_eq!(rx.verify(&frame_at(near)), Ok(()));
        assert!(rx.timestamp() >= near);
        // An honest peer's new stream after a restart is not "old".
        persist(&store, rx.timestamp()).expect("persist");
        let mut again = Signer::new(key(7), 0, UnsignedPolicy::None, AHEAD, Some(store));
        let honest = Signer::new(key(7), 5, UnsignedPolicy::None, AHEAD, None);
        let msg = MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::default());
        let mut bytes = encode_v2(1, 1, 0, &msg, true);
        honest.sign_at(&mut bytes, clock_now());
        let f = frames_of_datagram(&bytes, None).0.remove(0);
        assert_eq!(again.verify(&f), Ok(()));
    }

    #[test]
    fn key_files_must_be_private_and_hexadecimal() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().expect("temporary folder");
        let f = dir.path().join("key");
        std::fs::write(&f, format!("{}\n", "ab".repeat(32))).expect("write");
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        let e = SecretKey::load(&f).expect_err("world-readable");
        assert!(e.to_string().contains("chmod 600"), "{e}");
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o600)).expect("chmod");
        let k = SecretKey::load(&f).expect("private key");
        assert_eq!(format!("{k:?}"), "SecretKey(..)");
        std::fs::write(&f, "not hex").expect("write");
        assert!(matches!(SecretKey::load(&f), Err(KeyError::Format { .. })));
    }
}
