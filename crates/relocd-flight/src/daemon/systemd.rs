//! The service manager's notification protocol (systemd's `sd_notify(3)`): one datagram
//! `KEY=VALUE` per state change, sent to the Unix socket named by `$NOTIFY_SOCKET`. relocd says
//! `READY=1` once its input services are open, `STOPPING=1` on shutdown, and `WATCHDOG=1` only
//! while the VIO path runs, so a hung daemon (a stuck write, a deadlock) is restarted by the
//! unit's `WatchdogSec=` rather than silently sending nothing to the autopilot. A VIO that
//! stops publishing is not a hang: the heartbeat reports that (`mavlink.vio_timeout_s`), and a
//! restart would not bring the poses back.

use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// A connection to the service manager; absent when not started by one.
pub struct Notifier {
    socket: UnixDatagram,
    addr: SocketAddr,
}

impl Notifier {
    /// The manager of `$NOTIFY_SOCKET` (a path, or `@name` in the abstract namespace); `None`
    /// when unset or unusable (said once in the log).
    pub fn from_env() -> Option<Notifier> {
        let name = std::env::var_os("NOTIFY_SOCKET")?;
        let bytes = name.as_encoded_bytes();
        let addr = match bytes.strip_prefix(b"@") {
            Some(abstract_name) => {
                use std::os::linux::net::SocketAddrExt;
                SocketAddr::from_abstract_name(abstract_name)
            }
            None => SocketAddr::from_pathname(&name),
        };
        let made = addr.and_then(|addr| Ok((UnixDatagram::unbound()?, addr)));
        match made {
            Ok((socket, addr)) => Some(Notifier { socket, addr }),
            Err(e) => {
                tracing::warn!(socket = ?name, error = %e, "NOTIFY_SOCKET unusable: no readiness or watchdog notifications");
                None
            }
        }
    }

    /// Sends one state (`READY=1`, `WATCHDOG=1`, `STATUS=...`); a failure is logged, never
    /// fatal: the daemon's work does not depend on its manager hearing it.
    pub fn send(&self, state: &str) {
        if let Err(e) = self.socket.send_to_addr(state.as_bytes(), &self.addr) {
            tracing::warn!(state, error = %e, "service manager notification not sent");
        }
    }
}

/// The watchdog period the manager asked for (`$WATCHDOG_USEC`), when meant for this process
/// (`$WATCHDOG_PID` unset or ours).
pub fn watchdog_period() -> Option<Duration> {
    if let Ok(pid) = std::env::var("WATCHDOG_PID")
        && pid.trim().parse::<u32>().ok() != Some(std::process::id())
    {
        return None;
    }
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.trim().parse().ok()?;
    (usec > 0).then(|| Duration::from_micros(usec))
}

/// Whether the VIO path moved since the last look: the input thread counts one beat per loop
/// (it loops at least every millisecond, waiting or not), so an unchanged count over half a
/// watchdog period means it is stuck.
#[derive(Debug, Default)]
pub struct StallWatch {
    last: Option<u64>,
}

impl StallWatch {
    /// `true` when `beats` moved since the previous call (the first call only records).
    pub fn moved(&mut self, beats: u64) -> bool {
        let moved = self.last.is_some_and(|l| l != beats);
        self.last = Some(beats);
        moved
    }
}

/// Pings the manager at half its watchdog period while `beats` keeps moving; says once in the
/// log when it stops and when it comes back.
pub async fn watchdog(notifier: Arc<Notifier>, period: Duration, beats: Arc<AtomicU64>) {
    let mut tick = tokio::time::interval(period / 2);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut watch = StallWatch::default();
    watch.moved(beats.load(Ordering::Relaxed));
    let mut stalled = false;
    loop {
        tick.tick().await;
        if watch.moved(beats.load(Ordering::Relaxed)) {
            if stalled {
                tracing::warn!("VIO path moves again: watchdog pings resume");
                stalled = false;
            }
            notifier.send("WATCHDOG=1");
        } else if !stalled {
            tracing::error!(
                period_ms = period.as_millis() as u64,
                "VIO path stalled: watchdog not pinged (the service manager restarts relocd if it stays so)"
            );
            stalled = true;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_moving_count_is_alive() {
        let mut w = StallWatch::default();
        assert!(!w.moved(5), "the first look has nothing to compare with");
        assert!(w.moved(9));
        assert!(!w.moved(9), "a count that stood still is a stall");
        assert!(w.moved(10));
    }

    #[test]
    fn notifications_reach_the_socket() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let manager = UnixDatagram::bind(&path).unwrap();
        let n = Notifier {
            socket: UnixDatagram::unbound().unwrap(),
            addr: SocketAddr::from_pathname(&path).unwrap(),
        };
        n.send("READY=1");
        let mut buf = [0u8; 64];
        let len = manager.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"READY=1");
    }
}
