//! What the ROS 2 bridge decides, apart from the transport that feeds it (`dds`, or an MCAP
//! bag): odometry turned into relocd's VIO samples with sessions, stereo images paired by
//! stamp, poses interpolated at the image stamps, and keyframes chosen by time, distance and
//! angle.
//!
//! Frames: the odometry's world is taken as ENU (REP-103) and its child frame is moved to
//! relocd's FLU body by the `ros2.body_*` extrinsic. ROS odometry carries no feature count,
//! so the bridge reports `ros2.tracked_features` while the VIO tracks and 0 when it decides the
//! VIO lost track (an odometry gap, or a position variance above the limit); the first
//! odometry after a gap or a jump starts a new session, which relocd treats as a re-initialised
//! VIO (a new world).

use std::collections::VecDeque;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use relocd_core::ipc::{KeyframeHeader, PIXEL_FORMAT_MONO8, VioSample};
use relocd_core::params::Ros2Params;
use relocd_core::ros2_msg::messages::Odometry;

/// The bridge's settings, from the `ros2` parameter section.
#[derive(Debug, Clone)]
pub struct BridgeConfig {
    /// relocd's FLU body in the odometry's child frame.
    pub child_from_body: Isometry3<f64>,
    pub tracked_features: u32,
    pub max_gap_ns: u64,
    pub jump_m: f64,
    pub lost_variance_m2: f64,
    pub keyframe_interval_ns: u64,
    pub keyframe_min_interval_ns: u64,
    pub keyframe_distance_m: f64,
    pub keyframe_angle_rad: f64,
    pub stereo_tolerance_ns: u64,
    pub history_ns: u64,
    /// Stereo pairs waiting for their second image or for odometry past their stamp.
    pub pending_pairs: usize,
}

fn secs_ns(s: f64) -> u64 {
    (s * 1e9).round() as u64
}

impl BridgeConfig {
    pub fn from_params(p: &Ros2Params) -> BridgeConfig {
        let body_from_child = Isometry3::from_parts(
            Translation3::new(p.body_x_m, p.body_y_m, p.body_z_m),
            UnitQuaternion::from_euler_angles(
                p.body_roll_deg.to_radians(),
                p.body_pitch_deg.to_radians(),
                p.body_yaw_deg.to_radians(),
            ),
        );
        BridgeConfig {
            child_from_body: body_from_child.inverse(),
            tracked_features: p.tracked_features,
            max_gap_ns: secs_ns(p.odometry_max_gap_s),
            jump_m: p.reinit_jump_m,
            lost_variance_m2: p.lost_position_variance_m2,
            keyframe_interval_ns: secs_ns(p.keyframe_interval_s),
            keyframe_min_interval_ns: secs_ns(p.keyframe_min_interval_s),
            keyframe_distance_m: p.keyframe_distance_m,
            keyframe_angle_rad: p.keyframe_angle_deg.to_radians(),
            stereo_tolerance_ns: secs_ns(p.stereo_tolerance_s),
            history_ns: secs_ns(p.odometry_history_s),
            pending_pairs: p.pending_pairs as usize,
        }
    }
}

/// What was received, forwarded, dropped and why; printed as JSON on exit.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct BridgeCounters {
    pub odometry_received: u64,
    pub vio_samples_published: u64,
    pub odometry_bad: u64,
    pub odometry_out_of_order: u64,
    /// New sessions started by the bridge (the first one included).
    pub sessions: u64,
    pub reinit_by_gap: u64,
    pub reinit_by_jump: u64,
    /// Samples sent with 0 tracked features: the VIO lost track.
    pub lost_samples: u64,
    pub images_received: u64,
    pub images_bad: u64,
    pub images_size_mismatch: u64,
    pub images_duplicate: u64,
    /// Pairs evicted before their second image came.
    pub images_unpaired: u64,
    /// Pairs with no odometry around their stamp (before the history, across a session change,
    /// or during a gap).
    pub pairs_without_pose: u64,
    pub pairs_not_keyframes: u64,
    pub keyframes_published: u64,
    /// The transport's figures of the bridge's own time on the pose path (DDS: from the
    /// reader's receipt of an odometry message to its sample's iceoryx2 send), ms.
    pub pose_latency_ms_p50: f64,
    pub pose_latency_ms_p99: f64,
    pub pose_latency_ms_max: f64,
}

/// Left or right camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Left,
    Right,
}

/// A stereo pair being assembled; `S` holds the pixels (shared memory in the daemon path).
#[derive(Debug)]
struct Pair<S> {
    stamp_ns: u64,
    width: u32,
    height: u32,
    have: [bool; 2],
    slot: S,
}

/// What the bridge asks its transport to send.
#[derive(Debug)]
pub enum Output<S> {
    Vio(VioSample),
    Keyframe(KeyframeHeader, S),
}

#[derive(Debug, Clone, Copy)]
struct Posed {
    t_ns: u64,
    session: u32,
    world_from_body: Isometry3<f64>,
    velocity_world_mps: Vector3<f64>,
    lost: bool,
}

/// Why an image was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageRefusal {
    SizeMismatch,
    Duplicate,
}

/// The bridge's state: odometry history, sessions, pairs and the keyframe selector.
#[derive(Debug)]
pub struct Bridge<S> {
    cfg: BridgeConfig,
    pub counters: BridgeCounters,
    history: VecDeque<Posed>,
    session: u32,
    /// Set when the VIO is judged lost by a gap: its next odometry starts a new session.
    gap_open: bool,
    /// Stamp of the last VIO sample published (samples go out strictly increasing).
    last_published_ns: Option<u64>,
    assembling: VecDeque<Pair<S>>,
    /// Complete pairs waiting for odometry past their stamp.
    waiting: VecDeque<Pair<S>>,
    last_keyframe: Option<Posed>,
}

impl<S> Bridge<S> {
    pub fn new(cfg: BridgeConfig) -> Bridge<S> {
        Bridge {
            cfg,
            counters: BridgeCounters::default(),
            history: VecDeque::new(),
            session: 0,
            gap_open: false,
            last_published_ns: None,
            assembling: VecDeque::new(),
            waiting: VecDeque::new(),
            last_keyframe: None,
        }
    }

    /// Takes one odometry message; returns what to publish.
    pub fn on_odometry(&mut self, o: &Odometry) -> Vec<Output<S>> {
        self.counters.odometry_received += 1;
        let mut out = Vec::new();
        let last = self.history.back().copied();
        if let Some(l) = last
            && o.stamp_ns <= l.t_ns
        {
            self.counters.odometry_out_of_order += 1;
            return out;
        }
        if self.last_published_ns.is_some_and(|t| o.stamp_ns <= t) {
            // Older than a lost sample already sent: the gap was real, and this came too late.
            self.counters.odometry_out_of_order += 1;
            return out;
        }
        let world_from_body = o.world_from_child * self.cfg.child_from_body;
        // The body origin moves with the child frame's velocity plus the lever arm's rotation.
        let lever_child = self.cfg.child_from_body.translation.vector;
        let v_child = o.linear_child_mps + o.angular_child_radps.cross(&lever_child);
        let velocity_world_mps = o.world_from_child.rotation * v_child;
        let mut new_session = last.is_none() || self.gap_open;
        if let Some(l) = last {
            let dt_s = (o.stamp_ns - l.t_ns) as f64 * 1e-9;
            if o.stamp_ns - l.t_ns > self.cfg.max_gap_ns {
                self.counters.reinit_by_gap += u64::from(!self.gap_open);
                new_session = true;
            } else if !self.gap_open {
                let predicted = l.world_from_body.translation.vector + l.velocity_world_mps * dt_s;
                if (world_from_body.translation.vector - predicted).norm() > self.cfg.jump_m {
                    self.counters.reinit_by_jump += 1;
                    new_session = true;
                }
            }
        }
        if new_session {
            self.session += 1;
            self.counters.sessions += 1;
            self.gap_open = false;
            // Pairs waiting on the old session's odometry can no longer be placed.
            self.counters.pairs_without_pose += self.waiting.len() as u64;
            self.waiting.clear();
            self.history.clear();
            self.last_keyframe = None;
        }
        let lost = o.pose_variance[..3]
            .iter()
            .any(|v| !v.is_finite() || *v > self.cfg.lost_variance_m2);
        let posed = Posed {
            t_ns: o.stamp_ns,
            session: self.session,
            world_from_body,
            velocity_world_mps,
            lost,
        };
        self.history.push_back(posed);
        while self
            .history
            .front()
            .is_some_and(|f| o.stamp_ns - f.t_ns > self.cfg.history_ns)
        {
            self.history.pop_front();
        }
        let cov = o.pose_variance;
        let mut sample = self.sample(&posed);
        sample.pose_covariance_diag = cov.map(|c| c as f32);
        out.push(self.publish_vio(sample));
        self.place_waiting(&mut out);
        out
    }

    fn sample(&self, p: &Posed) -> VioSample {
        let t = p.world_from_body.translation.vector;
        let q = p.world_from_body.rotation.coords;
        VioSample {
            timestamp_ns: p.t_ns,
            session_id: p.session,
            tracked_features: if p.lost { 0 } else { self.cfg.tracked_features },
            position_world_m: [t.x, t.y, t.z],
            orientation_world_body_xyzw: [q.x, q.y, q.z, q.w],
            velocity_world_mps: [
                p.velocity_world_mps.x,
                p.velocity_world_mps.y,
                p.velocity_world_mps.z,
            ],
            pose_covariance_diag: [f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0],
        }
    }

    fn publish_vio(&mut self, s: VioSample) -> Output<S> {
        self.counters.vio_samples_published += 1;
        if s.tracked_features == 0 {
            self.counters.lost_samples += 1;
        }
        self.last_published_ns = Some(s.timestamp_ns);
        Output::Vio(s)
    }

    /// The slot that takes `side`'s image stamped `stamp_ns` (`width`×`height` px): the pair
    /// it completes, or a new one from `make`. An evicted pair is counted and dropped.
    pub fn slot_for<E>(
        &mut self,
        side: Side,
        stamp_ns: u64,
        width: u32,
        height: u32,
        make: impl FnOnce() -> Result<S, E>,
    ) -> Result<Result<&mut S, ImageRefusal>, E> {
        self.counters.images_received += 1;
        let i = side as usize;
        let tol = self.cfg.stereo_tolerance_ns;
        if let Some(k) = self
            .assembling
            .iter()
            .position(|p| p.stamp_ns.abs_diff(stamp_ns) <= tol)
        {
            let p = &self.assembling[k];
            if p.have[i] {
                self.counters.images_duplicate += 1;
                return Ok(Err(ImageRefusal::Duplicate));
            }
            if (p.width, p.height) != (width, height) {
                self.counters.images_size_mismatch += 1;
                return Ok(Err(ImageRefusal::SizeMismatch));
            }
            return Ok(Ok(&mut self.assembling[k].slot));
        }
        let slot = make()?;
        if self.assembling.len() >= self.cfg.pending_pairs {
            self.assembling.pop_front();
            self.counters.images_unpaired += 1;
        }
        self.assembling.push_back(Pair {
            stamp_ns,
            width,
            height,
            have: [false; 2],
            slot,
        });
        let n = self.assembling.len() - 1;
        Ok(Ok(&mut self.assembling[n].slot))
    }

    /// Marks `side` of the pair at `stamp_ns` as written; a complete pair goes on to be placed.
    pub fn image_written(&mut self, side: Side, stamp_ns: u64) -> Vec<Output<S>> {
        let mut out = Vec::new();
        let tol = self.cfg.stereo_tolerance_ns;
        let Some(k) = self
            .assembling
            .iter()
            .position(|p| p.stamp_ns.abs_diff(stamp_ns) <= tol)
        else {
            return out;
        };
        self.assembling[k].have[side as usize] = true;
        if self.assembling[k].have == [true, true]
            && let Some(pair) = self.assembling.remove(k)
        {
            // Older pairs still missing an image will not be completed after a newer one.
            while self
                .assembling
                .front()
                .is_some_and(|p| p.stamp_ns < pair.stamp_ns)
            {
                self.assembling.pop_front();
                self.counters.images_unpaired += 1;
            }
            if self.waiting.len() >= self.cfg.pending_pairs {
                self.waiting.pop_front();
                self.counters.pairs_without_pose += 1;
            }
            self.waiting.push_back(pair);
            self.place_waiting(&mut out);
        }
        out
    }

    /// Counts an image that could not be decoded.
    pub fn image_bad(&mut self) {
        self.counters.images_received += 1;
        self.counters.images_bad += 1;
    }

    /// Counts an odometry message that could not be decoded.
    pub fn odometry_bad(&mut self) {
        self.counters.odometry_received += 1;
        self.counters.odometry_bad += 1;
    }

    /// Places the waiting pairs that odometry now brackets; a pair far past the newest
    /// odometry marks the VIO lost (one lost sample at its stamp).
    fn place_waiting(&mut self, out: &mut Vec<Output<S>>) {
        while let Some(front) = self.waiting.front() {
            let t = front.stamp_ns;
            let newest = self.history.back().copied();
            match newest {
                Some(n) if n.t_ns >= t => {}
                Some(n) if t - n.t_ns > self.cfg.max_gap_ns => {
                    self.waiting.pop_front();
                    self.counters.pairs_without_pose += 1;
                    if !self.gap_open && self.last_published_ns.is_none_or(|p| t > p) {
                        self.gap_open = true;
                        self.counters.reinit_by_gap += 1;
                        let lost = Posed {
                            t_ns: t,
                            lost: true,
                            velocity_world_mps: Vector3::zeros(),
                            ..n
                        };
                        let s = self.sample(&lost);
                        out.push(self.publish_vio(s));
                    }
                    continue;
                }
                None => {
                    self.waiting.pop_front();
                    self.counters.pairs_without_pose += 1;
                    continue;
                }
                Some(_) => return,
            }
            let Some(pair) = self.waiting.pop_front() else {
                return;
            };
            match self.pose_at(t) {
                None => self.counters.pairs_without_pose += 1,
                Some(p) if !self.is_keyframe(&p) => self.counters.pairs_not_keyframes += 1,
                Some(p) => {
                    self.last_keyframe = Some(p);
                    self.counters.keyframes_published += 1;
                    let tr = p.world_from_body.translation.vector;
                    let q = p.world_from_body.rotation.coords;
                    let header = KeyframeHeader {
                        timestamp_ns: t,
                        session_id: p.session,
                        width: pair.width,
                        height: pair.height,
                        stride_bytes: pair.width,
                        pixel_format: PIXEL_FORMAT_MONO8,
                        tracked_features: if p.lost { 0 } else { self.cfg.tracked_features },
                        position_world_m: [tr.x, tr.y, tr.z],
                        orientation_world_body_xyzw: [q.x, q.y, q.z, q.w],
                    };
                    out.push(Output::Keyframe(header, pair.slot));
                }
            }
        }
    }

    /// The body pose at `t_ns`, interpolated between the odometry samples around it.
    fn pose_at(&self, t_ns: u64) -> Option<Posed> {
        let k = self.history.iter().position(|p| p.t_ns >= t_ns)?;
        let b = self.history[k];
        if b.t_ns == t_ns {
            return Some(b);
        }
        let a = *self.history.get(k.checked_sub(1)?)?;
        let f = (t_ns - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
        let tr = a
            .world_from_body
            .translation
            .vector
            .lerp(&b.world_from_body.translation.vector, f);
        let rot = a
            .world_from_body
            .rotation
            .try_slerp(&b.world_from_body.rotation, f, 1e-9)
            .unwrap_or(b.world_from_body.rotation);
        Some(Posed {
            t_ns,
            world_from_body: Isometry3::from_parts(Translation3::from(tr), rot),
            velocity_world_mps: a.velocity_world_mps.lerp(&b.velocity_world_mps, f),
            lost: a.lost || b.lost,
            ..a
        })
    }

    fn is_keyframe(&self, p: &Posed) -> bool {
        let Some(k) = &self.last_keyframe else {
            return true;
        };
        let dt = p.t_ns.saturating_sub(k.t_ns);
        if dt < self.cfg.keyframe_min_interval_ns {
            return false;
        }
        let moved =
            (p.world_from_body.translation.vector - k.world_from_body.translation.vector).norm();
        let turned = p
            .world_from_body
            .rotation
            .angle_to(&k.world_from_body.rotation);
        dt >= self.cfg.keyframe_interval_ns
            || moved >= self.cfg.keyframe_distance_m
            || turned >= self.cfg.keyframe_angle_rad
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use relocd_core::params::Params;

    fn cfg() -> BridgeConfig {
        BridgeConfig::from_params(&Params::default().ros2)
    }

    fn odo(t_ns: u64, x: f64, vx: f64) -> Odometry {
        Odometry {
            stamp_ns: t_ns,
            world_from_child: Isometry3::translation(x, 0.0, 0.0),
            pose_variance: [1e-4; 6],
            linear_child_mps: Vector3::new(vx, 0.0, 0.0),
            angular_child_radps: Vector3::zeros(),
        }
    }

    const MS: u64 = 1_000_000;

    fn image(b: &mut Bridge<Vec<u8>>, side: Side, t: u64, w: u32) -> Vec<Output<Vec<u8>>> {
        match b.slot_for(side, t, w, 1, || Ok::<_, ()>(vec![0u8; 2 * w as usize])) {
            Ok(Ok(slot)) => slot[side as usize] = 7,
            _ => return Vec::new(),
        }
        b.image_written(side, t)
    }

    fn keyframes(out: &[Output<Vec<u8>>]) -> Vec<KeyframeHeader> {
        out.iter()
            .filter_map(|o| match o {
                Output::Keyframe(h, _) => Some(*h),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn pairs_wait_for_odometry_and_get_interpolated_poses() {
        let mut b = Bridge::new(cfg());
        b.on_odometry(&odo(1000 * MS, 0.0, 1.0));
        assert!(image(&mut b, Side::Left, 1050 * MS, 4).is_empty());
        // The right image completes the pair, but no odometry is past its stamp yet.
        assert!(image(&mut b, Side::Right, 1050 * MS, 4).is_empty());
        let out = b.on_odometry(&odo(1100 * MS, 0.1, 1.0));
        let k = keyframes(&out);
        assert_eq!(k.len(), 1);
        assert!((k[0].position_world_m[0] - 0.05).abs() < 1e-9);
        assert_eq!((k[0].session_id, k[0].timestamp_ns), (1, 1050 * MS));
        // A pair 10 ms later is not a keyframe (too soon, too close).
        image(&mut b, Side::Left, 1060 * MS, 4);
        image(&mut b, Side::Right, 1060 * MS, 4);
        assert_eq!(b.counters.pairs_not_keyframes, 1);
        // Sizes that differ between left and right are refused.
        image(&mut b, Side::Left, 1070 * MS, 4);
        image(&mut b, Side::Right, 1070 * MS, 5);
        assert_eq!(b.counters.images_size_mismatch, 1);
    }

    #[test]
    fn a_gap_then_a_jump_each_start_a_session_and_stale_odometry_is_dropped() {
        let mut b = Bridge::<Vec<u8>>::new(cfg());
        b.on_odometry(&odo(1000 * MS, 0.0, 0.0));
        b.on_odometry(&odo(1010 * MS, 0.0, 0.0));
        b.on_odometry(&odo(1005 * MS, 0.0, 0.0));
        assert_eq!(b.counters.odometry_out_of_order, 1);
        // Images keep coming while the odometry has stopped: one lost sample goes out.
        let mut out = image(&mut b, Side::Left, 2000 * MS, 4);
        out.extend(image(&mut b, Side::Right, 2000 * MS, 4));
        let lost: Vec<VioSample> = out
            .into_iter()
            .filter_map(|o| match o {
                Output::Vio(s) => Some(s),
                _ => None,
            })
            .collect();
        assert_eq!(lost.len(), 1);
        assert_eq!((lost[0].tracked_features, lost[0].session_id), (0, 1));
        match &b.on_odometry(&odo(2100 * MS, 5.0, 0.0))[0] {
            Output::Vio(s) => assert_eq!(s.session_id, 2),
            o => panic!("{o:?}"),
        }
        match &b.on_odometry(&odo(2110 * MS, 9.0, 0.0))[0] {
            Output::Vio(s) => assert_eq!(s.session_id, 3),
            o => panic!("{o:?}"),
        }
        assert_eq!(
            (b.counters.reinit_by_gap, b.counters.reinit_by_jump),
            (1, 1)
        );
    }

    #[test]
    fn the_extrinsic_moves_the_child_frame_to_the_flu_body() {
        let mut p = Params::default().ros2;
        // A camera-like child frame (z forward, x right, y down) at the FLU body's origin.
        (p.body_roll_deg, p.body_pitch_deg, p.body_yaw_deg) = (-90.0, 0.0, -90.0);
        let mut b = Bridge::<Vec<u8>>::new(BridgeConfig::from_params(&p));
        let mut o = odo(1000 * MS, 0.0, 0.0);
        // The camera looks along world +x: its z axis is world x.
        o.world_from_child.rotation =
            UnitQuaternion::from_euler_angles(-90f64.to_radians(), 0.0, -90f64.to_radians());
        o.linear_child_mps = Vector3::new(0.0, 0.0, 2.0);
        match &b.on_odometry(&o)[0] {
            Output::Vio(s) => {
                let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    s.orientation_world_body_xyzw[3],
                    s.orientation_world_body_xyzw[0],
                    s.orientation_world_body_xyzw[1],
                    s.orientation_world_body_xyzw[2],
                ));
                assert!(q.angle() < 1e-9, "{q:?}");
                assert!((s.velocity_world_mps[0] - 2.0).abs() < 1e-9);
            }
            o => panic!("{o:?}"),
        }
    }
}
