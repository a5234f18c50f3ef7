//! A rate limit per kind of event, so that a fault that repeats (a VIO that re-initialises
//! thousands of times, a ground station that sends bad values in a loop) cannot fill the
//! autopilot's link with `STATUSTEXT` and crowd out the poses. Each kind has a bucket of
//! [`BURST`] events that refills at [`PER_S`] a second. An event that finds its bucket empty is
//! held back; the newest one held goes out once the bucket has room, saying how many others
//! were held back. Every event still reaches the log and the recording.

use std::time::Instant;

use super::Event;

/// Events of one kind that may go out back to back.
pub const BURST: f64 = 5.0;
/// Events of one kind a second, once the burst is spent.
pub const PER_S: f64 = 1.0;

/// What an event is about; the limit is kept per kind.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EventKind {
    /// A kidnap detected, and tracking regained.
    Kidnap,
    /// The VIO re-initialised (new session, clock restart) or began.
    VioSession,
    /// Worlds joined, relocalized in the prior map.
    Merge,
    /// A loop the pose graph switched off.
    Loop,
    /// The map file (not loaded, damaged).
    Map,
    /// The VIO stopped sending poses, or started again.
    VioStall,
    /// Answers to a ground station's parameter sets.
    Params,
}

impl EventKind {
    const ALL: [EventKind; 7] = [
        EventKind::Kidnap,
        EventKind::VioSession,
        EventKind::Merge,
        EventKind::Loop,
        EventKind::Map,
        EventKind::VioStall,
        EventKind::Params,
    ];

    fn index(self) -> usize {
        self as usize
    }
}

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    at: Instant,
    /// Events held back since the last one of this kind went out.
    held: u64,
    newest_held: Option<Event>,
}

impl Bucket {
    fn refill(&mut self, now: Instant) {
        let dt = now.saturating_duration_since(self.at).as_secs_f64();
        self.tokens = (self.tokens + dt * PER_S).min(BURST);
        self.at = now;
    }
}

/// The limit's state for every kind.
#[derive(Debug)]
pub struct EventLimit {
    buckets: Vec<Bucket>,
    /// Events that never went out as themselves (counted when held, less the one that goes out
    /// for them).
    pub held_back: u64,
}

impl EventLimit {
    pub fn new(now: Instant) -> EventLimit {
        EventLimit {
            buckets: EventKind::ALL
                .iter()
                .map(|_| Bucket {
                    tokens: BURST,
                    at: now,
                    held: 0,
                    newest_held: None,
                })
                .collect(),
            held_back: 0,
        }
    }

    /// The event to send now, or `None` when its kind is over the limit (it is held back).
    pub fn admit(&mut self, ev: Event, now: Instant) -> Option<Event> {
        let b = &mut self.buckets[ev.kind.index()];
        b.refill(now);
        if b.held == 0 && b.tokens >= 1.0 {
            b.tokens -= 1.0;
            return Some(ev);
        }
        b.held += 1;
        b.newest_held = Some(ev);
        self.held_back += 1;
        None
    }

    /// For each kind with events held back and room again, its newest held event, saying how
    /// many others were held back with it. Called on a timer.
    pub fn release(&mut self, now: Instant) -> Vec<Event> {
        let mut out = Vec::new();
        for b in &mut self.buckets {
            b.refill(now);
            if b.tokens < 1.0 {
                continue;
            }
            let Some(mut ev) = b.newest_held.take() else {
                continue;
            };
            b.tokens -= 1.0;
            let others = b.held - 1;
            if others > 0 {
                ev.text = format!("{} (+{others} held back)", ev.text);
            }
            b.held = 0;
            self.held_back -= 1;
            out.push(ev);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::MavSeverity;
    use std::time::Duration;

    fn ev(kind: EventKind, i: u32) -> Event {
        Event {
            kind,
            severity: MavSeverity::MAV_SEVERITY_WARNING,
            text: format!("event {i}"),
        }
    }

    #[test]
    fn a_flood_of_one_kind_is_held_back_and_counted_and_other_kinds_pass() {
        let t0 = Instant::now();
        let mut limit = EventLimit::new(t0);
        let passed = (0..1000)
            .filter(|&i| limit.admit(ev(EventKind::VioSession, i), t0).is_some())
            .count();
        assert_eq!(passed as f64, BURST);
        assert_eq!(limit.held_back, 1000 - BURST as u64);
        // Another kind has its own bucket.
        assert!(limit.admit(ev(EventKind::Merge, 0), t0).is_some());
        // Nothing is released before the bucket refills; then the newest one goes out with
        // the count of the others.
        assert!(limit.release(t0).is_empty());
        let out = limit.release(t0 + Duration::from_secs_f64(1.0 / PER_S));
        assert_eq!(out.len(), 1);
        assert_eq!(
            out[0].text,
            format!("event 999 (+{} held back)", 999 - BURST as u64)
        );
        assert_eq!(limit.held_back, 999 - BURST as u64);
        // Held-back events keep their order: a new one waits behind the released one's refill.
        assert!(
            limit
                .admit(ev(EventKind::VioSession, 1000), t0 + Duration::from_secs(1))
                .is_none()
        );
    }
}
