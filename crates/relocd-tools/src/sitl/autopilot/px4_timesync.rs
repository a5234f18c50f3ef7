//! PX4's TIMESYNC filter, as `src/lib/timesync/Timesync.cpp` / `Timesync.hpp` implement it
//! (PX4-Autopilot main, 2025): PX4 asks at 10 Hz (`MavlinkStreamTimesync`, configured in
//! `Mavlink::configure_streams_to_default` for the onboard and external-vision modes), filters
//! the offset of each reply with an alpha-beta filter whose gains fall from 0.05 to 0.003 over
//! 500 accepted samples, and only then (`sync_converged`) maps a sender's stamps into its own
//! clock. Before that, `sync_stamp` gives the arrival time.

/// Gains at the start and once converged (`ALPHA_GAIN_*`, `BETA_GAIN_*`).
const GAIN_INITIAL: f64 = 0.05;
const GAIN_FINAL: f64 = 0.003;
/// Accepted samples until converged (`CONVERGENCE_WINDOW`).
pub const CONVERGENCE_WINDOW: u32 = 500;
/// Round trips at or above this are not used (`MAX_RTT_SAMPLE`, µs).
const MAX_RTT_US: i64 = 10_000;
/// A converged filter ignores samples this far from its estimate (`MAX_DEVIATION_SAMPLE`, µs)…
const MAX_DEVIATION_US: i64 = 100_000;
/// …and resets after more than this many in a row (`MAX_CONSECUTIVE_HIGH_DEVIATION`).
const MAX_CONSECUTIVE_HIGH_DEVIATION: u32 = 10;
/// PX4's request period (10 Hz, µs).
pub const REQUEST_PERIOD_US: u64 = 100_000;

/// The filter state of `Timesync`.
#[derive(Clone, Debug, Default)]
pub struct Px4Timesync {
    sequence: u32,
    /// local − remote (µs).
    time_offset_us: f64,
    time_skew: f64,
    high_deviation_count: u32,
    /// Filter resets ("Time jump detected").
    pub resets: u32,
}

impl Px4Timesync {
    /// `Timesync::update`: a reply (`tc1` the remote clock in ns, `ts1` our request's time in
    /// ns) received at `now_us` on our clock.
    pub fn update(&mut self, now_us: i64, tc1_ns: i64, ts1_ns: i64) {
        if tc1_ns <= 0 {
            return;
        }
        let offset_us = (ts1_ns / 1000 + now_us - (tc1_ns / 1000) * 2) / 2;
        let rtt_us = now_us - ts1_ns / 1000;
        let deviation = (self.time_offset_us as i64 - offset_us).abs();
        if rtt_us >= MAX_RTT_US {
            return;
        }
        if self.converged() && deviation > MAX_DEVIATION_US {
            self.high_deviation_count += 1;
            if self.high_deviation_count > MAX_CONSECUTIVE_HIGH_DEVIATION {
                *self = Px4Timesync {
                    resets: self.resets + 1,
                    ..Default::default()
                };
            }
            return;
        }
        let gain = if self.converged() {
            GAIN_FINAL
        } else {
            let progress = f64::from(self.sequence) / f64::from(CONVERGENCE_WINDOW);
            let p = 1.0 - (0.5 * (1.0 - 1.0 / (1.0 - progress))).exp();
            p * GAIN_FINAL + (1.0 - p) * GAIN_INITIAL
        };
        if self.sequence == 0 {
            self.time_offset_us = offset_us as f64;
        } else {
            let prev = self.time_offset_us;
            self.time_offset_us =
                gain * offset_us as f64 + (1.0 - gain) * (self.time_offset_us + self.time_skew);
            self.time_skew = gain * (self.time_offset_us - prev) + (1.0 - gain) * self.time_skew;
        }
        self.sequence += 1;
        self.high_deviation_count = 0;
    }

    /// `sync_converged`.
    pub fn converged(&self) -> bool {
        self.sequence >= CONVERGENCE_WINDOW
    }

    /// `sync_stamp`: a sender's `usec` in our clock once converged, else the arrival `now_us`.
    pub fn sync_stamp(&self, usec: u64, now_us: i64) -> i64 {
        if self.converged() {
            usec as i64 + self.time_offset_us as i64
        } else {
            now_us
        }
    }

    /// The estimated offset (local − remote, µs).
    pub fn offset_us(&self) -> i64 {
        self.time_offset_us as i64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn converges_after_500_replies_and_then_maps_the_senders_clock() {
        let mut ts = Px4Timesync::default();
        // Our clock is 1,000 s ahead of the sender's; replies come 2 ms after each request.
        let ahead_us = 1_000_000_000;
        for i in 0..CONVERGENCE_WINDOW {
            assert!(!ts.converged());
            assert_eq!(ts.sync_stamp(5, 77), 77, "unconverged: the arrival time");
            let sent = 2_000_000_000 + i64::from(i) * 100_000;
            let remote_ns = (sent + 1_000 - ahead_us) * 1000;
            ts.update(sent + 2_000, remote_ns, sent * 1000);
        }
        assert!(ts.converged());
        assert!((ts.offset_us() - ahead_us).abs() <= 1, "{}", ts.offset_us());
        assert_eq!(ts.sync_stamp(3_000_000, 0), 3_000_000 + ts.offset_us());
        // A slow reply is not used; eleven far-off ones in a row reset the filter.
        let before = ts.offset_us();
        ts.update(9_000_000_000, 1_000_000, 9_000_000_000 * 1000 - 20_000_000);
        assert_eq!(ts.offset_us(), before);
        for k in 0..11 {
            let sent = 9_100_000_000 + k * 100_000;
            ts.update(sent + 1_000, (sent - 5_000_000_000) * 1000, sent * 1000);
        }
        assert_eq!(ts.resets, 1);
        assert!(!ts.converged());
    }
}
