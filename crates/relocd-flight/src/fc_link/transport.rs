//! The link's transports: UDP (each datagram parsed on its own; `udpout` binds to the
//! interface that reaches its destination and hears only that peer), TCP and serial, each
//! feeding whole frames from relocd's own framing ([`relocd_core::fc_protocol::wire`]) to the
//! link's policy.

use std::net::{IpAddr, SocketAddr};

use relocd_core::fc_protocol::wire::{RawFrame, StreamDeframer, frames_of_datagram};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;

/// Frames received and not yet handled by the link, at most: a burst waits here rather than
/// overflowing the socket (each frame is at most [`MAX_FRAME`] bytes).
const INBOUND_FRAMES: usize = 4096;
/// Receive buffer asked of the kernel for a UDP link, bytes.
const UDP_RECEIVE_BUFFER: usize = 2 << 20;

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
}
