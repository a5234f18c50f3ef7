//! The daemon's input: VIO samples and stereo keyframes over iceoryx2 shared memory.
//!
//! The message types are `#[repr(C)]` plain data with a fixed byte layout (see
//! `docs/ipc.md` and the layout test), so a C or C++ VIO (VINS-Fusion, OpenVINS) can publish them
//! with iceoryx2's C/C++ bindings under the same type names. Frames follow the VINS/ROS
//! convention: the VIO world frame is ENU-like (z up, gravity along -z, x and y wherever the VIO
//! initialised), the body frame is FLU (x forward, y left, z up). Time is nanoseconds on the VIO's
//! clock.

use iceoryx2::prelude::*;

/// Pixel formats of [`KeyframeHeader::pixel_format`].
pub const PIXEL_FORMAT_MONO8: u32 = 0;

/// One VIO output sample, published at VIO rate (30-200 Hz).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("relocd::VioSample")]
pub struct VioSample {
    /// Sample time, nanoseconds on the VIO clock; strictly increasing within a session.
    pub timestamp_ns: u64,
    /// Changes whenever the VIO re-initialises (a new world frame begins).
    pub session_id: u32,
    /// Features the VIO currently tracks; a collapse signals a kidnap.
    pub tracked_features: u32,
    /// Body position in the VIO world frame (ENU), metres.
    pub position_world_m: [f64; 3],
    /// Body orientation, world←body (FLU body in ENU world), unit Hamilton quaternion x, y, z, w.
    pub orientation_world_body_xyzw: [f64; 4],
    /// Body velocity in the VIO world frame (ENU), metres per second.
    pub velocity_world_mps: [f64; 3],
    /// Diagonal of the pose covariance: x, y, z in m², then roll, pitch, yaw in rad² (world
    /// frame). NaN in the first element means "not provided", as MAVLink's covariance fields.
    pub pose_covariance_diag: [f32; 6],
}

/// The fixed part of a stereo keyframe; the left then the right image follow as the payload
/// slice, each `stride * height` bytes.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("relocd::KeyframeHeader")]
pub struct KeyframeHeader {
    /// Exposure time of the stereo pair, nanoseconds on the VIO clock.
    pub timestamp_ns: u64,
    /// VIO session of the pose below (see [`VioSample::session_id`]).
    pub session_id: u32,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Bytes per image row (>= width for mono8).
    pub stride_bytes: u32,
    /// [`PIXEL_FORMAT_MONO8`] is the only format so far.
    pub pixel_format: u32,
    /// Features the VIO tracked at this instant.
    pub tracked_features: u32,
    /// VIO body position at the exposure, world frame (ENU), metres.
    pub position_world_m: [f64; 3],
    /// VIO body orientation at the exposure, world←body, unit quaternion x, y, z, w.
    pub orientation_world_body_xyzw: [f64; 4],
}

impl KeyframeHeader {
    /// Payload length this header announces: both images; `None` when it does not fit a
    /// `usize` (a header from an untrusted publisher may claim anything).
    pub fn payload_len(&self) -> Option<usize> {
        (self.stride_bytes as usize)
            .checked_mul(self.height as usize)?
            .checked_mul(2)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("invalid iceoryx2 service name {name:?}: {message}")]
    ServiceName { name: String, message: String },
    #[error("iceoryx2 {what} failed for service {service:?}: {source}")]
    Port {
        what: &'static str,
        service: String,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error(transparent)]
    Priority(#[from] crate::util::process::PriorityError),
}

/// Wraps an iceoryx2 error from `what` on `service`, keeping it as the source.
pub fn port_err<'a, E: std::error::Error + Send + Sync + 'static>(
    what: &'static str,
    service: &'a str,
) -> impl Fn(E) -> IpcError + 'a {
    move |e| IpcError::Port {
        what,
        service: service.to_string(),
        source: Box::new(e),
    }
}

/// iceoryx2 logs through `tracing` (the crate's `tracing` feature) at warning level and above,
/// or at `IOX2_LOG_LEVEL` where that is set. Its configuration is looked up once here, quietly:
/// without a config file iceoryx2 warns at every start that it uses its defaults, which is
/// what relocd expects (`docs/ipc.md`, "iceoryx2's configuration"); `IOX2_LOG_LEVEL=info`
/// shows which file it used.
fn quiet_iceoryx2_config() {
    use iceoryx2::prelude::{LogLevel, set_log_level_from_env_or};
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        set_log_level_from_env_or(LogLevel::Error);
        let _ = Config::global_config();
        set_log_level_from_env_or(LogLevel::Warn);
    });
}

/// An iceoryx2 node for this process; dead nodes of earlier crashed publishers or subscribers
/// are cleaned up first so their stale resources do not block re-connection.
pub fn node() -> Result<Node<ipc::Service>, IpcError> {
    quiet_iceoryx2_config();
    let node = NodeBuilder::new()
        .create::<ipc::Service>()
        .map_err(port_err("node creation", "-"))?;
    let report = node.try_cleanup_dead_nodes();
    if report.cleanups > 0 || report.failed_cleanups > 0 {
        tracing::info!(
            cleaned = report.cleanups,
            failed = report.failed_cleanups,
            "iceoryx2: removed resources of dead nodes"
        );
    }
    Ok(node)
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|e| IpcError::ServiceName {
        name: name.to_string(),
        message: format!("{e:?}"),
    })
}

/// The VIO sample service: a short history so a late subscriber starts from recent samples.
pub fn vio_service(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, VioSample, ()>,
    IpcError,
> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<VioSample>()
        .subscriber_max_buffer_size(VIO_BUFFER)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(port_err("open_or_create", name))
}

/// Samples a subscriber buffers: two seconds at the fastest VIO rate we accept (200 Hz), so a
/// busy daemon loses nothing short of a stall.
pub const VIO_BUFFER: usize = 400;

/// The keyframe service: images are a slice payload after a [`KeyframeHeader`].
pub fn keyframe_service(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc::Service,
        [u8],
        KeyframeHeader,
    >,
    IpcError,
> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<KeyframeHeader>()
        .subscriber_max_buffer_size(KEYFRAME_BUFFER)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(port_err("open_or_create", name))
}

/// The event service beside the publish-subscribe service `name` (same name, the event
/// pattern). A publisher that notifies it after each send wakes the daemon's input thread at
/// once; one that does not is still read, by polling (docs/ipc.md).
pub fn wake_service(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, IpcError> {
    node.service_builder(&service_name(name)?)
        .event()
        .open_or_create()
        .map_err(port_err("open_or_create (event)", name))
}

/// Wakes the daemon after a send on the service `name` (see [`wake_service`]).
#[derive(Debug)]
pub struct Waker {
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
}

impl Waker {
    pub fn new(node: &Node<ipc::Service>, name: &str) -> Result<Waker, IpcError> {
        let notifier = wake_service(node, name)?
            .notifier_builder()
            .create()
            .map_err(port_err("notifier creation", name))?;
        Ok(Waker { notifier })
    }

    /// Wakes every listener. A failure only costs the daemon its poll interval, so it is logged
    /// and not returned: the sample itself was sent.
    pub fn wake(&self) {
        if let Err(e) = self.notifier.notify() {
            tracing::debug!(error = ?e, "iceoryx2 wake-up notification failed");
        }
    }
}

/// Keyframes a subscriber buffers before the oldest is overwritten (safe overflow): the image
/// stages drop oldest-first rather than block the VIO publisher.
pub const KEYFRAME_BUFFER: usize = 8;

/// How much input the daemon has fully handled, published on `ipc.progress_service` whenever it
/// changes. A VIO sample is handled once it was dropped, withheld or taken by the MAVLink link;
/// a keyframe once it was dropped, skipped (kidnapped) or went through every image stage and the
/// pose-graph update that followed. The SITL replay's deterministic mode waits on it; a
/// monitoring tool can read it to see whether the daemon keeps up.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("relocd::Progress")]
pub struct Progress {
    /// VIO samples received and handled since the daemon started.
    pub vio_handled: u64,
    /// Keyframes received and handled since the daemon started.
    pub keyframes_handled: u64,
    /// Poses sent to the flight controller since the daemon started.
    pub poses_sent: u64,
}

/// The progress service: only the newest value matters, so a late subscriber gets it at once.
pub fn progress_service(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, Progress, ()>,
    IpcError,
> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<Progress>()
        .subscriber_max_buffer_size(PROGRESS_BUFFER)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(port_err("open_or_create", name))
}

/// Progress values a subscriber buffers; older ones are overwritten, which loses nothing since
/// each value supersedes the previous.
pub const PROGRESS_BUFFER: usize = 4;

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    /// The byte layout is the contract with C/C++ publishers (docs/ipc.md); changing it breaks
    /// them, so it is pinned here field by field.
    #[test]
    fn vio_sample_layout_is_fixed() {
        assert_eq!(offset_of!(VioSample, timestamp_ns), 0);
        assert_eq!(offset_of!(VioSample, session_id), 8);
        assert_eq!(offset_of!(VioSample, tracked_features), 12);
        assert_eq!(offset_of!(VioSample, position_world_m), 16);
        assert_eq!(offset_of!(VioSample, orientation_world_body_xyzw), 40);
        assert_eq!(offset_of!(VioSample, velocity_world_mps), 72);
        assert_eq!(offset_of!(VioSample, pose_covariance_diag), 96);
        assert_eq!(size_of::<VioSample>(), 120);
        assert_eq!(align_of::<VioSample>(), 8);
    }

    #[test]
    fn progress_layout_is_fixed() {
        assert_eq!(offset_of!(Progress, vio_handled), 0);
        assert_eq!(offset_of!(Progress, keyframes_handled), 8);
        assert_eq!(offset_of!(Progress, poses_sent), 16);
        assert_eq!(size_of::<Progress>(), 24);
    }

    #[test]
    fn keyframe_header_layout_is_fixed() {
        assert_eq!(offset_of!(KeyframeHeader, timestamp_ns), 0);
        assert_eq!(offset_of!(KeyframeHeader, session_id), 8);
        assert_eq!(offset_of!(KeyframeHeader, width), 12);
        assert_eq!(offset_of!(KeyframeHeader, height), 16);
        assert_eq!(offset_of!(KeyframeHeader, stride_bytes), 20);
        assert_eq!(offset_of!(KeyframeHeader, pixel_format), 24);
        assert_eq!(offset_of!(KeyframeHeader, tracked_features), 28);
        assert_eq!(offset_of!(KeyframeHeader, position_world_m), 32);
        assert_eq!(offset_of!(KeyframeHeader, orientation_world_body_xyzw), 56);
        assert_eq!(size_of::<KeyframeHeader>(), 88);
        assert_eq!(align_of::<KeyframeHeader>(), 8);
    }

    /// Found by the `ipc_validator` fuzz target: a header whose stride and height multiply past
    /// `usize` overflowed while the drop message was written.
    #[test]
    fn a_header_whose_size_overflows_is_dropped_not_a_crash() {
        let h = KeyframeHeader {
            timestamp_ns: 1,
            session_id: 0,
            width: 1,
            height: u32::MAX,
            stride_bytes: u32::MAX,
            pixel_format: PIXEL_FORMAT_MONO8,
            tracked_features: 0,
            position_world_m: [0.0; 3],
            orientation_world_body_xyzw: [0.0, 0.0, 0.0, 1.0],
        };
        assert_eq!(h.payload_len(), None);
        let mut v = Validator::default();
        assert_eq!(v.keyframe(&h, 0), Err(DropReason::ImageSize));
    }
}

/// Why an input message was dropped at the boundary.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DropReason {
    /// NaN or infinite position, orientation or velocity.
    NonFinite,
    /// Orientation quaternion norm off 1 by more than [`QUATERNION_NORM_TOLERANCE`].
    NonUnitQuaternion,
    /// Timestamp not after the previous sample of the same VIO session.
    TimeBackwards,
    /// Implied speed since the previous sample above `vio.max_speed_mps`.
    AbsurdJump,
    /// Keyframe size, stride, format or payload length inconsistent.
    ImageSize,
}

/// How far a quaternion's norm may be off 1 and still be renormalised rather than dropped.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Largest keyframe image accepted, pixels per side (a 4K sensor fits).
pub const MAX_IMAGE_SIDE: u32 = 4096;

/// Checks input messages at the boundary, remembering per-session time and position.
#[derive(Debug, Default)]
pub struct Validator {
    last: Option<(u32, u64, [f64; 3])>,
    pub dropped: std::collections::BTreeMap<&'static str, u64>,
    last_log: Option<std::time::Instant>,
}

fn finite(xs: &[f64]) -> bool {
    xs.iter().all(|x| x.is_finite())
}

impl Validator {
    fn drop(&mut self, reason: DropReason, detail: String) -> DropReason {
        let key = match reason {
            DropReason::NonFinite => "non_finite",
            DropReason::NonUnitQuaternion => "non_unit_quaternion",
            DropReason::TimeBackwards => "time_backwards",
            DropReason::AbsurdJump => "absurd_jump",
            DropReason::ImageSize => "image_size",
        };
        *self.dropped.entry(key).or_default() += 1;
        // At most one line a second: a broken publisher must not flood the log.
        if self
            .last_log
            .is_none_or(|t| t.elapsed().as_secs_f64() >= 1.0)
        {
            self.last_log = Some(std::time::Instant::now());
            tracing::warn!(reason = key, detail, totals = ?self.dropped, "input dropped");
        }
        reason
    }

    /// Validates a VIO sample; on success returns it with its quaternion renormalised, and
    /// whether its clock restarted: within one session, a time at least `clock_restart_ns`
    /// before the previous sample's is a VIO that re-initialised without a new session id
    /// (the caller starts a new world), while a smaller step back is a sample out of order
    /// and dropped.
    pub fn vio(
        &mut self,
        s: &VioSample,
        max_speed_mps: f64,
        clock_restart_ns: u64,
    ) -> Result<(VioSample, bool), DropReason> {
        let q = s.orientation_world_body_xyzw;
        if !finite(&s.position_world_m) || !finite(&q) || !finite(&s.velocity_world_mps) {
            return Err(self.drop(DropReason::NonFinite, format!("{s:?}")));
        }
        let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(self.drop(
                DropReason::NonUnitQuaternion,
                format!("|q| = {norm} at t = {} ns", s.timestamp_ns),
            ));
        }
        let mut clock_restarted = false;
        if let Some((session, t_ns, p)) = self.last
            && session == s.session_id
        {
            if s.timestamp_ns.saturating_add(clock_restart_ns) <= t_ns {
                clock_restarted = true;
            } else if s.timestamp_ns <= t_ns {
                return Err(self.drop(
                    DropReason::TimeBackwards,
                    format!("t = {} ns after {t_ns} ns", s.timestamp_ns),
                ));
            } else {
                let dt_s = (s.timestamp_ns - t_ns) as f64 * 1e-9;
                let d = (0..3)
                    .map(|i| (s.position_world_m[i] - p[i]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                if d / dt_s > max_speed_mps {
                    return Err(self.drop(
                        DropReason::AbsurdJump,
                        format!("{d:.3} m in {dt_s:.4} s at t = {} ns", s.timestamp_ns),
                    ));
                }
            }
        }
        self.last = Some((s.session_id, s.timestamp_ns, s.position_world_m));
        let mut ok = *s;
        ok.orientation_world_body_xyzw = q.map(|x| x / norm);
        Ok((ok, clock_restarted))
    }

    /// Validates a keyframe header against the payload it came with.
    pub fn keyframe(&mut self, h: &KeyframeHeader, payload_len: usize) -> Result<(), DropReason> {
        let pose_ok = finite(&h.position_world_m) && finite(&h.orientation_world_body_xyzw);
        if !pose_ok {
            return Err(self.drop(DropReason::NonFinite, format!("keyframe {h:?}")));
        }
        let size_ok = h.pixel_format == PIXEL_FORMAT_MONO8
            && (1..=MAX_IMAGE_SIDE).contains(&h.width)
            && (1..=MAX_IMAGE_SIDE).contains(&h.height)
            && h.stride_bytes >= h.width
            && h.payload_len() == Some(payload_len);
        if !size_ok {
            return Err(self.drop(
                DropReason::ImageSize,
                format!(
                    "{}x{} stride {} format {} with {payload_len} payload bytes (expected {:?})",
                    h.width,
                    h.height,
                    h.stride_bytes,
                    h.pixel_format,
                    h.payload_len()
                ),
            ));
        }
        Ok(())
    }

    pub fn total_dropped(&self) -> u64 {
        self.dropped.values().sum()
    }
}
