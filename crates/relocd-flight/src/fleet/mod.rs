//! The fleet link (`fleet.*`, docs/fleet.md): vehicles that relocalize in each other's
//! keyframes, over Zenoh.
//!
//! A vehicle announces every keyframe its map stores (ids, world, pose in its output frame and
//! an f16 descriptor, about 1.1 kB) and every loop it verifies, and serves each keyframe's ORB
//! features on request. A peer's keyframe becomes a relocalization candidate like one of a
//! prior map: it enters the loop detector, and the pose graph as a keyframe of a world kept
//! for that peer's frame ([`crate::pose_graph::FleetAnchors`]). A candidate's features are
//! fetched only when it is checked, within `fleet.feature_requests_per_s`; the join rule is the
//! one of this vehicle's own worlds.
//!
//! | file | what it holds |
//! |---|---|
//! | `link.rs` | [`FleetLink`]: the Zenoh session, what it announces and serves, what it takes in |
//! | `accept.rs` | what a received record must pass: the sender, its frame's place, the budget |
//! | `station.rs` | `relocd station`: the fleet's keyframes and loops joined into one map file |

mod accept;
mod link;
pub mod station;

pub use accept::{FleetCounts, RequestBudget};
pub use link::{FleetLink, PeerEnds, PeerKeyframe};

use relocd_core::fleet::KeyframeIdentity;

/// Graph and detector ids of peers' keyframes carry this bit (apart from live keyframes' `seq`
/// and the prior map's ids), then the vehicle above bit 44 and its keyframe id below.
const PEER_ID_BIT: u64 = 1 << 61;

/// The graph id of a peer's keyframe.
pub fn peer_graph_id(k: KeyframeIdentity) -> u64 {
    PEER_ID_BIT | (u64::from(k.vehicle) << 44) | k.keyframe
}

/// The fleet identity of a peer keyframe's graph id, if it is one.
pub fn peer_of_graph_id(id: u64) -> Option<KeyframeIdentity> {
    (id & PEER_ID_BIT != 0 && id & (1 << 62) == 0).then_some(KeyframeIdentity {
        vehicle: ((id >> 44) & 0xffff) as u16,
        keyframe: id & ((1 << 44) - 1),
    })
}

#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    #[error("fleet.{field}: {why}")]
    Params { field: &'static str, why: String },
    #[error("fleet.credentials_file {path}: {why}")]
    Credentials { path: String, why: String },
    #[error("Zenoh: {0}")]
    Zenoh(String),
    #[error("features of {vehicle}/{keyframe}: {why}")]
    Fetch {
        vehicle: u16,
        keyframe: u64,
        why: String,
    },
}

impl FleetError {
    fn zenoh(e: impl std::fmt::Display) -> FleetError {
        FleetError::Zenoh(e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peer_ids_stay_apart_from_live_and_map_ids() {
        let k = KeyframeIdentity {
            vehicle: 300,
            keyframe: (1 << 44) - 1,
        };
        let id = peer_graph_id(k);
        assert_eq!(peer_of_graph_id(id), Some(k));
        assert_eq!(peer_of_graph_id(12), None);
        assert_eq!(
            peer_of_graph_id(crate::daemon::map::prior_graph_id(5)),
            None
        );
        assert!(id & (1 << 62) == 0);
    }
}
