//! [`FleetLink`]: one Zenoh session in peer mode over TCP, with the endpoints `fleet.listen`
//! and `fleet.connect` name and multicast scouting off. It puts this vehicle's records under
//! `relocd/fleet/v1/ID/...`, answers feature requests and history queries from what it has
//! announced, and takes in accepted peers' keyframes and loops (callbacks on Zenoh's own
//! threads: they decode, check and hand on, never wait).

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use zenoh::Wait;

use super::accept::{Acceptance, Counters};
use super::{FleetCounts, FleetError, RequestBudget, peer_graph_id};
use crate::geometry::{KeyframeFeatures, RectifiedCamera};
use crate::pose_graph::worlds::WorldId;
use relocd_core::fleet::{
    CameraRecord, FeaturesRecord, FleetRecord, KeyframeIdentity, KeyframeRecord, LoopRecord,
    RecordBody, WorldIdentity, keys, max_record_bytes,
};
use relocd_core::params::FleetParams;

/// A peer's keyframe as the stages take it.
#[derive(Clone, Debug)]
pub struct PeerKeyframe {
    pub id: KeyframeIdentity,
    /// Its graph and detector id ([`super::peer_graph_id`]).
    pub graph_id: u64,
    /// The world kept for its frame.
    pub world: WorldId,
    pub frame: WorldIdentity,
    /// On the peer's clock.
    pub t_ns: i64,
    /// Frame (ENU) ← FLU body.
    pub frame_from_body: Isometry3<f64>,
    pub descriptor: Vec<f32>,
}

/// What this vehicle has announced, for feature requests and a peer that catches up.
#[derive(Default)]
struct Served {
    features: HashMap<u64, Arc<Vec<u8>>>,
    /// Keyframe and loop records in the order announced.
    history: Vec<Arc<Vec<u8>>>,
}

/// What the link takes in, in arrival order: peers' keyframes (for the `describe` and the
/// `verify` stage) and the loops peers verified (for the station).
pub struct PeerEnds {
    pub describe: Receiver<PeerKeyframe>,
    pub verify: Receiver<PeerKeyframe>,
    pub loops: Receiver<LoopRecord>,
}

/// The running fleet link.
pub struct FleetLink {
    session: zenoh::Session,
    vehicle: u16,
    counters: Arc<Counters>,
    served: Arc<Mutex<Served>>,
    acceptance: Arc<Mutex<Acceptance>>,
    budget: Mutex<RequestBudget>,
    timeout: Duration,
    /// Declared for the session's life; undeclared when it closes.
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _queryables: Vec<zenoh::query::Queryable<()>>,
    _token: zenoh::liveliness::LivelinessToken,
}

/// Comma-separated Zenoh endpoints, each `tcp/HOST:PORT`.
fn endpoints(field: &'static str, raw: &str) -> Result<Vec<String>, FleetError> {
    let list: Vec<String> = raw
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(String::from)
        .collect();
    if let Some(bad) = list
        .iter()
        .find(|e| !e.starts_with("tcp/") || !e[4..].contains(':'))
    {
        return Err(FleetError::Params {
            field,
            why: format!("endpoint {bad:?} is not tcp/HOST:PORT (the fleet runs on TCP only)"),
        });
    }
    Ok(list)
}

/// This vehicle's password from the credentials file (`USER:PASSWORD` lines).
fn password_of(user: &str, file: &Path) -> Result<String, FleetError> {
    let bad = |why: String| FleetError::Credentials {
        path: file.display().to_string(),
        why,
    };
    let text =
        relocd_core::util::text_file::read_text(file, 64 * 1024).map_err(|e| bad(e.to_string()))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(file)
            .map_err(|e| bad(e.to_string()))?
            .permissions()
            .mode();
        if mode & 0o077 != 0 {
            return Err(bad(format!(
                "mode {:o}: others may read it (chmod 600)",
                mode & 0o777
            )));
        }
    }
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let Some((u, p)) = line.split_once(':') else {
            return Err(bad(format!("line {} is not USER:PASSWORD", n + 1)));
        };
        if u == user {
            return Ok(p.to_string());
        }
    }
    Err(bad(format!("no line for user {user:?}")))
}

/// The Zenoh configuration of `fleet.*`: peer mode, the named endpoints only.
fn config(p: &FleetParams) -> Result<zenoh::Config, FleetError> {
    let listen = endpoints("listen", &p.listen)?;
    let connect = endpoints("connect", &p.connect)?;
    if listen.is_empty() && connect.is_empty() {
        return Err(FleetError::Params {
            field: "listen",
            why: "neither listen nor connect names an endpoint".into(),
        });
    }
    let mut c = zenoh::Config::default();
    let mut set = |key: &str, value: String| {
        c.insert_json5(key, &value)
            .map_err(|e| FleetError::Zenoh(format!("{key}: {e}")))
    };
    set("mode", json("peer"))?;
    set("listen/endpoints", json(&listen))?;
    set("connect/endpoints", json(&connect))?;
    // No multicast: every link starts from an endpoint named here. Gossip stays on, so that
    // peers that each know only one of a group still reach each other over the named links.
    set("scouting/multicast/enabled", "false".into())?;
    // A peer that is not up yet is retried, never fatal.
    set("connect/exit_on_failure", "false".into())?;
    set("listen/exit_on_failure", "true".into())?;
    let user = p.user.trim();
    if !user.is_empty() {
        let file = p.credentials_file.trim();
        if file.is_empty() {
            return Err(FleetError::Params {
                field: "credentials_file",
                why: "fleet.user is set, so the credentials file must be too".into(),
            });
        }
        let password = password_of(user, Path::new(file))?;
        set("transport/auth/usrpwd/user", json(user))?;
        set("transport/auth/usrpwd/password", json(password.as_str()))?;
        set("transport/auth/usrpwd/dictionary_file", json(file))?;
    }
    Ok(c)
}

/// JSON text of a value, for Zenoh's configuration keys.
fn json<T: serde::Serialize + ?Sized>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

/// The camera of a features record, moved from the sender's FLU body into this vehicle's
/// calibration body (`calibration_from_vio`).
fn camera_of(c: &CameraRecord, calibration_from_vio: &Isometry3<f64>) -> RectifiedCamera {
    RectifiedCamera {
        width_px: c.width_px,
        height_px: c.height_px,
        f_px: c.f_px,
        cx_px: c.cx_px,
        cy_px: c.cy_px,
        baseline_m: c.baseline_m,
        body_from_cam: calibration_from_vio * c.body_from_cam,
    }
}

impl FleetLink {
    /// Opens the session and declares what this vehicle announces, serves and takes.
    /// `frames` are the world ids kept for peers' frames (first, count).
    pub fn open(p: &FleetParams, frames: (u32, u32)) -> Result<(FleetLink, PeerEnds), FleetError> {
        let vehicle = u16::from(p.vehicle_id);
        let peers: HashSet<u16> = relocd_core::params::parse_system_ids(&p.peers)
            .map_err(|why| FleetError::Params {
                field: "peers",
                why,
            })?
            .into_iter()
            .map(u16::from)
            .collect();
        let session = zenoh::open(config(p)?).wait().map_err(FleetError::zenoh)?;
        let counters = Arc::new(Counters::default());
        let served = Arc::new(Mutex::new(Served::default()));
        let acceptance = Arc::new(Mutex::new(Acceptance::new(
            vehicle,
            peers,
            frames,
            p.max_peer_keyframes as usize,
        )));
        let (describe_tx, describe) = channel();
        let (verify_tx, verify) = channel();
        let (loops_tx, loops) = channel();
        let taker = Arc::new(Taker {
            own: vehicle,
            counters: counters.clone(),
            acceptance: acceptance.clone(),
            describe: Mutex::new(describe_tx),
            verify: Mutex::new(verify_tx),
            loops: Mutex::new(loops_tx),
        });
        let mut subscribers = Vec::new();
        for kind in ["keyframe", "loop"] {
            let taker = taker.clone();
            let sub = session
                .declare_subscriber(format!("{}/*/{kind}", keys::ROOT))
                .callback(move |s| taker.take(s.key_expr().as_str(), &s.payload().to_bytes()))
                .wait()
                .map_err(FleetError::zenoh)?;
            subscribers.push(sub);
        }
        // A peer that appears (or was there before this vehicle) is asked for what it
        // announced before: puts sent before a subscription reaches a peer are lost, and a
        // station that was away catches up. Copies are dropped as duplicates.
        let (appeared_tx, appeared) = channel::<u16>();
        let alive = session
            .liveliness()
            .declare_subscriber(format!("{}/*/alive", keys::ROOT))
            .history(true)
            .callback(move |s| {
                if s.kind() == zenoh::sample::SampleKind::Put
                    && let Some(v) = keys::vehicle_of(s.key_expr().as_str())
                {
                    let _ = appeared_tx.send(v);
                }
            })
            .wait()
            .map_err(FleetError::zenoh)?;
        subscribers.push(alive);
        {
            let (session, taker) = (session.clone(), taker.clone());
            let timeout = Duration::from_secs_f64(p.request_timeout_s).max(Duration::from_secs(2));
            std::thread::Builder::new()
                .name("fleet-catch-up".to_string())
                .spawn(move || catch_up(&session, &taker, &appeared, vehicle, timeout))
                .map_err(|e| FleetError::Zenoh(format!("cannot start the catch-up thread: {e}")))?;
        }
        let mut queryables = Vec::new();
        {
            let (served, counters) = (served.clone(), counters.clone());
            let prefix = format!("{}/{vehicle}/features/", keys::ROOT);
            let q = session
                .declare_queryable(format!("{prefix}*"))
                .callback(move |query| {
                    let key = query.key_expr().as_str().to_string();
                    let Some(id) = key
                        .strip_prefix(&prefix)
                        .and_then(|s| s.parse::<u64>().ok())
                    else {
                        return;
                    };
                    let bytes = served
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .features
                        .get(&id)
                        .cloned();
                    if let Some(b) = bytes {
                        Counters::add(&counters.features_served, 1);
                        Counters::add(&counters.bytes_sent, b.len() as u64);
                        if let Err(e) = query.reply(key.as_str(), b.as_slice()).wait() {
                            tracing::debug!(error = %e, "fleet: features reply not sent");
                        }
                    }
                })
                .wait()
                .map_err(FleetError::zenoh)?;
            queryables.push(q);
        }
        {
            let served = served.clone();
            let key = keys::history(vehicle);
            let q = session
                .declare_queryable(key.clone())
                .callback(move |query| {
                    let history = served
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .history
                        .clone();
                    for b in history {
                        if query.reply(key.as_str(), b.as_slice()).wait().is_err() {
                            break;
                        }
                    }
                })
                .wait()
                .map_err(FleetError::zenoh)?;
            queryables.push(q);
        }
        let token = session
            .liveliness()
            .declare_token(keys::alive(vehicle))
            .wait()
            .map_err(FleetError::zenoh)?;
        tracing::info!(vehicle, zid = %session.zid(), "fleet link open");
        Ok((
            FleetLink {
                session,
                vehicle,
                counters,
                served,
                acceptance,
                budget: Mutex::new(RequestBudget::new(p.feature_requests_per_s)),
                timeout: Duration::from_secs_f64(p.request_timeout_s),
                _subscribers: subscribers,
                _queryables: queryables,
                _token: token,
            },
            PeerEnds {
                describe,
                verify,
                loops,
            },
        ))
    }

    pub fn vehicle(&self) -> u16 {
        self.vehicle
    }

    /// The fleet identity of this vehicle's world `w` (a peer's frame or its own world).
    pub fn identity_of(&self, w: WorldId) -> WorldIdentity {
        self.acceptance
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .identity_of(w)
    }

    fn put(&self, key: String, bytes: Arc<Vec<u8>>) {
        Counters::add(&self.counters.bytes_sent, bytes.len() as u64);
        // Records must arrive: a full queue waits instead of dropping them (Zenoh's default).
        let put = self
            .session
            .put(key, bytes.as_slice())
            .congestion_control(zenoh::qos::CongestionControl::Block);
        if let Err(e) = put.wait() {
            tracing::warn!(error = %e, "fleet: record not sent");
        }
        self.served
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .history
            .push(bytes);
    }

    /// Announces a stored keyframe and keeps its features for requests. `features` are in
    /// this vehicle's calibration body; `vio_from_calibration` moves the camera into FLU.
    pub fn announce_keyframe(
        &self,
        record: KeyframeRecord,
        features: &KeyframeFeatures,
        vio_from_calibration: &Isometry3<f64>,
    ) {
        let c = features.camera();
        let f = FleetRecord {
            sender: self.vehicle,
            body: RecordBody::Features(FeaturesRecord {
                keyframe: record.keyframe,
                camera: CameraRecord {
                    width_px: c.width_px,
                    height_px: c.height_px,
                    f_px: c.f_px,
                    cx_px: c.cx_px,
                    cy_px: c.cy_px,
                    baseline_m: c.baseline_m,
                    body_from_cam: vio_from_calibration * c.body_from_cam,
                },
                keypoints_px: features.keypoints_px().to_vec(),
                depth_m: features.depths_m().to_vec(),
                descriptors: features.descriptors().to_vec(),
            }),
        };
        self.served
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .features
            .insert(record.keyframe, Arc::new(f.encode()));
        let r = FleetRecord {
            sender: self.vehicle,
            body: RecordBody::Keyframe(record),
        };
        let bytes = Arc::new(r.encode());
        self.counters
            .keyframe_record_bytes_max
            .fetch_max(bytes.len() as u64, std::sync::atomic::Ordering::Relaxed);
        self.put(keys::keyframes(self.vehicle), bytes);
        Counters::add(&self.counters.keyframes_announced, 1);
    }

    /// Announces a loop this vehicle verified.
    pub fn announce_loop(&self, record: LoopRecord) {
        let r = FleetRecord {
            sender: self.vehicle,
            body: RecordBody::Loop(record),
        };
        self.put(keys::loops(self.vehicle), Arc::new(r.encode()));
        Counters::add(&self.counters.loops_announced, 1);
    }

    /// Whether the request budget has room for one more feature request now (a candidate
    /// refused here is counted and not checked).
    pub fn may_request(&self) -> bool {
        let ok = self
            .budget
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take(Instant::now());
        if !ok {
            Counters::add(&self.counters.feature_requests_over_budget, 1);
        }
        ok
    }

    /// Fetches a peer keyframe's features (waits at most `fleet.request_timeout_s`), checked
    /// and moved into this vehicle's calibration body.
    pub fn fetch_features(
        &self,
        k: KeyframeIdentity,
        calibration_from_vio: &Isometry3<f64>,
    ) -> Result<KeyframeFeatures, FleetError> {
        Counters::add(&self.counters.feature_requests, 1);
        let failed = |why: String| {
            Counters::add(&self.counters.feature_requests_failed, 1);
            FleetError::Fetch {
                vehicle: k.vehicle,
                keyframe: k.keyframe,
                why,
            }
        };
        let replies = self
            .session
            .get(keys::features(k.vehicle, k.keyframe))
            .timeout(self.timeout)
            .wait()
            .map_err(|e| failed(e.to_string()))?;
        let deadline = Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let reply = match replies.recv_timeout(left) {
                Ok(Some(r)) => r,
                Ok(None) => return Err(failed("no reply in time".into())),
                Err(e) => return Err(failed(format!("no reply: {e}"))),
            };
            let Ok(sample) = reply.result() else { continue };
            let bytes = sample.payload().to_bytes();
            let Some(r) = checked(&self.counters, sample.key_expr().as_str(), &bytes) else {
                continue;
            };
            match r.body {
                RecordBody::Features(f) if r.sender == k.vehicle && f.keyframe == k.keyframe => {
                    let camera = camera_of(&f.camera, calibration_from_vio);
                    return KeyframeFeatures::from_parts(
                        camera,
                        f.keypoints_px,
                        f.descriptors,
                        f.depth_m,
                    )
                    .map_err(|e| failed(e.to_string()));
                }
                _ => self.counters.drop_record("sender"),
            }
        }
    }

    /// The link's figures so far.
    pub fn counts(&self) -> FleetCounts {
        self.counters.snapshot()
    }

    /// Closes the session (the liveliness token goes with it).
    pub fn close(self) -> FleetCounts {
        let counts = self.counts();
        if let Err(e) = self.session.close().wait() {
            tracing::warn!(error = %e, "fleet: session not closed cleanly");
        }
        counts
    }
}

/// A record received on `key`, bounded and decoded; a bad one is counted and `None`.
fn checked(counters: &Counters, key: &str, bytes: &[u8]) -> Option<FleetRecord> {
    if bytes.len() > max_record_bytes() {
        counters.drop_record("oversized");
        return None;
    }
    match FleetRecord::decode(bytes) {
        Ok(r) => Some(r),
        Err(e) => {
            let word = if matches!(e, relocd_core::fleet::FleetRecordError::TooLong { .. }) {
                "oversized"
            } else {
                "malformed"
            };
            tracing::debug!(%key, error = %e, "fleet record dropped");
            counters.drop_record(word);
            None
        }
    }
}

/// The keyframe subscriber's body.
struct Taker {
    own: u16,
    counters: Arc<Counters>,
    acceptance: Arc<Mutex<Acceptance>>,
    describe: Mutex<Sender<PeerKeyframe>>,
    verify: Mutex<Sender<PeerKeyframe>>,
    loops: Mutex<Sender<LoopRecord>>,
}

impl Taker {
    /// A keyframe or loop record received on `key`.
    fn take(&self, key: &str, bytes: &[u8]) {
        // Zenoh hands a session its own puts too: not a peer's, not a drop.
        if keys::vehicle_of(key) == Some(self.own) {
            return;
        }
        let Some(r) = checked(&self.counters, key, bytes) else {
            return;
        };
        let sender = self
            .acceptance
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .sender(keys::vehicle_of(key), r.sender);
        if let Err(refusal) = sender {
            return self.counters.drop_record(refusal.word());
        }
        match r.body {
            RecordBody::Keyframe(k) => self.keyframe(r.sender, k),
            RecordBody::Loop(l) => self.peer_loop(r.sender, l),
            RecordBody::Features(_) => self.counters.drop_record("malformed"),
        }
    }

    /// A loop is its sender's: its query keyframe must be one of the sender's own.
    fn peer_loop(&self, sender: u16, l: LoopRecord) {
        if l.query.vehicle != sender {
            return self.counters.drop_record("sender");
        }
        let fresh = self
            .acceptance
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .first_loop(l.query, l.matched);
        if !fresh {
            return self.counters.drop_record("duplicate");
        }
        Counters::add(&self.counters.peer_loops, 1);
        let _ = self.loops.lock().unwrap_or_else(|p| p.into_inner()).send(l);
    }

    fn keyframe(&self, sender: u16, k: KeyframeRecord) {
        let id = KeyframeIdentity {
            vehicle: sender,
            keyframe: k.keyframe,
        };
        let taken = self
            .acceptance
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .keyframe(id, k.frame);
        let world = match taken {
            Ok(w) => w,
            Err(refusal) => return self.counters.drop_record(refusal.word()),
        };
        let peer = PeerKeyframe {
            id,
            graph_id: peer_graph_id(id),
            world,
            frame: k.frame,
            t_ns: k.t_ns,
            frame_from_body: k.frame_from_body,
            descriptor: k.descriptor,
        };
        Counters::add(&self.counters.peer_keyframes, 1);
        let _ = self
            .describe
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .send(peer.clone());
        let _ = self
            .verify
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .send(peer);
    }
}

/// A peer's history is asked for again this long after it appeared: puts it made between the
/// first answer and the moment this session's subscriptions reached it were lost.
const SECOND_ASK: Duration = Duration::from_secs(2);

/// The `fleet-catch-up` thread: asks every peer that appears for its history, and again
/// [`SECOND_ASK`] later, until the session closes.
fn catch_up(
    session: &zenoh::Session,
    taker: &Taker,
    appeared: &Receiver<u16>,
    own: u16,
    timeout: Duration,
) {
    let mut again: Vec<(Instant, u16)> = Vec::new();
    loop {
        let wait = again
            .iter()
            .map(|(at, _)| at.saturating_duration_since(Instant::now()))
            .min()
            .unwrap_or(Duration::from_secs(3600));
        let asked = match appeared.recv_timeout(wait) {
            Ok(v) => {
                again.push((Instant::now() + SECOND_ASK, v));
                v
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                let now = Instant::now();
                let Some(i) = again.iter().position(|(at, _)| *at <= now) else {
                    continue;
                };
                again.swap_remove(i).1
            }
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return,
        };
        if asked == own || session.is_closed() {
            continue;
        }
        // Every reply has the history's key: Zenoh's default consolidation keeps one.
        let get = session
            .get(keys::history(asked))
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(timeout);
        let replies = match get.wait() {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!(vehicle = asked, error = %e, "fleet: history not asked");
                continue;
            }
        };
        let mut n = 0usize;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                taker.take(sample.key_expr().as_str(), &sample.payload().to_bytes());
                n += 1;
            }
        }
        tracing::info!(vehicle = asked, records = n, "fleet: peer's history taken");
    }
}
