//! TIMESYNC, MAVLink's two-way clock exchange, on relocd's side of the link.
//!
//! relocd's clock is the link's monotonic time since it started, in ns ([`LinkClock`]). It
//! answers the autopilot's requests with that clock and stamps every pose in it, because both
//! autopilots map the sender's clock themselves: PX4's receiver adds the offset its own
//! TIMESYNC requests measured (`sync_stamp` in PX4's `src/lib/timesync/Timesync.cpp`), and
//! ArduPilot's `correct_offboard_timestamp_usec_to_ms` estimates the sender's clock from the
//! stamps alone. A pose stamped in the autopilot's clock would get the offset twice.
//!
//! relocd's own requests estimate the autopilot's offset ([`TimeSync`]); it is kept for the log
//! and the run summary only.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega as apm;

/// relocd's clock on the link: ns since the link task started (CLOCK_MONOTONIC underneath).
#[derive(Clone, Copy, Debug)]
pub struct LinkClock {
    t0: Instant,
}

impl LinkClock {
    pub fn start() -> LinkClock {
        LinkClock { t0: Instant::now() }
    }

    /// The clock now (ns).
    pub fn now_ns(&self) -> i64 {
        self.at_ns(Instant::now())
    }

    /// The clock at `at` (ns); a moment before the start reads 0.
    pub fn at_ns(&self, at: Instant) -> i64 {
        at.saturating_duration_since(self.t0).as_nanos() as i64
    }

    /// A pose's `time_usec`: the clock at `at`, in µs.
    pub fn usec_at(&self, at: Instant) -> u64 {
        (self.at_ns(at) / 1000) as u64
    }

    /// The reply to a peer's request (`tc1 == 0`): our clock now, its `ts1` echoed.
    pub fn answer(
        &self,
        request: &apm::TIMESYNC_DATA,
        system: u8,
        component: u8,
    ) -> apm::TIMESYNC_DATA {
        apm::TIMESYNC_DATA {
            tc1: self.now_ns(),
            ts1: request.ts1,
            target_system: system,
            target_component: component,
        }
    }
}

/// Request period until the autopilot's clock is known.
const UNSYNCED_PERIOD: Duration = Duration::from_millis(200);
/// Request period once it is known.
const SYNCED_PERIOD: Duration = Duration::from_secs(1);

/// The autopilot-clock estimate from our TIMESYNC round trips.
#[derive(Default)]
pub struct TimeSync {
    /// autopilot_ns − local_ns, filtered.
    offset_ns: Option<i64>,
    /// A jump away from `offset_ns` and how many consistent samples have confirmed it.
    jump: Option<(i64, u32)>,
    /// `ts1` of our recent requests: a reply must echo one of them, once.
    pending: VecDeque<i64>,
    last_request: Option<Instant>,
}

impl TimeSync {
    /// How often the link task asks [`TimeSync::request_due`].
    pub const TICK: Duration = UNSYNCED_PERIOD;
    /// Round trips slower than this are ignored: their midpoint is too uncertain.
    const MAX_RTT_NS: i64 = 50_000_000;
    /// Samples this close to the estimate refine it; farther ones are a jump.
    const JUMP_NS: i64 = 100_000_000;
    /// Consistent samples needed before a jump (an autopilot reboot) is adopted, so that one
    /// stray or forged reply cannot move the estimate.
    const JUMP_CONFIRMATIONS: u32 = 3;
    /// Requests remembered (a reply to an older one is too slow anyway).
    const PENDING: usize = 8;

    /// autopilot − relocd clock (ns), once a round trip was accepted.
    pub fn offset_ns(&self) -> Option<i64> {
        self.offset_ns
    }

    /// Our next request, when one is due (every 0.2 s until the autopilot answered, then each
    /// second); remembers its `ts1`.
    pub fn request_due(&mut self, clock: &LinkClock) -> Option<apm::TIMESYNC_DATA> {
        let period = if self.offset_ns.is_some() {
            SYNCED_PERIOD
        } else {
            UNSYNCED_PERIOD
        };
        if self
            .last_request
            .is_some_and(|t| t.elapsed() + Duration::from_millis(5) < period)
        {
            return None;
        }
        self.last_request = Some(Instant::now());
        let ts1 = clock.now_ns();
        if self.pending.len() == Self::PENDING {
            self.pending.pop_front();
        }
        self.pending.push_back(ts1);
        Some(apm::TIMESYNC_DATA {
            tc1: 0,
            ts1,
            target_system: 0,
            target_component: 0,
        })
    }

    /// Takes a reply to our request `sent_local_ns`; false when it was not used.
    pub fn observe(&mut self, sent_local_ns: i64, autopilot_ns: i64, now_local_ns: i64) -> bool {
        let Some(i) = self.pending.iter().position(|t| *t == sent_local_ns) else {
            return false;
        };
        self.pending.remove(i);
        let rtt = now_local_ns - sent_local_ns;
        if !(0..=Self::MAX_RTT_NS).contains(&rtt) || autopilot_ns <= 0 {
            return false;
        }
        let sample = autopilot_ns - (sent_local_ns + now_local_ns) / 2;
        match self.offset_ns {
            None => self.offset_ns = Some(sample),
            Some(old) if (sample - old).abs() < Self::JUMP_NS => {
                self.offset_ns = Some(old + (sample - old) / 8);
                self.jump = None;
            }
            Some(_) => {
                let seen = match self.jump {
                    Some((j, n)) if (sample - j).abs() < Self::JUMP_NS => n + 1,
                    _ => 1,
                };
                if seen >= Self::JUMP_CONFIRMATIONS {
                    self.offset_ns = Some(sample);
                    self.jump = None;
                    return true;
                }
                self.jump = Some((sample, seen));
                return false;
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Our request with `ts1`, as [`TimeSync::request_due`] would remember it.
    fn requested(ts: &mut TimeSync, ts1: i64) {
        ts.pending.push_back(ts1);
    }

    #[test]
    fn one_forged_timesync_reply_cannot_move_the_clock_but_a_real_reboot_does() {
        let mut ts = TimeSync::default();
        // Replies 1 ms after each request, autopilot clock 5 s ahead.
        let reply = |ts: &mut TimeSync, t: i64, offset: i64| {
            requested(ts, t);
            ts.observe(t, t + 500_000 + offset, t + 1_000_000)
        };
        assert!(reply(&mut ts, 1_000_000_000, 5_000_000_000));
        assert_eq!(ts.offset_ns, Some(5_000_000_000));
        // A forged clock (tc1 = 1e18 ns), a negative one, and a reply to no recent request.
        assert!(!reply(&mut ts, 2_000_000_000, 1_000_000_000_000_000_000));
        requested(&mut ts, 3_000_000_000);
        assert!(!ts.observe(3_000_000_000, -5, 3_001_000_000));
        // A reply to a request answered already, and to one never made.
        assert!(!ts.observe(1_000_000_000, 5_000_500_000 + 1_000_000_000, 1_001_000_000));
        assert!(!ts.observe(3_500_000_000, 8_500_500_000, 3_501_000_000));
        assert_eq!(ts.offset_ns, Some(5_000_000_000));
        // An autopilot reboot: its clock restarts, and three consistent replies confirm it.
        let after = -3_000_000_000;
        assert!(!reply(&mut ts, 5_000_000_000, after));
        assert!(!reply(&mut ts, 6_000_000_000, after));
        assert_eq!(ts.offset_ns, Some(5_000_000_000));
        assert!(reply(&mut ts, 7_000_000_000, after));
        assert_eq!(ts.offset_ns, Some(after));
    }

    #[test]
    fn requests_come_fast_until_the_autopilot_answers_then_each_second() {
        let clock = LinkClock::start();
        let mut ts = TimeSync::default();
        let first = ts.request_due(&clock).map(|r| r.ts1);
        assert!(first.is_some());
        assert!(ts.request_due(&clock).is_none(), "a second request at once");
        ts.last_request = Instant::now().checked_sub(UNSYNCED_PERIOD);
        let second = ts.request_due(&clock);
        assert!(second.is_some(), "unsynced: again after 0.2 s");
        let ts1 = second.map_or(0, |r| r.ts1);
        assert!(ts.observe(ts1, ts1 + 7_000_000_000, ts1 + 1_000_000));
        ts.last_request = Instant::now().checked_sub(UNSYNCED_PERIOD);
        assert!(ts.request_due(&clock).is_none(), "synced: not after 0.2 s");
        ts.last_request = Instant::now().checked_sub(SYNCED_PERIOD);
        assert!(ts.request_due(&clock).is_some(), "synced: after 1 s");
    }
}
