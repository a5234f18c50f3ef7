//! This process's CPU time and memory, read from Linux's `/proc`, for summaries and
//! benchmarks.

/// Linux's `USER_HZ`, the unit of the CPU times in `/proc/<pid>/stat`: fixed at 100 by the
/// kernel ABI on every architecture relocd targets.
const USER_HZ: f64 = 100.0;

/// CPU time (user + system, all threads) this process has used so far, seconds; `None` where
/// `/proc` is not readable.
pub fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name (which may contain spaces).
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the whole line, 12 and 13 after the name.
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / USER_HZ)
}

/// A memory figure of this process from `/proc/self/status` (its `kB` value), MiB.
fn status_mb(field: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// Peak resident memory of this process (`VmHWM`), MiB.
pub fn peak_rss_mb() -> Option<f64> {
    status_mb("VmHWM:")
}

/// Resident memory of this process now (`VmRSS`), MiB.
pub fn rss_mb() -> Option<f64> {
    status_mb("VmRSS:")
}

/// Nanoseconds the calling thread has run on a CPU (`/proc/thread-self/schedstat`).
pub fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().next()?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn process_figures_are_readable_here() {
        let cpu = process_cpu_seconds().expect("cpu");
        assert!(cpu >= 0.0);
        let rss = peak_rss_mb().expect("rss");
        assert!(rss > 1.0, "{rss} MiB");
        assert!(thread_cpu_ns().is_some());
    }
}
