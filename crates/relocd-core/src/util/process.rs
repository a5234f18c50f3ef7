//! This process's CPU time and memory, read from Linux's `/proc`, for summaries and
//! benchmarks; and the real-time priority of the threads on the pose path.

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

/// The pose path could not be given its real-time priority (`ipc.pose_priority`).
#[derive(Debug, thiserror::Error)]
#[error(
    "ipc.pose_priority {priority}: Linux refused SCHED_FIFO for the {thread} thread ({source}); \
     it needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least {priority} (systemd: LimitRTPRIO=), \
     or set ipc.pose_priority to 0"
)]
pub struct PriorityError {
    pub priority: u32,
    pub thread: &'static str,
    #[source]
    pub source: std::io::Error,
}

/// Runs the calling thread under Linux's SCHED_FIFO at `priority` (1–99), so that a pose is
/// handled the moment it arrives instead of waiting for a core that image work holds (on two
/// cores that wait was the whole p99 tail of `relocd bench bridge`, docs/ros2.md). Threads the
/// caller starts afterwards inherit it. 0 leaves the ordinary scheduling.
pub fn set_pose_priority(priority: u32, thread: &'static str) -> Result<(), PriorityError> {
    if priority == 0 {
        return Ok(());
    }
    let fail = |source| PriorityError {
        priority,
        thread,
        source,
    };
    let sched_priority = i32::try_from(priority)
        .map_err(|_| fail(std::io::Error::from(std::io::ErrorKind::InvalidInput)))?;
    let param = libc::sched_param { sched_priority };
    // SAFETY: `param` is a valid, initialised sched_param that outlives the call, and pid 0
    // names the calling thread; the call reads it and changes nothing else.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        tracing::info!(priority, thread, "pose path runs under SCHED_FIFO");
        Ok(())
    } else {
        Err(fail(std::io::Error::last_os_error()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The calling thread's scheduling policy and priority.
    fn own_policy() -> (i32, i32) {
        let mut param = libc::sched_param { sched_priority: -1 };
        // SAFETY: pid 0 is the calling thread; `param` is valid for the write.
        let policy = unsafe { libc::sched_getscheduler(0) };
        // SAFETY: as above.
        let rc = unsafe { libc::sched_getparam(0, &mut param) };
        assert_eq!(rc, 0);
        (policy, param.sched_priority)
    }

    #[test]
    fn pose_priority_is_set_or_refused_with_the_fix() {
        // On a thread of its own, so the test runner's threads keep their scheduling.
        std::thread::spawn(|| {
            assert!(set_pose_priority(0, "test").is_ok());
            assert_eq!(
                own_policy(),
                (libc::SCHED_OTHER, 0),
                "0 must change nothing"
            );
            match set_pose_priority(7, "test") {
                Ok(()) => assert_eq!(own_policy(), (libc::SCHED_FIFO, 7)),
                Err(e) => {
                    // Unprivileged: the error names the parameter and what to grant.
                    assert_eq!(e.source.raw_os_error(), Some(libc::EPERM), "{e}");
                    let text = e.to_string();
                    assert!(text.contains("ipc.pose_priority 7"), "{text}");
                    assert!(text.contains("CAP_SYS_NICE"), "{text}");
                    assert_eq!(own_policy(), (libc::SCHED_OTHER, 0));
                }
            }
            assert!(set_pose_priority(100, "test").is_err(), "above 99");
        })
        .join()
        .expect("test thread");
    }

    #[test]
    fn process_figures_are_readable_here() {
        let cpu = process_cpu_seconds().expect("cpu");
        assert!(cpu >= 0.0);
        let rss = peak_rss_mb().expect("rss");
        assert!(rss > 1.0, "{rss} MiB");
        assert!(thread_cpu_ns().is_some());
    }
}
