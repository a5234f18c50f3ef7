//! A bounded reader of OMG CDR, the encoding of ROS 2 messages on the wire (DDS) and in
//! rosbag2 MCAP files.
//!
//! Only what ROS 2 message types need: primitives, strings, fixed arrays and sequences of
//! primitives, in XCDR1 (`CDR_LE`/`CDR_BE`, what ROS 2's RMWs write) or plain XCDR2 (`CDR2`,
//! which caps alignment at 4 bytes; Cyclone DDS may choose it). Every length read from the input
//! is checked against the bytes left before anything is sized by it, so a hostile length cannot
//! make the reader allocate.

/// Why a CDR buffer could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CdrError {
    #[error("{field}: the message ends at byte {len}, {need} more bytes were needed")]
    Truncated {
        field: &'static str,
        len: usize,
        need: usize,
    },
    #[error(
        "unsupported CDR encapsulation {0:#06x} (expected CDR_LE/BE 0x0000-0x0001 or plain XCDR2 0x0006-0x0007)"
    )]
    Encapsulation(u16),
    #[error("{field}: a string must end with NUL and be UTF-8")]
    BadString { field: &'static str },
    #[error("{field}: {message}")]
    Invalid {
        field: &'static str,
        message: String,
    },
}

/// Byte order and alignment rule of one serialized message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Encoding {
    pub little_endian: bool,
    /// The largest alignment a primitive gets: 8 in XCDR1, 4 in XCDR2.
    pub max_align: usize,
}

impl Encoding {
    /// The encoding named by the 2-byte representation identifier of an encapsulation header.
    pub fn from_identifier(id: [u8; 2]) -> Result<Encoding, CdrError> {
        match u16::from_be_bytes(id) {
            0x0000 => Ok(Encoding {
                little_endian: false,
                max_align: 8,
            }),
            0x0001 => Ok(Encoding {
                little_endian: true,
                max_align: 8,
            }),
            0x0006 => Ok(Encoding {
                little_endian: false,
                max_align: 4,
            }),
            0x0007 => Ok(Encoding {
                little_endian: true,
                max_align: 4,
            }),
            other => Err(CdrError::Encapsulation(other)),
        }
    }

    /// Splits an encapsulated message (4-byte header, then the body), as MCAP stores it.
    pub fn split_encapsulated(bytes: &[u8]) -> Result<(Encoding, &[u8]), CdrError> {
        if bytes.len() < 4 {
            return Err(CdrError::Truncated {
                field: "encapsulation header",
                len: bytes.len(),
                need: 4 - bytes.len(),
            });
        }
        Ok((
            Encoding::from_identifier([bytes[0], bytes[1]])?,
            &bytes[4..],
        ))
    }
}

/// A cursor over one message body (after the encapsulation header, where alignment counts from).
#[derive(Debug)]
pub struct CdrReader<'a> {
    buf: &'a [u8],
    pos: usize,
    enc: Encoding,
}

macro_rules! primitive {
    ($name:ident, $t:ty) => {
        pub fn $name(&mut self, field: &'static str) -> Result<$t, CdrError> {
            const N: usize = std::mem::size_of::<$t>();
            self.align(N.min(self.enc.max_align), field)?;
            let b = self.take(N, field)?;
            let mut a = [0u8; N];
            a.copy_from_slice(b);
            Ok(if self.enc.little_endian {
                <$t>::from_le_bytes(a)
            } else {
                <$t>::from_be_bytes(a)
            })
        }
    };
}

impl<'a> CdrReader<'a> {
    pub fn new(body: &'a [u8], enc: Encoding) -> CdrReader<'a> {
        CdrReader {
            buf: body,
            pos: 0,
            enc,
        }
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn align(&mut self, n: usize, field: &'static str) -> Result<(), CdrError> {
        let pad = (n - self.pos % n) % n;
        self.take(pad, field).map(|_| ())
    }

    fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], CdrError> {
        if n > self.remaining() {
            return Err(CdrError::Truncated {
                field,
                len: self.buf.len(),
                need: n - self.remaining(),
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    primitive!(u8, u8);
    primitive!(u32, u32);
    primitive!(i32, i32);
    primitive!(u64, u64);
    primitive!(i64, i64);
    primitive!(f32, f32);
    primitive!(f64, f64);

    /// A CDR boolean: one byte, 0 or 1.
    pub fn bool(&mut self, field: &'static str) -> Result<bool, CdrError> {
        match self.u8(field)? {
            0 => Ok(false),
            1 => Ok(true),
            b => Err(CdrError::Invalid {
                field,
                message: format!("a boolean must be 0 or 1, found {b}"),
            }),
        }
    }

    /// A CDR string: length with the NUL, bytes, NUL.
    pub fn string(&mut self, field: &'static str) -> Result<&'a str, CdrError> {
        let n = self.u32(field)? as usize;
        let b = self.take(n, field)?;
        match b.split_last() {
            Some((0, text)) => std::str::from_utf8(text).map_err(|_| CdrError::BadString { field }),
            _ => Err(CdrError::BadString { field }),
        }
    }

    /// `N` doubles of a fixed array.
    pub fn f64_array<const N: usize>(&mut self, field: &'static str) -> Result<[f64; N], CdrError> {
        let mut out = [0.0; N];
        for x in &mut out {
            *x = self.f64(field)?;
        }
        Ok(out)
    }

    /// A `sequence<uint8>` borrowed from the buffer (no copy).
    pub fn bytes(&mut self, field: &'static str) -> Result<&'a [u8], CdrError> {
        let n = self.u32(field)? as usize;
        self.take(n, field)
    }
}

/// A little-endian XCDR1 (`CDR_LE`) writer: the bridge's benchmark publisher and tests, and
/// flight recordings (`relocd_flight::record`).
#[derive(Debug, Default)]
pub struct CdrWriter {
    buf: Vec<u8>,
    /// Where the body starts: alignment counts from there, after any encapsulation header.
    origin: usize,
}

/// The encapsulation header of little-endian XCDR1 (`CDR_LE`), as MCAP's `cdr` messages carry it.
const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

impl CdrWriter {
    /// A writer of a whole serialized message: the `CDR_LE` header, then the body; `capacity`
    /// bytes are reserved for the body.
    pub fn encapsulated(capacity: usize) -> CdrWriter {
        let mut buf = Vec::with_capacity(CDR_LE_HEADER.len() + capacity);
        buf.extend(CDR_LE_HEADER);
        CdrWriter { buf, origin: 4 }
    }
    /// The bytes written (with the header, for an [`CdrWriter::encapsulated`] writer).
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
    fn align(&mut self, n: usize) {
        while !(self.buf.len() - self.origin).is_multiple_of(n) {
            self.buf.push(0);
        }
    }
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend(v.to_le_bytes());
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend(v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.align(8);
        self.buf.extend(v.to_le_bytes());
    }
    pub fn i64(&mut self, v: i64) {
        self.align(8);
        self.buf.extend(v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend(v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend(v.to_le_bytes());
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend(s.as_bytes());
        self.buf.push(0);
    }
    pub fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend(b);
    }
    /// A `uint8[]` of the given length whose bytes `fill` writes in place (no staging copy).
    pub fn bytes_with(&mut self, len: usize, fill: impl FnOnce(&mut [u8])) {
        self.u32(len as u32);
        let start = self.buf.len();
        self.buf.resize(start + len, 0);
        fill(&mut self.buf[start..]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LE1: Encoding = Encoding {
        little_endian: true,
        max_align: 8,
    };

    #[test]
    fn doubles_align_to_eight_in_xcdr1_and_four_in_xcdr2() {
        // u32 7, then a double 1.5.
        let mut v1 = 7u32.to_le_bytes().to_vec();
        v1.extend([0; 4]);
        v1.extend(1.5f64.to_le_bytes());
        let mut r = CdrReader::new(&v1, LE1);
        assert_eq!(r.u32("a").unwrap(), 7);
        assert_eq!(r.f64("b").unwrap(), 1.5);
        let mut v2 = 7u32.to_le_bytes().to_vec();
        v2.extend(1.5f64.to_le_bytes());
        let enc2 = Encoding::from_identifier([0, 7]).unwrap();
        let mut r = CdrReader::new(&v2, enc2);
        assert_eq!(r.u32("a").unwrap(), 7);
        assert_eq!(r.f64("b").unwrap(), 1.5);
        assert_eq!(r.remaining(), 0);
    }

    #[test]
    fn big_endian_and_strings() {
        let mut v = 3u32.to_be_bytes().to_vec();
        v.extend(b"ab\0");
        let mut r = CdrReader::new(&v, Encoding::from_identifier([0, 0]).unwrap());
        assert_eq!(r.string("frame_id").unwrap(), "ab");
    }

    #[test]
    fn a_hostile_length_is_an_error_naming_the_field_not_an_allocation() {
        let v = u32::MAX.to_le_bytes();
        let e = CdrReader::new(&v, LE1).bytes("data").unwrap_err();
        assert!(
            matches!(e, CdrError::Truncated { field: "data", .. }),
            "{e}"
        );
        let e = CdrReader::new(&[2, 0, 0, 0, b'a', b'b'], LE1)
            .string("encoding")
            .unwrap_err();
        assert_eq!(e, CdrError::BadString { field: "encoding" });
        assert!(matches!(
            Encoding::from_identifier([0, 3]),
            Err(CdrError::Encapsulation(3))
        ));
        assert!(Encoding::split_encapsulated(&[0, 1]).is_err());
    }
}
