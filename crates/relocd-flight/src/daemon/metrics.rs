//! Run-time figures of the daemon: per-stage latency histograms for the periodic log line and
//! the shutdown summary (which the SITL report reads).

use std::collections::BTreeMap;
use std::time::Duration;

/// Bucket edges grow by this factor: 2^(1/4), about 19 % wide, so a percentile read from the
/// histogram is within about 10 % of the true value.
const BUCKET_GROWTH: f64 = 1.189_207_115;
/// The first bucket's upper edge.
const FIRST_EDGE_MS: f64 = 0.01;
/// 10 µs · 2^(96/4) ≈ 168 s: anything slower lands in the last bucket.
const BUCKETS: usize = 96;

/// A fixed-size log-bucket latency histogram (no allocation per sample).
#[derive(Clone, Debug)]
pub struct LatencyHistogram {
    counts: [u64; BUCKETS],
    total: u64,
    sum_ms: f64,
    max_ms: f64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self {
            counts: [0; BUCKETS],
            total: 0,
            sum_ms: 0.0,
            max_ms: 0.0,
        }
    }
}

/// Percentiles of one histogram, in milliseconds.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LatencySummary {
    pub count: u64,
    pub mean_ms: f64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl LatencyHistogram {
    pub fn record(&mut self, d: Duration) {
        self.record_ms(d.as_secs_f64() * 1e3);
    }

    pub fn record_ms(&mut self, ms: f64) {
        let ms = if ms.is_finite() { ms.max(0.0) } else { 0.0 };
        let bucket = if ms <= FIRST_EDGE_MS {
            0
        } else {
            ((ms / FIRST_EDGE_MS).ln() / BUCKET_GROWTH.ln()).ceil() as usize
        };
        self.counts[bucket.min(BUCKETS - 1)] += 1;
        self.total += 1;
        self.sum_ms += ms;
        self.max_ms = self.max_ms.max(ms);
    }

    /// Upper edge of the bucket holding quantile `q` (0..1), capped at the largest sample.
    fn quantile_ms(&self, q: f64) -> f64 {
        if self.total == 0 {
            return 0.0;
        }
        let rank = (q * self.total as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (i, c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return (FIRST_EDGE_MS * BUCKET_GROWTH.powi(i as i32)).min(self.max_ms);
            }
        }
        self.max_ms
    }

    pub fn summary(&self) -> LatencySummary {
        LatencySummary {
            count: self.total,
            mean_ms: if self.total == 0 {
                0.0
            } else {
                self.sum_ms / self.total as f64
            },
            p50_ms: self.quantile_ms(0.5),
            p90_ms: self.quantile_ms(0.9),
            p99_ms: self.quantile_ms(0.99),
            max_ms: self.max_ms,
        }
    }
}

/// Latency histograms by stage name.
#[derive(Clone, Debug, Default)]
pub struct StageLatencies(BTreeMap<&'static str, LatencyHistogram>);

impl StageLatencies {
    pub fn record(&mut self, stage: &'static str, d: Duration) {
        self.0.entry(stage).or_default().record(d);
    }

    pub fn merge(&mut self, other: &StageLatencies) {
        for (k, h) in &other.0 {
            let mine = self.0.entry(k).or_default();
            for (a, b) in mine.counts.iter_mut().zip(h.counts.iter()) {
                *a += b;
            }
            mine.total += h.total;
            mine.sum_ms += h.sum_ms;
            mine.max_ms = mine.max_ms.max(h.max_ms);
        }
    }

    pub fn summaries(&self) -> BTreeMap<String, LatencySummary> {
        self.0
            .iter()
            .map(|(k, h)| (k.to_string(), h.summary()))
            .collect()
    }
}

/// CPU time of the image stages by stage name (ns, as the threads that did the work counted
/// it: `/proc/thread-self/schedstat`), shared by the stage threads.
#[derive(Clone, Debug, Default)]
pub struct StageCpu(std::sync::Arc<std::sync::Mutex<BTreeMap<&'static str, u64>>>);

impl StageCpu {
    /// Runs `work` and adds the CPU time it took on this thread to `stage`.
    pub fn measure<T>(&self, stage: &'static str, work: impl FnOnce() -> T) -> T {
        let start = relocd_core::util::process::thread_cpu_ns();
        let out = work();
        if let (Some(a), Some(b)) = (start, relocd_core::util::process::thread_cpu_ns()) {
            *self.lock().entry(stage).or_default() += b.saturating_sub(a);
        }
        out
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<&'static str, u64>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Seconds by stage so far.
    pub fn seconds(&self) -> BTreeMap<String, f64> {
        self.lock()
            .iter()
            .map(|(k, ns)| (k.to_string(), *ns as f64 * 1e-9))
            .collect()
    }
}

/// The map's growth at one moment of the flight, for the report's growth and CPU figures.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GrowthSample {
    /// VIO time since the run's first keyframe (s).
    pub t_s: f64,
    /// Keyframes described so far, and those of them the map stored.
    pub keyframes_seen: u64,
    pub keyframes_stored: u64,
    /// The whole process's CPU time so far (s), and the image stages' by stage.
    pub process_cpu_s: f64,
    pub stage_cpu_s: BTreeMap<String, f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_land_within_a_bucket_of_the_truth() {
        let mut h = LatencyHistogram::default();
        for i in 1..=1000 {
            h.record_ms(i as f64 * 0.1);
        }
        let s = h.summary();
        assert_eq!(s.count, 1000);
        assert!((s.mean_ms - 50.05).abs() < 1e-9);
        for (got, truth) in [(s.p50_ms, 50.0), (s.p90_ms, 90.0), (s.p99_ms, 99.0)] {
            assert!(
                got >= truth && got <= truth * BUCKET_GROWTH * 1.001,
                "{got} vs {truth}"
            );
        }
        assert_eq!(s.max_ms, 100.0);
    }
}
