//! What a received fleet record must pass before it is taken: a sender in `fleet.peers` that
//! its key names too, a place for its frame, room under `fleet.max_peer_keyframes`, and no
//! copy already taken. The counters say why each dropped record was dropped.

use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use relocd_core::fleet::{KeyframeIdentity, WorldIdentity};

use crate::pose_graph::worlds::WorldId;

/// The fleet link's figures, for the run's summary.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FleetCounts {
    pub keyframes_announced: u64,
    pub loops_announced: u64,
    /// Bytes this vehicle put on the fleet (records and features served).
    pub bytes_sent: u64,
    /// The largest keyframe record it announced (bytes).
    pub keyframe_record_bytes_max: u64,
    pub features_served: u64,
    pub peer_keyframes: u64,
    pub peer_loops: u64,
    pub feature_requests: u64,
    /// Feature requests that brought no valid reply in `fleet.request_timeout_s`.
    pub feature_requests_failed: u64,
    /// Candidates of peers' keyframes left unchecked by `fleet.feature_requests_per_s`.
    pub feature_requests_over_budget: u64,
    /// Records dropped, by reason: `sender` (not in fleet.peers, or not the one its key
    /// names), `malformed`, `oversized`, `frames_full`, `keyframes_full`, `duplicate`.
    pub dropped: std::collections::BTreeMap<String, u64>,
}

/// Counters shared by the link's callbacks.
#[derive(Default)]
pub(super) struct Counters {
    pub(super) keyframes_announced: AtomicU64,
    pub(super) loops_announced: AtomicU64,
    pub(super) bytes_sent: AtomicU64,
    pub(super) keyframe_record_bytes_max: AtomicU64,
    pub(super) features_served: AtomicU64,
    pub(super) peer_keyframes: AtomicU64,
    pub(super) peer_loops: AtomicU64,
    pub(super) feature_requests: AtomicU64,
    pub(super) feature_requests_failed: AtomicU64,
    pub(super) feature_requests_over_budget: AtomicU64,
    pub(super) dropped: std::sync::Mutex<std::collections::BTreeMap<String, u64>>,
}

impl Counters {
    pub(super) fn add(c: &AtomicU64, n: u64) {
        c.fetch_add(n, Ordering::Relaxed);
    }

    pub(super) fn drop_record(&self, reason: &str) {
        let mut d = self.dropped.lock().unwrap_or_else(|p| p.into_inner());
        *d.entry(reason.to_string()).or_default() += 1;
    }

    pub(super) fn snapshot(&self) -> FleetCounts {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        FleetCounts {
            keyframes_announced: g(&self.keyframes_announced),
            loops_announced: g(&self.loops_announced),
            bytes_sent: g(&self.bytes_sent),
            keyframe_record_bytes_max: g(&self.keyframe_record_bytes_max),
            features_served: g(&self.features_served),
            peer_keyframes: g(&self.peer_keyframes),
            peer_loops: g(&self.peer_loops),
            feature_requests: g(&self.feature_requests),
            feature_requests_failed: g(&self.feature_requests_failed),
            feature_requests_over_budget: g(&self.feature_requests_over_budget),
            dropped: self
                .dropped
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
        }
    }
}

/// Why a record was not taken (the counters' word).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Refusal {
    Sender,
    FramesFull,
    KeyframesFull,
    Duplicate,
}

impl Refusal {
    pub(super) fn word(self) -> &'static str {
        match self {
            Refusal::Sender => "sender",
            Refusal::FramesFull => "frames_full",
            Refusal::KeyframesFull => "keyframes_full",
            Refusal::Duplicate => "duplicate",
        }
    }
}

/// The peers taken so far and the worlds kept for their frames.
pub(super) struct Acceptance {
    own: u16,
    peers: HashSet<u16>,
    /// World ids kept for peers' frames: `first..first + count`.
    first: u32,
    count: u32,
    frames: HashMap<WorldIdentity, WorldId>,
    keyframes: HashSet<KeyframeIdentity>,
    loops: HashSet<(KeyframeIdentity, KeyframeIdentity)>,
    max_keyframes: usize,
}

impl Acceptance {
    pub(super) fn new(
        own: u16,
        peers: HashSet<u16>,
        (first, count): (u32, u32),
        max_keyframes: usize,
    ) -> Acceptance {
        Acceptance {
            own,
            peers,
            first,
            count,
            frames: HashMap::new(),
            keyframes: HashSet::new(),
            loops: HashSet::new(),
            max_keyframes,
        }
    }

    /// A sender this vehicle listens to, named alike by the key and the record.
    pub(super) fn sender(&self, key_vehicle: Option<u16>, record: u16) -> Result<(), Refusal> {
        if key_vehicle == Some(record) && record != self.own && self.peers.contains(&record) {
            Ok(())
        } else {
            Err(Refusal::Sender)
        }
    }

    /// Takes a peer's keyframe in `frame`: the world kept for that frame (a new place when
    /// the frame is new).
    pub(super) fn keyframe(
        &mut self,
        k: KeyframeIdentity,
        frame: WorldIdentity,
    ) -> Result<WorldId, Refusal> {
        if self.keyframes.contains(&k) {
            return Err(Refusal::Duplicate);
        }
        if self.keyframes.len() >= self.max_keyframes {
            return Err(Refusal::KeyframesFull);
        }
        let next = self.frames.len() as u32;
        let world = match self.frames.get(&frame) {
            Some(w) => *w,
            None if next < self.count => {
                let w = WorldId(self.first + next);
                self.frames.insert(frame, w);
                w
            }
            None => return Err(Refusal::FramesFull),
        };
        self.keyframes.insert(k);
        Ok(world)
    }

    /// Whether a loop between these keyframes is new (a copy from a catch-up is not); loops
    /// count against `max_keyframes` too.
    pub(super) fn first_loop(&mut self, q: KeyframeIdentity, m: KeyframeIdentity) -> bool {
        self.loops.len() < self.max_keyframes && self.loops.insert((q, m))
    }

    /// The fleet identity of world `w` of this vehicle: a peer's frame, or this vehicle's own.
    pub(super) fn identity_of(&self, w: WorldId) -> WorldIdentity {
        self.frames.iter().find(|(_, world)| **world == w).map_or(
            WorldIdentity {
                vehicle: self.own,
                world: w.0,
            },
            |(id, _)| *id,
        )
    }
}

/// `fleet.feature_requests_per_s` as a token bucket of one second's worth.
pub struct RequestBudget {
    rate_per_s: f64,
    tokens: f64,
    at: Instant,
}

impl RequestBudget {
    pub fn new(rate_per_s: f64) -> RequestBudget {
        RequestBudget {
            rate_per_s,
            tokens: rate_per_s.max(1.0),
            at: Instant::now(),
        }
    }

    /// Spends one request if the budget has it now.
    pub fn take(&mut self, now: Instant) -> bool {
        let dt = now.saturating_duration_since(self.at);
        self.at = now;
        self.tokens =
            (self.tokens + dt.as_secs_f64() * self.rate_per_s).min(self.rate_per_s.max(1.0));
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn records_from_strangers_and_forged_senders_are_refused() {
        let a = Acceptance::new(2, HashSet::from([1, 3]), (10, 2), 100);
        assert_eq!(a.sender(Some(1), 1), Ok(()));
        assert_eq!(a.sender(Some(4), 4), Err(Refusal::Sender), "not a peer");
        assert_eq!(
            a.sender(Some(1), 3),
            Err(Refusal::Sender),
            "key and record differ"
        );
        assert_eq!(a.sender(Some(2), 2), Err(Refusal::Sender), "our own id");
        assert_eq!(a.sender(None, 1), Err(Refusal::Sender));
    }

    #[test]
    fn frames_take_the_kept_worlds_in_order_and_keyframes_once() {
        let mut a = Acceptance::new(2, HashSet::from([1, 3]), (10, 2), 3);
        let f = |v, w| WorldIdentity {
            vehicle: v,
            world: w,
        };
        let k = |v, i| KeyframeIdentity {
            vehicle: v,
            keyframe: i,
        };
        assert_eq!(a.keyframe(k(1, 0), f(1, 0)), Ok(WorldId(10)));
        assert_eq!(a.keyframe(k(1, 0), f(1, 0)), Err(Refusal::Duplicate));
        assert_eq!(a.keyframe(k(3, 0), f(3, 1)), Ok(WorldId(11)));
        assert_eq!(a.keyframe(k(3, 1), f(3, 2)), Err(Refusal::FramesFull));
        assert_eq!(a.keyframe(k(1, 1), f(1, 0)), Ok(WorldId(10)));
        assert_eq!(a.keyframe(k(1, 2), f(1, 0)), Err(Refusal::KeyframesFull));
        assert_eq!(a.identity_of(WorldId(11)), f(3, 1));
        assert_eq!(
            a.identity_of(WorldId(12)),
            f(2, 12),
            "this vehicle's own world"
        );
    }

    #[test]
    fn the_budget_refills_at_its_rate() {
        let t0 = Instant::now();
        let mut b = RequestBudget::new(2.0);
        assert!(b.take(t0) && b.take(t0));
        assert!(!b.take(t0), "two per second, both spent");
        assert!(b.take(t0 + Duration::from_millis(500)));
        assert!(!b.take(t0 + Duration::from_millis(600)));
    }
}
