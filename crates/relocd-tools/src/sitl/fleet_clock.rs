//! The clock the vehicles of a fleet mission share, and each vehicle's seat on it: what a
//! replay (`replay.rs`) needs of the fleet, apart from the fleet runner (`fleet.rs`).

use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use super::error::SitlError;
use relocd_core::params::Params;

/// The mission clock the vehicles share: a vehicle waits before a sample at time `t` until
/// every vehicle still flying has reached `t − slack`.
#[derive(Debug)]
pub struct FleetClock {
    state: Mutex<ClockState>,
    moved: Condvar,
    slack_s: f64,
}

#[derive(Debug)]
struct ClockState {
    /// Mission time each seat has reached (s); `None` once it has landed.
    at: Vec<Option<f64>>,
    /// The vehicles may stop their daemons (the station has its last records).
    released: bool,
}

/// How far a vehicle may run ahead of the slowest (mission time).
const CLOCK_SLACK_S: f64 = 0.1;
/// Longest wait for another vehicle before the mission is called stuck.
const CLOCK_TIMEOUT: Duration = Duration::from_secs(120);

impl FleetClock {
    pub(super) fn new(seats: usize) -> Arc<FleetClock> {
        Arc::new(FleetClock {
            state: Mutex::new(ClockState {
                at: vec![Some(0.0); seats],
                released: false,
            }),
            moved: Condvar::new(),
            slack_s: CLOCK_SLACK_S,
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, ClockState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn set(&self, seat: usize, t: Option<f64>) {
        self.lock().at[seat] = t;
        self.moved.notify_all();
    }

    pub(super) fn release(&self) {
        self.lock().released = true;
        self.moved.notify_all();
    }

    /// The slowest flying vehicle's mission time; `None` once all have landed.
    pub(super) fn slowest(&self) -> Option<f64> {
        self.lock().at.iter().flatten().copied().reduce(f64::min)
    }

    /// Waits until `ready` holds of the clock, polling `poll` (the daemon) meanwhile.
    fn wait(
        &self,
        ready: impl Fn(&ClockState) -> bool,
        poll: &mut dyn FnMut() -> Result<(), SitlError>,
    ) -> Result<(), SitlError> {
        let since = Instant::now();
        loop {
            {
                let state = self.lock();
                if ready(&state) {
                    return Ok(());
                }
                let (_guard, _) = self
                    .moved
                    .wait_timeout(state, Duration::from_millis(20))
                    .unwrap_or_else(|p| p.into_inner());
            }
            poll()?;
            if since.elapsed() > CLOCK_TIMEOUT {
                return Err(SitlError::Setup(format!(
                    "fleet: another vehicle did not move for {} s",
                    CLOCK_TIMEOUT.as_secs()
                )));
            }
        }
    }
}

/// One vehicle's place in a fleet mission: its daemon's `fleet.*` and the shared clock.
#[derive(Clone, Debug)]
pub struct Seat {
    pub(super) index: usize,
    pub(super) clock: Arc<FleetClock>,
    pub(super) vehicle_id: u8,
    pub(super) listen: String,
    pub(super) connect: String,
    pub(super) peers: String,
    pub(super) credentials: PathBuf,
}

impl Seat {
    /// Sets the daemon's `fleet.*` for this seat.
    pub fn wire(&self, p: &mut Params) {
        let f = &mut p.fleet;
        f.enabled = true;
        f.vehicle_id = self.vehicle_id;
        f.listen = self.listen.clone();
        f.connect = self.connect.clone();
        f.peers = self.peers.clone();
        f.user = user_of(self.vehicle_id);
        f.credentials_file = self.credentials.display().to_string();
    }

    /// Before the sample at mission time `t_s`: tells the clock, and in lockstep (`wait`)
    /// waits for the vehicles behind. A paced replay keeps to the wall clock instead, but its
    /// time still moves the clock, which the station's off window follows.
    pub fn at(
        &self,
        t_s: f64,
        wait: bool,
        poll: &mut dyn FnMut() -> Result<(), SitlError>,
    ) -> Result<(), SitlError> {
        self.clock.set(self.index, Some(t_s));
        if !wait {
            return Ok(());
        }
        let (me, slack) = (self.index, self.clock.slack_s);
        self.clock.wait(
            |c| {
                c.at.iter()
                    .enumerate()
                    .all(|(i, t)| i == me || t.is_none_or(|t| t >= t_s - slack))
            },
            poll,
        )
    }

    /// This vehicle has published its whole flight.
    pub fn landed(&self) {
        self.clock.set(self.index, None);
    }

    /// Waits until every vehicle has landed and the station has what they announced: the
    /// daemons serve each other (and the station) to the end.
    pub fn wait_for_all(
        &self,
        poll: &mut dyn FnMut() -> Result<(), SitlError>,
    ) -> Result<(), SitlError> {
        self.clock
            .wait(|c| c.released && c.at.iter().all(Option::is_none), poll)
    }
}

/// A seat that ends (even by an error) lands, so that the others do not wait for it.
pub(super) struct Landing(pub(super) Seat);

impl Drop for Landing {
    fn drop(&mut self) {
        self.0.landed();
    }
}

pub(super) fn user_of(id: u8) -> String {
    format!("vehicle{id}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_clock_lets_no_vehicle_run_ahead_of_the_slowest() {
        let clock = FleetClock::new(2);
        let seat = |i| Seat {
            index: i,
            clock: clock.clone(),
            vehicle_id: i as u8 + 1,
            listen: String::new(),
            connect: String::new(),
            peers: String::new(),
            credentials: PathBuf::new(),
        };
        let (a, b) = (seat(0), seat(1));
        let mut ok = || Ok(());
        a.at(0.05, true, &mut ok).unwrap();
        let behind = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(100));
            b.at(0.9, true, &mut || Ok(())).unwrap();
            b.landed();
        });
        let t = Instant::now();
        a.at(1.0, true, &mut ok).unwrap();
        assert!(
            t.elapsed() >= Duration::from_millis(90),
            "waited for vehicle 2"
        );
        behind.join().unwrap();
        a.landed();
        assert_eq!(clock.slowest(), None);
        clock.release();
        a.wait_for_all(&mut ok).unwrap();
    }
}
