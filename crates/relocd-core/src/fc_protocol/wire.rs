//! MAVLink framing, owned by relocd rather than the `mavlink` crate's connections, for what a
//! link that steers a vehicle needs: a frame is taken only whole and with a good CRC, a broken
//! one costs one byte of resynchronisation (never the next frames), each UDP datagram is parsed
//! on its own, and the raw frame (version, signature) reaches the link's policy. Messages are
//! encoded and decoded with the crate's generated dialect.

use std::net::SocketAddr;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavlinkVersion, Message};

/// MAVLink 2 and 1 start-of-frame bytes.
const STX_V2: u8 = 0xFD;
const STX_V1: u8 = 0xFE;
/// Bytes from the start marker to the payload.
const HEADER_V2: usize = 10;
const HEADER_V1: usize = 6;
/// Link id, 48-bit timestamp and 48-bit signature that follow a signed MAVLink 2 frame.
pub const SIGNATURE_LEN: usize = 13;
/// The only incompatibility flag relocd understands (MAVLink 2 "signed").
pub const IFLAG_SIGNED: u8 = 0x01;
/// Longest frame: MAVLink 2 header, 255 payload bytes, CRC and signature.
pub const MAX_FRAME: usize = HEADER_V2 + 255 + 2 + SIGNATURE_LEN;
/// PARAM_SET's message id: a PARAM_SET the dialect cannot decode (an unknown `param_type`)
/// still gets an answer.
const PARAM_SET_ID: u32 = 23;

/// One whole frame with a good CRC, as it came off the link. Only the scanner makes one, so
/// its header fields are always there.
#[derive(Clone, Debug, PartialEq)]
pub struct RawFrame {
    bytes: Vec<u8>,
    /// The socket address it came from (UDP only).
    pub from: Option<SocketAddr>,
}

impl RawFrame {
    /// The whole frame, start byte to signature.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }

    pub fn version(&self) -> MavlinkVersion {
        if self.bytes[0] == STX_V2 {
            MavlinkVersion::V2
        } else {
            MavlinkVersion::V1
        }
    }

    pub fn is_signed(&self) -> bool {
        self.version() == MavlinkVersion::V2 && self.bytes[2] & IFLAG_SIGNED != 0
    }

    fn header_len(&self) -> usize {
        match self.version() {
            MavlinkVersion::V2 => HEADER_V2,
            MavlinkVersion::V1 => HEADER_V1,
        }
    }

    pub fn sequence(&self) -> u8 {
        self.bytes[if self.version() == MavlinkVersion::V2 {
            4
        } else {
            2
        }]
    }

    pub fn system_id(&self) -> u8 {
        self.bytes[if self.version() == MavlinkVersion::V2 {
            5
        } else {
            3
        }]
    }

    pub fn component_id(&self) -> u8 {
        self.bytes[if self.version() == MavlinkVersion::V2 {
            6
        } else {
            4
        }]
    }

    pub fn message_id(&self) -> u32 {
        match self.version() {
            MavlinkVersion::V2 => {
                u32::from_le_bytes([self.bytes[7], self.bytes[8], self.bytes[9], 0])
            }
            MavlinkVersion::V1 => u32::from(self.bytes[5]),
        }
    }

    pub fn payload(&self) -> &[u8] {
        let start = self.header_len();
        &self.bytes[start..start + usize::from(self.bytes[1])]
    }

    /// The signature block (link id, timestamp, signature) of a signed frame.
    pub fn signature(&self) -> Option<&[u8]> {
        self.is_signed()
            .then(|| &self.bytes[self.bytes.len() - SIGNATURE_LEN..])
    }

    /// Decodes the payload with the dialect.
    pub fn decode(&self) -> Decoded {
        match MavMessage::parse(self.version(), self.message_id(), self.payload()) {
            Ok(m) => Decoded::Message(Box::new(m)),
            Err(_) if self.message_id() == PARAM_SET_ID => {
                // PARAM_SET: value f32, target system, target component, id char[16], type.
                let mut p = [0u8; 23];
                let n = self.payload().len().min(23);
                p[..n].copy_from_slice(&self.payload()[..n]);
                let id = p[6..22].split(|b| *b == 0).next().unwrap_or(&[]);
                Decoded::ParamSetOfUnknownType {
                    target_system: p[4],
                    target_component: p[5],
                    param_id: String::from_utf8_lossy(id).into_owned(),
                    param_type: p[22],
                }
            }
            Err(_) => Decoded::Undecodable,
        }
    }
}

/// What a frame's payload holds.
#[derive(Clone, Debug, PartialEq)]
pub enum Decoded {
    Message(Box<MavMessage>),
    /// A PARAM_SET whose `param_type` is no MAV_PARAM_TYPE.
    ParamSetOfUnknownType {
        target_system: u8,
        target_component: u8,
        param_id: String,
        param_type: u8,
    },
    /// A message id or field value the dialect does not know.
    Undecodable,
}

/// One step of scanning bytes for frames.
#[derive(Debug, PartialEq)]
enum Step {
    /// A whole frame of this many bytes starts the buffer.
    Frame(usize),
    /// The buffer starts with this many bytes that begin no frame.
    Skip(usize),
    /// The buffer starts with the beginning of a frame; more bytes are needed.
    Incomplete,
}

fn scan(buf: &[u8]) -> Step {
    let Some(start) = buf.iter().position(|b| *b == STX_V2 || *b == STX_V1) else {
        return Step::Skip(buf.len());
    };
    if start > 0 {
        return Step::Skip(start);
    }
    let v2 = buf[0] == STX_V2;
    let header = if v2 { HEADER_V2 } else { HEADER_V1 };
    if buf.len() < header {
        return Step::Incomplete;
    }
    let signed = v2 && buf[2] & IFLAG_SIGNED != 0;
    if v2 && buf[2] & !IFLAG_SIGNED != 0 {
        // An incompatibility flag we do not implement: not a frame we may parse.
        return Step::Skip(1);
    }
    let len = header + usize::from(buf[1]) + 2 + if signed { SIGNATURE_LEN } else { 0 };
    if buf.len() < len {
        return Step::Incomplete;
    }
    let msgid = if v2 {
        u32::from_le_bytes([buf[7], buf[8], buf[9], 0])
    } else {
        u32::from(buf[5])
    };
    if MavMessage::default_message_from_id(msgid).is_none() {
        // Unknown id: its CRC cannot be checked, so its length cannot be trusted either.
        return Step::Skip(1);
    }
    let crc_at = header + usize::from(buf[1]);
    let crc = u16::from_le_bytes([buf[crc_at], buf[crc_at + 1]]);
    if mavlink::calculate_crc(&buf[1..crc_at], MavMessage::extra_crc(msgid)) != crc {
        return Step::Skip(1);
    }
    Step::Frame(len)
}

/// Frames of one UDP datagram, and how many of its bytes began none. A start byte whose frame
/// would run past the datagram is skipped like any other byte that begins no frame.
pub fn frames_of_datagram(datagram: &[u8], from: Option<SocketAddr>) -> (Vec<RawFrame>, usize) {
    let mut frames = Vec::new();
    let mut skipped = 0;
    let mut at = 0;
    while at < datagram.len() {
        match scan(&datagram[at..]) {
            Step::Frame(n) => {
                frames.push(RawFrame {
                    bytes: datagram[at..at + n].to_vec(),
                    from,
                });
                at += n;
            }
            Step::Skip(n) => {
                skipped += n;
                at += n;
            }
            // A frame cannot continue past its datagram: this start byte begins none, but a
            // frame may still start after it.
            Step::Incomplete => {
                skipped += 1;
                at += 1;
            }
        }
    }
    (frames, skipped)
}

/// Frames of a byte stream (TCP, serial), fed in pieces; keeps at most one partial frame.
#[derive(Debug, Default)]
pub struct StreamDeframer {
    buf: Vec<u8>,
    /// Bytes dropped while resynchronising.
    pub skipped: u64,
}

impl StreamDeframer {
    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<RawFrame>) {
        self.buf.extend_from_slice(bytes);
        let mut at = 0;
        loop {
            match scan(&self.buf[at..]) {
                Step::Frame(n) => {
                    out.push(RawFrame {
                        bytes: self.buf[at..at + n].to_vec(),
                        from: None,
                    });
                    at += n;
                }
                Step::Skip(0) | Step::Incomplete => break,
                Step::Skip(n) => {
                    self.skipped += n as u64;
                    at += n;
                }
            }
        }
        self.buf.drain(..at);
    }
}

/// Encodes a MAVLink 2 frame; `signed` sets the flag and leaves room for the signature block,
/// which the caller fills (see `signing`).
pub fn encode_v2(
    system_id: u8,
    component_id: u8,
    sequence: u8,
    msg: &MavMessage,
    signed: bool,
) -> Vec<u8> {
    let mut payload = [0u8; 255];
    let n = msg.ser(MavlinkVersion::V2, &mut payload);
    let id = msg.message_id().to_le_bytes();
    let mut out = Vec::with_capacity(MAX_FRAME);
    out.extend_from_slice(&[
        STX_V2,
        n as u8,
        if signed { IFLAG_SIGNED } else { 0 },
        0,
        sequence,
        system_id,
        component_id,
        id[0],
        id[1],
        id[2],
    ]);
    out.extend_from_slice(&payload[..n]);
    let crc = mavlink::calculate_crc(&out[1..], MavMessage::extra_crc(msg.message_id()));
    out.extend_from_slice(&crc.to_le_bytes());
    if signed {
        out.extend_from_slice(&[0u8; SIGNATURE_LEN]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega as apm;

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::default())
    }

    #[test]
    fn a_truncated_frame_costs_only_itself_in_a_stream_and_in_a_datagram() {
        let good = encode_v2(1, 1, 7, &heartbeat(), false);
        let truncated = &good[..10];
        // Stream: garbage, a cut-off header, then two whole frames.
        let mut bytes = vec![0x00, 0x55];
        bytes.extend_from_slice(truncated);
        bytes.extend_from_slice(&good);
        bytes.extend_from_slice(&good);
        let mut d = StreamDeframer::default();
        let mut out = Vec::new();
        // Fed a byte at a time, as a slow serial link delivers it.
        for b in &bytes {
            d.push(std::slice::from_ref(b), &mut out);
        }
        assert_eq!(out.len(), 2, "both whole frames after the cut-off one");
        assert_eq!(out[0].sequence(), 7);
        assert_eq!(out[0].decode(), Decoded::Message(Box::new(heartbeat())));
        // Datagram: a cut-off frame costs its own bytes, whether a whole frame comes before it
        // or after it.
        let mut datagram = good.clone();
        datagram.extend_from_slice(truncated);
        datagram.extend_from_slice(&good);
        let (frames, skipped) = frames_of_datagram(&datagram, None);
        assert_eq!(frames.len(), 2);
        assert_eq!(skipped, truncated.len());
    }

    #[test]
    fn a_bad_crc_or_an_unknown_flag_is_skipped() {
        let mut bad = encode_v2(1, 1, 0, &heartbeat(), false);
        let last = bad.len() - 1;
        bad[last] ^= 0xFF;
        assert_eq!(frames_of_datagram(&bad, None).0.len(), 0);
        let mut flagged = encode_v2(1, 1, 0, &heartbeat(), false);
        flagged[2] = 0x02;
        assert_eq!(frames_of_datagram(&flagged, None).0.len(), 0);
    }

    #[test]
    fn a_param_set_of_an_unknown_type_is_still_understood() {
        let set = MavMessage::PARAM_SET(apm::PARAM_SET_DATA {
            param_value: 1.0,
            target_system: 1,
            target_component: 197,
            param_id: (*b"PR_THRESHOLD\0\0\0\0").into(),
            param_type: apm::MavParamType::MAV_PARAM_TYPE_REAL32,
        });
        let mut frame = encode_v2(255, 190, 0, &set, false);
        // param_type is the payload's last byte; set it to 200 and fix the CRC.
        let n = usize::from(frame[1]);
        frame[HEADER_V2 + n - 1] = 200;
        let crc = mavlink::calculate_crc(&frame[1..HEADER_V2 + n], MavMessage::extra_crc(23));
        frame[HEADER_V2 + n..HEADER_V2 + n + 2].copy_from_slice(&crc.to_le_bytes());
        let (frames, _) = frames_of_datagram(&frame, None);
        assert_eq!(
            frames[0].decode(),
            Decoded::ParamSetOfUnknownType {
                target_system: 1,
                target_component: 197,
                param_id: "PR_THRESHOLD".to_string(),
                param_type: 200
            }
        );
    }
}
