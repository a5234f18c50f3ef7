//! Reads MAVProxy/pymavlink telemetry logs (`.tlog`): per message, the receive time as a
//! big-endian u64 of microseconds since the UNIX epoch, then the raw MAVLink 1 or 2 frame.

use std::path::{Path, PathBuf};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavlinkVersion, Message};

#[derive(Debug, thiserror::Error)]
pub enum TlogError {
    #[error("cannot read {file}: {source}")]
    Read {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{file}: byte {offset}: {message}")]
    Format {
        file: PathBuf,
        offset: usize,
        message: String,
    },
}

/// One logged message.
#[derive(Clone, Debug)]
pub struct TlogRecord {
    /// Receive time, µs since the UNIX epoch.
    pub t_us: u64,
    pub system: u8,
    pub component: u8,
    pub message: MavMessage,
}

const V1_MAGIC: u8 = 0xFE;
const V2_MAGIC: u8 = 0xFD;
/// MAVLink 2 incompatibility flag: the frame carries a 13-byte signature.
const V2_SIGNED: u8 = 0x01;

/// Reads every message of a log; messages of unknown ids are skipped, a truncated last record
/// (the logger was stopped mid-write) is ignored.
pub fn read_tlog(path: &Path) -> Result<Vec<TlogRecord>, TlogError> {
    let bytes = std::fs::read(path).map_err(|source| TlogError::Read {
        file: path.to_path_buf(),
        source,
    })?;
    parse_tlog(&bytes, path)
}

/// Parses the bytes of a log; `file` names it in errors.
pub fn parse_tlog(bytes: &[u8], file: &Path) -> Result<Vec<TlogRecord>, TlogError> {
    let mut out = Vec::new();
    let mut at = 0;
    while at + 8 < bytes.len() {
        let bad = |offset: usize, message: String| TlogError::Format {
            file: file.to_path_buf(),
            offset,
            message,
        };
        let mut stamp = [0u8; 8];
        stamp.copy_from_slice(&bytes[at..at + 8]);
        let t_us = u64::from_be_bytes(stamp);
        let f = &bytes[at + 8..];
        let header_len = match f[0] {
            V2_MAGIC => 10,
            V1_MAGIC => 6,
            _ => 0,
        };
        if header_len > 0 && f.len() < header_len {
            break;
        }
        let (version, header, len, system, component, msgid, trailer) = match f[0] {
            V2_MAGIC if f.len() >= 10 => {
                let signed = f[2] & V2_SIGNED != 0;
                let msgid = u32::from(f[7]) | u32::from(f[8]) << 8 | u32::from(f[9]) << 16;
                (
                    MavlinkVersion::V2,
                    10,
                    usize::from(f[1]),
                    f[5],
                    f[6],
                    msgid,
                    if signed { 2 + 13 } else { 2 },
                )
            }
            V1_MAGIC if f.len() >= 6 => (
                MavlinkVersion::V1,
                6,
                usize::from(f[1]),
                f[3],
                f[4],
                u32::from(f[5]),
                2,
            ),
            m => {
                return Err(bad(
                    at + 8,
                    format!("expected a MAVLink frame (0xFD or 0xFE), found 0x{m:02X}"),
                ));
            }
        };
        let total = header + len + trailer;
        if f.len() < total {
            break;
        }
        if let Ok(message) = MavMessage::parse(version, msgid, &f[header..header + len]) {
            out.push(TlogRecord {
                t_us,
                system,
                component,
                message,
            });
        }
        at += 8 + total;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::MavHeader;
    use mavlink::dialects::ardupilotmega as apm;

    #[test]
    fn records_round_trip_and_a_truncated_tail_is_ignored() {
        let mut log = Vec::new();
        for (i, t) in [(1u8, 10u64), (2, 20)] {
            log.extend_from_slice(&t.to_be_bytes());
            let msg = MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
                custom_mode: u32::from(i),
                ..Default::default()
            });
            let header = MavHeader {
                system_id: 1,
                component_id: 197,
                sequence: i,
            };
            mavlink::write_v2_msg(&mut log, header, &msg).expect("encode");
        }
        log.extend_from_slice(&30u64.to_be_bytes());
        log.extend_from_slice(&[0xFD, 9, 0]);
        let records = parse_tlog(&log, Path::new("test.tlog")).expect("parse");
        assert_eq!(records.len(), 2);
        assert_eq!(records[1].t_us, 20);
        assert_eq!(records[1].component, 197);
        assert!(matches!(&records[1].message, MavMessage::HEARTBEAT(h) if h.custom_mode == 2));
        let err = parse_tlog(&[0u8; 12], Path::new("x.tlog")).expect_err("garbage");
        assert!(err.to_string().contains("x.tlog: byte 8"), "{err}");
    }
}
