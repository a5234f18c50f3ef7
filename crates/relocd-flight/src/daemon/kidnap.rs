//! Kidnap detection on the VIO path: a collapse of the tracked features held for
//! `vio.kidnap_hold_s`, or a new VIO session id, starts a new world; the world tracker decides
//! which world the samples and keyframes that follow belong to.

use crate::pose_graph::worlds::{NewWorldCause, WorldId};
use relocd_core::params::VioParams;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum KidnapError {
    #[error("VIO sample time went backwards: {t_ns} ns after {last_ns} ns")]
    TimeBackwards { t_ns: i64, last_ns: i64 },
}

/// Whether the VIO can currently be trusted, as the heartbeat reports it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrackingState {
    Tracking,
    /// Features collapsed; no pose from now on can be tied to any earlier frame until the
    /// features come back (in a new world).
    Kidnapped,
}

/// What a VIO sample changed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum KidnapSignal {
    /// Start a new world for the keyframes that follow.
    NewWorld { t_ns: i64, cause: NewWorldCause },
    /// Tracked features are back above the threshold after a collapse.
    Recovered { t_ns: i64 },
}

/// Watches the tracked-feature count and session id of the VIO samples.
#[derive(Clone, Debug)]
pub struct KidnapDetector {
    min_features: u32,
    hold_ns: i64,
    session: Option<u64>,
    low_since_ns: Option<i64>,
    last_t_ns: Option<i64>,
    state: TrackingState,
}

impl KidnapDetector {
    /// Thresholds from `vio.kidnap_min_feat` (features) and `vio.kidnap_hold_s` (s).
    pub fn new(params: &VioParams) -> Self {
        Self {
            min_features: params.kidnap_min_feat,
            hold_ns: (params.kidnap_hold_s * 1e9).round() as i64,
            session: None,
            low_since_ns: None,
            last_t_ns: None,
            state: TrackingState::Tracking,
        }
    }

    pub fn state(&self) -> TrackingState {
        self.state
    }

    /// Feeds one VIO sample (time in ns, VIO session id, tracked-feature count).
    pub fn update(
        &mut self,
        t_ns: i64,
        session: u64,
        features: u32,
    ) -> Result<Option<KidnapSignal>, KidnapError> {
        // A re-initialised VIO may restart its clock: time only has to increase within a session.
        if let Some(last_ns) = self.last_t_ns
            && t_ns < last_ns
            && self.session == Some(session)
        {
            return Err(KidnapError::TimeBackwards { t_ns, last_ns });
        }
        self.last_t_ns = Some(t_ns);
        let previous = self.session.replace(session);
        if let Some(from) = previous
            && from != session
        {
            // A re-initialised VIO runs in a fresh frame: a new world, tracking as its features
            // say (a re-initialisation while still blind stays kidnapped until they recover,
            // without starting yet another world).
            self.low_since_ns = None;
            self.state = if features >= self.min_features {
                TrackingState::Tracking
            } else {
                TrackingState::Kidnapped
            };
            return Ok(Some(KidnapSignal::NewWorld {
                t_ns,
                cause: NewWorldCause::SessionChange { from, to: session },
            }));
        }
        if features >= self.min_features {
            self.low_since_ns = None;
            if self.state == TrackingState::Kidnapped {
                self.state = TrackingState::Tracking;
                return Ok(Some(KidnapSignal::Recovered { t_ns }));
            }
            return Ok(None);
        }
        let since = *self.low_since_ns.get_or_insert(t_ns);
        if self.state == TrackingState::Tracking && t_ns - since >= self.hold_ns {
            self.state = TrackingState::Kidnapped;
            return Ok(Some(KidnapSignal::NewWorld {
                t_ns,
                cause: NewWorldCause::FeatureCollapse {
                    features,
                    below_for_s: (t_ns - since) as f64 * 1e-9,
                },
            }));
        }
        Ok(None)
    }
}

/// Which world the VIO samples and keyframes belong to. A world started by a feature collapse
/// is blind; the VIO's re-initialisation that follows is adopted into it rather than starting
/// yet another world, as long as it has no keyframes.
#[derive(Default)]
pub(super) struct WorldTracker {
    pub(super) current: Option<WorldId>,
    /// The run's first world: a prior map's worlds come before it.
    first: u32,
    blind: bool,
    pub(super) has_keyframes: bool,
}

impl WorldTracker {
    /// A tracker whose first world is `first` (the worlds before it belong to a loaded map).
    pub(super) fn starting_at(first: u32) -> Self {
        WorldTracker {
            first,
            ..WorldTracker::default()
        }
    }

    /// Applies a new-world signal; returns the world to announce when one starts.
    pub(super) fn start(&mut self, cause: NewWorldCause) -> Option<WorldId> {
        if matches!(cause, NewWorldCause::SessionChange { .. }) && self.blind && !self.has_keyframes
        {
            self.blind = false;
            return None;
        }
        let next = WorldId(self.current.map_or(self.first, |w| w.0 + 1));
        self.current = Some(next);
        self.blind = matches!(cause, NewWorldCause::FeatureCollapse { .. });
        self.has_keyframes = false;
        Some(next)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn after_a_prior_map_the_first_world_is_numbered_after_the_maps() {
        let mut w = WorldTracker::starting_at(3);
        assert_eq!(w.start(NewWorldCause::Start), Some(WorldId(3)));
        w.has_keyframes = true;
        let cause = NewWorldCause::SessionChange { from: 1, to: 2 };
        assert_eq!(w.start(cause), Some(WorldId(4)));
    }

    #[test]
    fn a_reinitialisation_after_a_collapse_stays_in_the_blind_world() {
        let mut w = WorldTracker::default();
        assert_eq!(w.start(NewWorldCause::Start), Some(WorldId(0)));
        w.has_keyframes = true;
        let collapse = NewWorldCause::FeatureCollapse {
            features: 0,
            below_for_s: 0.5,
        };
        let reinit = NewWorldCause::SessionChange { from: 1, to: 2 };
        assert_eq!(w.start(collapse), Some(WorldId(1)));
        assert_eq!(w.start(reinit), None, "adopted by the blind world");
        w.has_keyframes = true;
        // A re-initialisation with no collapse before it is a world of its own.
        assert_eq!(w.start(reinit), Some(WorldId(2)));
    }

    #[test]
    fn detector_needs_the_hold_time_and_sees_session_changes() {
        let params = VioParams {
            kidnap_min_feat: 10,
            kidnap_hold_s: 0.5,
            ..VioParams::default()
        };
        let mut d = KidnapDetector::new(&params);
        let ms = 1_000_000;
        assert_eq!(d.update(0, 7, 100), Ok(None));
        assert_eq!(d.update(100 * ms, 7, 3), Ok(None));
        assert_eq!(d.update(400 * ms, 7, 3), Ok(None));
        assert!(matches!(
            d.update(600 * ms, 7, 2),
            Ok(Some(KidnapSignal::NewWorld {
                cause: NewWorldCause::FeatureCollapse { .. },
                ..
            }))
        ));
        assert_eq!(d.state(), TrackingState::Kidnapped);
        assert_eq!(d.update(700 * ms, 7, 1), Ok(None));
        assert!(matches!(
            d.update(800 * ms, 7, 50),
            Ok(Some(KidnapSignal::Recovered { .. }))
        ));
        assert!(matches!(
            d.update(900 * ms, 8, 50),
            Ok(Some(KidnapSignal::NewWorld {
                cause: NewWorldCause::SessionChange { from: 7, to: 8 },
                ..
            }))
        ));
        assert!(d.update(850 * ms, 8, 50).is_err());
        // Re-initialised while still blind: one new world, kidnapped until features return.
        assert!(matches!(
            d.update(1000 * ms, 9, 0),
            Ok(Some(KidnapSignal::NewWorld { .. }))
        ));
        assert_eq!(d.state(), TrackingState::Kidnapped);
        assert_eq!(d.update(2000 * ms, 9, 0), Ok(None));
        assert!(matches!(
            d.update(2100 * ms, 9, 40),
            Ok(Some(KidnapSignal::Recovered { .. }))
        ));
    }
}
