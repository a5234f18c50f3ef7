//! MAVLink framing and transports, owned by relocd rather than the `mavlink` crate's
//! connections, for what a link that steers a vehicle needs: a frame is taken only whole and
//! with a good CRC, a broken one costs one byte of resynchronisation (never the next frames),
//! each UDP datagram is parsed on its own, `udpout` binds to the interface that reaches its
//! destination and hears only that peer, and the raw frame (version, signature) reaches the
//! link's policy. Messages are encoded and decoded with the crate's generated dialect.

use std::net::{IpAddr, SocketAddr};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavlinkVersion, Message};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;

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
/// Frames received and not yet handled by the link, at most: a burst waits here rather than
/// overflowing the socket (each frame is at most [`MAX_FRAME`] bytes).
const INBOUND_FRAMES: usize = 4096;
/// Receive buffer asked of the kernel for a UDP link, bytes.
const UDP_RECEIVE_BUFFER: usize = 2 << 20;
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

/// A connection string, checked but not resolved: host names are looked up each time the link
/// is opened, so a peer that moves is found again.
#[derive(Clone, Debug, PartialEq)]
pub enum Endpoint {
    UdpOut(String),
    UdpIn(String),
    UdpBroadcast(String),
    TcpOut(String),
    TcpIn(String),
    Serial { device: String, baud: u32 },
}

fn resolve(host_port: &str) -> std::io::Result<SocketAddr> {
    use std::net::ToSocketAddrs;
    host_port.to_socket_addrs()?.next().ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::NotFound,
            format!("{host_port}: no address"),
        )
    })
}

impl Endpoint {
    /// Parses `udpout:HOST:PORT`, `udpin:`, `udpbcast:`, `tcpout:`, `tcpin:` or
    /// `serial:DEVICE:BAUD`; the error says what is wrong and what is expected, so that a typo
    /// fails at start-up instead of being retried for ever.
    pub fn parse(url: &str) -> Result<Endpoint, String> {
        let expected = "expected udpout:HOST:PORT, udpin:HOST:PORT, udpbcast:HOST:PORT, tcpout:HOST:PORT, tcpin:HOST:PORT or serial:DEVICE:BAUD";
        let Some((scheme, rest)) = url.split_once(':') else {
            return Err(format!("{url:?}: no scheme; {expected}"));
        };
        let Some((left, number)) = rest.rsplit_once(':') else {
            return Err(format!("{url:?}: missing ':PORT' or ':BAUD'; {expected}"));
        };
        let bad = || format!("{url:?}: bad host/device or port/baud; {expected}");
        if left.is_empty() {
            return Err(bad());
        }
        let net = |make: fn(String) -> Endpoint| {
            number
                .parse::<u16>()
                .map(|_| make(rest.to_string()))
                .map_err(|_| bad())
        };
        match scheme {
            "udpout" => net(Endpoint::UdpOut),
            "udpin" => net(Endpoint::UdpIn),
            "udpbcast" => net(Endpoint::UdpBroadcast),
            "tcpout" => net(Endpoint::TcpOut),
            "tcpin" => net(Endpoint::TcpIn),
            "serial" => match number.parse::<u32>() {
                Ok(baud) if baud > 0 => Ok(Endpoint::Serial {
                    device: left.to_string(),
                    baud,
                }),
                _ => Err(bad()),
            },
            _ => Err(format!("{url:?}: unknown scheme {scheme:?}; {expected}")),
        }
    }
}

/// The local address a datagram to `dest` leaves from: the interface the routing table picks
/// (loopback for loopback). Connecting a UDP socket sends nothing.
fn source_address_for(dest: SocketAddr) -> std::io::Result<IpAddr> {
    let any: SocketAddr = if dest.is_ipv4() {
        "0.0.0.0:0".parse().map_err(std::io::Error::other)?
    } else {
        "[::]:0".parse().map_err(std::io::Error::other)?
    };
    let probe = std::net::UdpSocket::bind(any)?;
    probe.connect(dest)?;
    Ok(probe.local_addr()?.ip())
}

/// The sending half of an open link.
pub enum Writer {
    /// Connected (`udpout`) or sending to a fixed or learned address (`udpbcast`, `udpin`).
    Udp {
        socket: std::sync::Arc<tokio::net::UdpSocket>,
        connected: bool,
        dest: Option<SocketAddr>,
    },
    Stream(Box<dyn tokio::io::AsyncWrite + Send + Unpin>),
}

impl Writer {
    /// Sends one frame; a `udpin` link that has heard no accepted peer yet sends nothing.
    pub async fn send(&mut self, frame: &[u8]) -> std::io::Result<()> {
        match self {
            Writer::Udp {
                socket,
                connected: true,
                ..
            } => socket.send(frame).await.map(|_| ()),
            Writer::Udp {
                socket,
                dest: Some(d),
                ..
            } => socket.send_to(frame, *d).await.map(|_| ()),
            Writer::Udp { .. } => Ok(()),
            Writer::Stream(w) => w.write_all(frame).await,
        }
    }

    /// For `udpin`: where replies go (the last accepted sender).
    pub fn set_reply_address(&mut self, addr: SocketAddr) {
        if let Writer::Udp {
            connected: false,
            dest,
            ..
        } = self
        {
            *dest = Some(addr);
        }
    }

    /// True for a `udpin` link, whose reply address is learned from accepted frames.
    pub fn learns_reply_address(&self) -> bool {
        matches!(
            self,
            Writer::Udp {
                connected: false,
                ..
            }
        )
    }
}

/// What the receiving task sends the link: frames, or the end of the link.
pub type Inbound = mpsc::Receiver<RawFrame>;

/// Opens `endpoint`; `bind` is the local address of `udpout`/`udpbcast` (None: the interface
/// of the destination, or any for broadcast). Frames arrive on the returned channel from a task
/// that ends (closing it) when the link drops; bytes that begin no frame are counted in
/// `skipped`.
pub async fn open(
    endpoint: &Endpoint,
    bind: Option<IpAddr>,
    skipped: std::sync::Arc<std::sync::atomic::AtomicU64>,
) -> std::io::Result<(Writer, Inbound, tokio::task::JoinHandle<()>)> {
    use std::sync::atomic::Ordering;
    let (tx, rx) = mpsc::channel::<RawFrame>(INBOUND_FRAMES);
    match endpoint {
        Endpoint::UdpOut(host_port)
        | Endpoint::UdpBroadcast(host_port)
        | Endpoint::UdpIn(host_port) => {
            let dest = resolve(host_port)?;
            let (local, connected) = match endpoint {
                Endpoint::UdpIn(_) => (dest, false),
                Endpoint::UdpOut(_) => {
                    let ip = match bind {
                        Some(ip) => ip,
                        None => source_address_for(dest)?,
                    };
                    (SocketAddr::new(ip, 0), true)
                }
                _ => {
                    let ip = bind.unwrap_or(if dest.is_ipv4() {
                        IpAddr::from([0u8; 4])
                    } else {
                        IpAddr::from([0u16; 8])
                    });
                    (SocketAddr::new(ip, 0), false)
                }
            };
            let socket = tokio::net::UdpSocket::bind(local).await?;
            // Room for a burst (400 PARAM_SETs back to back) while the link answers; the
            // kernel caps the request at net.core.rmem_max.
            let sock = socket2::SockRef::from(&socket);
            if let Err(e) = sock.set_recv_buffer_size(UDP_RECEIVE_BUFFER) {
                tracing::warn!(error = %e, "cannot enlarge the MAVLink UDP receive buffer");
            }
            if connected {
                // A connected socket hears only its peer: datagrams from anyone else are
                // dropped by the kernel.
                socket.connect(dest).await?;
            }
            if matches!(endpoint, Endpoint::UdpBroadcast(_)) {
                socket.set_broadcast(true)?;
            }
            tracing::info!(
                local = %socket.local_addr()?,
                receive_buffer_bytes = sock.recv_buffer_size().unwrap_or(0),
                "MAVLink UDP socket bound"
            );
            let socket = std::sync::Arc::new(socket);
            let reader = socket.clone();
            let task = tokio::spawn(async move {
                let mut buf = vec![0u8; 65_536];
                loop {
                    let (n, from) = match reader.recv_from(&mut buf).await {
                        Ok(r) => r,
                        // An ICMP "port unreachable" from a peer not up yet: keep listening.
                        Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => continue,
                        Err(e) => {
                            tracing::warn!(error = %e, "MAVLink UDP receive failed");
                            return;
                        }
                    };
                    let (frames, bad) = frames_of_datagram(&buf[..n], Some(from));
                    skipped.fetch_add(bad as u64, Ordering::Relaxed);
                    for f in frames {
                        if tx.send(f).await.is_err() {
                            return;
                        }
                    }
                }
            });
            let dest = match endpoint {
                Endpoint::UdpIn(_) => None,
                _ => Some(dest),
            };
            Ok((
                Writer::Udp {
                    socket,
                    connected,
                    dest,
                },
                rx,
                task,
            ))
        }
        Endpoint::TcpOut(host_port) => {
            let stream = tokio::net::TcpStream::connect(resolve(host_port)?).await?;
            Ok(tcp_link(stream, rx, tx, skipped))
        }
        Endpoint::TcpIn(host_port) => {
            let listener = tokio::net::TcpListener::bind(resolve(host_port)?).await?;
            let (stream, peer) = listener.accept().await?;
            tracing::info!(%peer, "MAVLink TCP peer connected");
            Ok(tcp_link(stream, rx, tx, skipped))
        }
        Endpoint::Serial { device, baud } => {
            use tokio_serial::SerialPortBuilderExt;
            let port = tokio_serial::new(device, *baud)
                .open_native_async()
                .map_err(std::io::Error::other)?;
            let (r, w) = tokio::io::split(port);
            Ok((
                Writer::Stream(Box::new(w)),
                rx,
                spawn_stream_reader(r, tx, skipped),
            ))
        }
    }
}

/// The two halves of a connected TCP stream (Nagle off: poses are small and late is useless).
fn tcp_link(
    stream: tokio::net::TcpStream,
    rx: Inbound,
    tx: mpsc::Sender<RawFrame>,
    skipped: std::sync::Arc<std::sync::atomic::AtomicU64>,
) -> (Writer, Inbound, tokio::task::JoinHandle<()>) {
    let _ = stream.set_nodelay(true);
    let (r, w) = stream.into_split();
    (
        Writer::Stream(Box::new(w)),
        rx,
        spawn_stream_reader(r, tx, skipped),
    )
}

fn spawn_stream_reader<R: tokio::io::AsyncRead + Send + Unpin + 'static>(
    mut r: R,
    tx: mpsc::Sender<RawFrame>,
    skipped: std::sync::Arc<std::sync::atomic::AtomicU64>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut deframer = StreamDeframer::default();
        let mut buf = [0u8; 4096];
        let mut frames = Vec::new();
        loop {
            let n = match r.read(&mut buf).await {
                Ok(0) => {
                    tracing::warn!("MAVLink peer closed the link");
                    return;
                }
                Ok(n) => n,
                Err(e) => {
                    tracing::warn!(error = %e, "MAVLink link dropped");
                    return;
                }
            };
            let before = deframer.skipped;
            deframer.push(&buf[..n], &mut frames);
            skipped.fetch_add(
                deframer.skipped - before,
                std::sync::atomic::Ordering::Relaxed,
            );
            for f in frames.drain(..) {
                if tx.send(f).await.is_err() {
                    return;
                }
            }
        }
    })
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
    fn connection_strings_parse_without_resolving_and_typos_say_what_is_expected() {
        assert_eq!(
            Endpoint::parse("udpout:fc.local:14540"),
            Ok(Endpoint::UdpOut("fc.local:14540".to_string()))
        );
        assert_eq!(
            Endpoint::parse("serial:/dev/ttyTHS1:921600"),
            Ok(Endpoint::Serial {
                device: "/dev/ttyTHS1".to_string(),
                baud: 921_600
            })
        );
        for (url, says) in [
            ("127.0.0.1", "no scheme"),
            ("udp:127.0.0.1:1", "unknown scheme"),
            ("tcpin:0.0.0.0:70000", "bad host/device or port/baud"),
            ("serial:/dev/ttyUSB0:0", "bad host/device or port/baud"),
            ("udpout:localhost", "missing ':PORT'"),
        ] {
            let e = Endpoint::parse(url).expect_err(url);
            assert!(
                e.contains(says) && e.contains("expected udpout:HOST:PORT"),
                "{url}: {e}"
            );
        }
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
