//! `relocd bridge ros2`: the DDS side of the bridge (RustDDS, which speaks the RTPS wire
//! protocol of ROS 2's default RMWs) feeding [`Bridge`] and publishing its output on relocd's
//! iceoryx2 services.
//!
//! Images are decoded straight into the loaned shared-memory keyframe (left half, then right
//! half), so a pixel is copied once, from the DDS receive buffer into shared memory; a pair
//! that does not become a keyframe gives its loan back. Everything runs on one thread woken by
//! the readers (mio), so the pose path adds only the decode and one iceoryx2 send.

use std::cell::RefCell;
use std::mem::MaybeUninit;
use std::net::{IpAddr, Ipv4Addr};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use rustdds::mio1::{Events, Interest, Poll, Token};
use rustdds::no_key::{Decode, DeserializerAdapter, SimpleDataReader};
use rustdds::policy::{History, Reliability};
use rustdds::{
    DomainParticipant, DomainParticipantBuilder, QosPolicies, QosPolicyBuilder,
    RepresentationIdentifier, TopicKind,
};

use super::bridge::{Bridge, BridgeConfig, BridgeCounters, ImageRefusal, Output, Side};
use relocd_core::ipc::{self, KeyframeHeader, VioSample};
use relocd_core::params::Params;
use relocd_core::ros2_msg::cdr::{CdrError, Encoding};
use relocd_core::ros2_msg::messages::{self, IMAGE_TYPE, ODOMETRY_TYPE, Odometry};

type Service = iceoryx2::service::ipc::Service;
type Slot =
    iceoryx2::sample_mut_uninit::SampleMutUninit<Service, [MaybeUninit<u8>], KeyframeHeader>;

#[derive(Debug, thiserror::Error)]
pub enum DdsError {
    #[error(
        "ros2.interface_address {address}: {message} (with ros2.allow_multicast false, select a unicast-only interface such as 127.0.0.1, or allow multicast)"
    )]
    Multicast { address: String, message: String },
    #[error("DDS {what}: {message}")]
    Dds { what: &'static str, message: String },
    #[error(transparent)]
    Ipc(#[from] ipc::IpcError),
    #[error("waiting for DDS data: {0}")]
    Poll(std::io::Error),
}

fn dds<E: std::fmt::Debug>(what: &'static str) -> impl Fn(E) -> DdsError {
    move |e| DdsError::Dds {
        what,
        message: format!("{e:?}"),
    }
}

/// The IPv4 address DDS is confined to, after checking that it carries no multicast unless
/// `ros2.allow_multicast` is set. RustDDS joins and sends multicast on every selected
/// interface that supports it, so keeping multicast off means selecting one that does not.
pub fn checked_interface(p: &Params) -> Result<Option<Ipv4Addr>, DdsError> {
    let r = &p.ros2;
    let addr = r.interface_address.trim();
    let bad = |message: String| DdsError::Multicast {
        address: addr.to_string(),
        message,
    };
    if addr.is_empty() {
        return if r.allow_multicast {
            Ok(None)
        } else {
            Err(bad(
                "empty selects every interface, and most carry multicast".into(),
            ))
        };
    }
    let ip: Ipv4Addr = addr
        .parse()
        .map_err(|_| bad("RustDDS's transport is IPv4 only: expected an IPv4 address".into()))?;
    let iface = netdev::get_interfaces()
        .into_iter()
        .find(|i| i.ipv4.iter().any(|n| n.addr() == ip))
        .ok_or_else(|| bad("no local interface has this address".into()))?;
    if !r.allow_multicast && iface.is_multicast() {
        return Err(bad(format!(
            "interface {} supports multicast, which DDS would then use",
            iface.name
        )));
    }
    Ok(Some(ip))
}

/// The bridge's DDS participant, unicast-confined as [`checked_interface`] says.
pub fn participant(p: &Params) -> Result<DomainParticipant, DdsError> {
    let domain = u16::try_from(p.ros2.domain_id).map_err(dds("domain id"))?;
    let mut b = DomainParticipantBuilder::new(domain);
    if let Some(ip) = checked_interface(p)? {
        b = b.with_only_networks([IpAddr::V4(ip)]);
    }
    b.build().map_err(dds("participant creation"))
}

const ENCODINGS: &[RepresentationIdentifier] = &[
    RepresentationIdentifier::CDR_LE,
    RepresentationIdentifier::CDR_BE,
    RepresentationIdentifier::XCDR2_LE,
    RepresentationIdentifier::XCDR2_BE,
];

fn encoding(id: RepresentationIdentifier) -> Result<Encoding, CdrError> {
    Encoding::from_identifier(id.to_bytes())
}

/// Odometry decoding: failures come back as values, to be counted.
#[derive(Debug)]
struct OdometryAdapter;

type OdometryResult = Result<Odometry, CdrError>;

impl DeserializerAdapter<OdometryResult> for OdometryAdapter {
    type Error = CdrError;
    type Decoded = OdometryResult;
    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        ENCODINGS
    }
    fn transform_decoded(decoded: OdometryResult) -> OdometryResult {
        decoded
    }
}

#[derive(Debug, Clone, Copy)]
struct OdometryDecoder;

impl<'de> Decode<'de, OdometryResult> for OdometryDecoder {
    type Error = CdrError;
    fn decode_bytes(
        self,
        bytes: &'de [u8],
        id: RepresentationIdentifier,
    ) -> Result<OdometryResult, CdrError> {
        Ok(encoding(id).and_then(|e| messages::decode_odometry(bytes, e)))
    }
}

/// What decoding one image did.
#[derive(Debug)]
enum ImageOutcome {
    /// Written into its pair's slot.
    Written {
        stamp_ns: u64,
    },
    Refused(ImageRefusal),
    Bad(String),
}

#[derive(Debug)]
struct ImageAdapter;

impl DeserializerAdapter<ImageOutcome> for ImageAdapter {
    type Error = CdrError;
    type Decoded = ImageOutcome;
    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        ENCODINGS
    }
    fn transform_decoded(decoded: ImageOutcome) -> ImageOutcome {
        decoded
    }
}

/// The bridge and its keyframe publisher, shared by the image decoders (one thread).
struct State {
    bridge: Bridge<Slot>,
    keyframes: Option<iceoryx2::port::publisher::Publisher<Service, [u8], KeyframeHeader>>,
    node: Node<Service>,
    keyframe_service: String,
    max_pixels: u64,
    loaned_max: usize,
}

impl State {
    /// Opens the keyframe publisher on the first image, sized by it (later sizes grow it).
    fn keyframe_publisher(&mut self, pixels: usize) -> Result<(), String> {
        if self.keyframes.is_none() {
            let p = ipc::keyframe_service(&self.node, &self.keyframe_service)
                .map_err(|e| e.to_string())?
                .publisher_builder()
                .initial_max_slice_len(2 * pixels)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .max_loaned_samples(self.loaned_max)
                .create()
                .map_err(|e| format!("keyframe publisher on {:?}: {e:?}", self.keyframe_service))?;
            self.keyframes = Some(p);
        }
        Ok(())
    }
}

#[derive(Clone, Copy)]
struct ImageDecoder<'a> {
    side: Side,
    state: &'a RefCell<State>,
}

impl<'de> Decode<'de, ImageOutcome> for ImageDecoder<'_> {
    type Error = CdrError;
    fn decode_bytes(
        self,
        bytes: &'de [u8],
        id: RepresentationIdentifier,
    ) -> Result<ImageOutcome, CdrError> {
        let mut st = self.state.borrow_mut();
        let image = match encoding(id).and_then(|e| messages::decode_image(bytes, e, st.max_pixels))
        {
            Ok(i) => i,
            Err(e) => return Ok(ImageOutcome::Bad(e.to_string())),
        };
        let pixels = image.width as usize * image.height as usize;
        let st = &mut *st;
        if let Err(e) = st.keyframe_publisher(pixels) {
            return Ok(ImageOutcome::Bad(e));
        }
        let Some(publisher) = st.keyframes.as_ref() else {
            return Ok(ImageOutcome::Bad("no keyframe publisher".into()));
        };
        let slot = st
            .bridge
            .slot_for(self.side, image.stamp_ns, image.width, image.height, || {
                publisher
                    .loan_slice_uninit(2 * pixels)
                    .map_err(|e| format!("{e:?}"))
            });
        Ok(match slot {
            Err(e) => ImageOutcome::Bad(format!("shared-memory loan: {e}")),
            Ok(Err(refusal)) => ImageOutcome::Refused(refusal),
            Ok(Ok(sample)) => {
                let half = match self.side {
                    Side::Left => 0..pixels,
                    Side::Right => pixels..2 * pixels,
                };
                image.write_mono8(&mut sample.payload_mut()[half]);
                ImageOutcome::Written {
                    stamp_ns: image.stamp_ns,
                }
            }
        })
    }
}

fn qos(p: &Params, depth: i32) -> QosPolicies {
    let reliability = if p.ros2.reliable {
        Reliability::Reliable {
            max_blocking_time: rustdds::Duration::from_millis(100),
        }
    } else {
        Reliability::BestEffort
    };
    QosPolicyBuilder::new()
        .reliability(reliability)
        .history(History::KeepLast { depth })
        .build()
}

const ODOMETRY: Token = Token(0);
const LEFT: Token = Token(1);
const RIGHT: Token = Token(2);
const PROGRESS_LINE_PERIOD: Duration = Duration::from_secs(5);

/// Runs the bridge until `stop` is set; returns its counters.
pub fn run(p: &Params, stop: &Arc<AtomicBool>) -> Result<BridgeCounters, DdsError> {
    // The images come through a participant of their own: its own sockets and receive thread,
    // so that an odometry datagram never waits in one receive loop behind the hundreds of
    // fragments of an image (`relocd bench bridge`: p99 1.0–1.3 ms with one participant,
    // 0.67–0.94 ms with two; docs/ros2.md). It is made before this thread takes the pose
    // path's priority, so that its threads keep the ordinary scheduling; the odometry
    // participant, made after, inherits SCHED_FIFO with this loop.
    let image_dp = participant(p)?;
    relocd_core::util::process::set_pose_priority(p.ipc.pose_priority, "bridge")
        .map_err(ipc::IpcError::from)?;
    let dp = participant(p)?;
    let node = ipc::node()?;
    let vio_service = p.ipc.vio_service.clone();
    let vio = ipc::vio_service(&node, &vio_service)?
        .publisher_builder()
        .create()
        .map_err(ipc::port_err("VIO publisher creation", &vio_service))?;
    let wakers = [
        ipc::Waker::new(&node, &vio_service)?,
        ipc::Waker::new(&node, &p.ipc.keyframe_service)?,
    ];
    let r = &p.ros2;
    let topic = |dp: &DomainParticipant, name: &str, ty: &str| {
        dp.create_topic(
            messages::dds_topic(name),
            ty.to_string(),
            &qos(p, 10),
            TopicKind::NoKey,
        )
        .map_err(dds("topic creation"))
    };
    let subscriber = |dp: &DomainParticipant| {
        dp.create_subscriber(&qos(p, 10))
            .map_err(dds("subscriber creation"))
    };
    let odometry_sub = subscriber(&dp)?;
    let mut odometry: SimpleDataReader<OdometryResult, OdometryAdapter> = odometry_sub
        .create_simple_datareader_no_key(
            &topic(&dp, &r.odometry_topic, ODOMETRY_TYPE)?,
            Some(qos(p, 50)),
        )
        .map_err(dds("odometry reader"))?;
    let image_sub = subscriber(&image_dp)?;
    let image_reader =
        |name: &str| -> Result<SimpleDataReader<ImageOutcome, ImageAdapter>, DdsError> {
            image_sub
                .create_simple_datareader_no_key(
                    &topic(&image_dp, name, IMAGE_TYPE)?,
                    Some(qos(p, 4)),
                )
                .map_err(dds("image reader"))
        };
    let mut left = image_reader(&r.left_image_topic)?;
    let mut right = image_reader(&r.right_image_topic)?;
    let mut poll = Poll::new().map_err(DdsError::Poll)?;
    for (reader, token) in [(&mut left, LEFT), (&mut right, RIGHT)] {
        poll.registry()
            .register(reader, token, Interest::READABLE)
            .map_err(DdsError::Poll)?;
    }
    poll.registry()
        .register(&mut odometry, ODOMETRY, Interest::READABLE)
        .map_err(DdsError::Poll)?;
    let state = RefCell::new(State {
        bridge: Bridge::new(BridgeConfig::from_params(&p.ros2)),
        keyframes: None,
        node,
        keyframe_service: p.ipc.keyframe_service.clone(),
        max_pixels: u64::from(r.max_image_pixels),
        loaned_max: 2 * r.pending_pairs as usize + 2,
    });
    tracing::info!(
        odometry = %messages::dds_topic(&r.odometry_topic),
        left = %messages::dds_topic(&r.left_image_topic),
        right = %messages::dds_topic(&r.right_image_topic),
        domain = r.domain_id,
        interface = %r.interface_address,
        multicast = r.allow_multicast,
        vio_service = %vio_service,
        keyframe_service = %p.ipc.keyframe_service,
        "bridging ROS 2 to relocd"
    );
    let mut latency = PoseLatency::default();
    let mut events = Events::with_capacity(16);
    let mut last_line = Instant::now();
    let mut published = 0u64;
    while !stop.load(Ordering::Relaxed) {
        if let Err(e) = poll.poll(&mut events, Some(Duration::from_millis(100)))
            && e.kind() != std::io::ErrorKind::Interrupted
        {
            return Err(DdsError::Poll(e));
        }
        // The readers' wake-ups are edge-triggered: clear them before taking, so that data
        // arriving during the takes wakes the next poll.
        odometry.drain_read_notifications();
        left.drain_read_notifications();
        right.drain_read_notifications();
        loop {
            let mut busy = false;
            while let Ok(Some(o)) = odometry.try_take_one_with(OdometryDecoder) {
                busy = true;
                let received = o.receive_instant;
                let out = {
                    let mut st = state.borrow_mut();
                    match o.into_value() {
                        Ok(o) => st.bridge.on_odometry(&o),
                        Err(e) => {
                            st.bridge.odometry_bad();
                            tracing::warn!(topic = %r.odometry_topic, "odometry dropped: {e}");
                            Vec::new()
                        }
                    }
                };
                published += send(&vio, &wakers, out, &vio_service);
                latency.record(&received);
            }
            // One image per camera, then the odometry again: a pose never waits behind more
            // than two image copies.
            for (reader, side, name) in [
                (&left, Side::Left, &r.left_image_topic),
                (&right, Side::Right, &r.right_image_topic),
            ] {
                if let Ok(Some(s)) = reader.try_take_one_with(ImageDecoder {
                    side,
                    state: &state,
                }) {
                    busy = true;
                    let out = {
                        let mut st = state.borrow_mut();
                        match s.into_value() {
                            ImageOutcome::Written { stamp_ns } => {
                                st.bridge.image_written(side, stamp_ns)
                            }
                            ImageOutcome::Refused(why) => {
                                tracing::debug!(topic = %name, ?why, "image refused");
                                Vec::new()
                            }
                            ImageOutcome::Bad(e) => {
                                st.bridge.image_bad();
                                tracing::warn!(topic = %name, "image dropped: {e}");
                                Vec::new()
                            }
                        }
                    };
                    published += send(&vio, &wakers, out, &vio_service);
                }
            }
            if !busy {
                break;
            }
        }
        if last_line.elapsed() >= PROGRESS_LINE_PERIOD {
            last_line = Instant::now();
            let c = &state.borrow().bridge.counters;
            tracing::info!(
                odometry = c.odometry_received,
                samples = c.vio_samples_published,
                images = c.images_received,
                keyframes = c.keyframes_published,
                sessions = c.sessions,
                "bridge progress"
            );
        }
    }
    let mut counters = state.borrow().bridge.counters.clone();
    latency.fill(&mut counters);
    tracing::info!(published, "bridge stopped");
    Ok(counters)
}

/// Time from an odometry message's arrival in the DDS reader to its VIO sample's iceoryx2
/// send: the bridge's own share of the pose path. The latest [`PoseLatency::KEPT`] are kept.
#[derive(Default)]
struct PoseLatency {
    ms: Vec<f64>,
    next: usize,
}

impl PoseLatency {
    const KEPT: usize = 100_000;

    fn record(&mut self, received: &rustdds::Timestamp) {
        let ms = rustdds::Timestamp::now()
            .duration_since(*received)
            .to_nanoseconds() as f64
            * 1e-6;
        if self.ms.len() < Self::KEPT {
            self.ms.push(ms);
        } else {
            self.ms[self.next] = ms;
        }
        self.next = (self.next + 1) % Self::KEPT;
    }

    fn fill(&self, c: &mut BridgeCounters) {
        let mut v = self.ms.clone();
        v.sort_by(f64::total_cmp);
        c.pose_latency_ms_p50 = relocd_core::util::stats::percentile(&v, 0.5);
        c.pose_latency_ms_p99 = relocd_core::util::stats::percentile(&v, 0.99);
        c.pose_latency_ms_max = v.last().copied().unwrap_or(f64::NAN);
    }
}

/// Publishes the bridge's output and wakes the daemon (`wakers`: VIO, keyframes); returns how
/// many messages went out.
fn send(
    vio: &iceoryx2::port::publisher::Publisher<Service, VioSample, ()>,
    wakers: &[ipc::Waker; 2],
    out: Vec<Output<Slot>>,
    vio_service: &str,
) -> u64 {
    let mut n = 0;
    let mut sent_on = [false; 2];
    for o in out {
        let (service, sent) = match o {
            Output::Vio(s) => (
                0,
                vio.loan_uninit()
                    .map_err(|e| format!("{e:?}"))
                    .and_then(|l| l.write_payload(s).send().map_err(|e| format!("{e:?}"))),
            ),
            Output::Keyframe(header, mut slot) => {
                *slot.user_header_mut() = header;
                // SAFETY: both halves of the payload were written by `Image::write_mono8`
                // (one `width * height` image each, checked against the pair's size), which is
                // every byte of the loan.
                let sample = unsafe { slot.assume_init() };
                (1, sample.send().map_err(|e| format!("{e:?}")))
            }
        };
        match sent {
            Ok(_) => {
                n += 1;
                sent_on[service] = true;
            }
            Err(e) => {
                tracing::warn!(service = %vio_service, "iceoryx2 send failed: {e}");
            }
        }
    }
    for (waker, sent) in wakers.iter().zip(sent_on) {
        if sent {
            waker.wake();
        }
    }
    n
}
