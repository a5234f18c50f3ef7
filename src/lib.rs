//! relocd: relocalisation daemon for drone companion computers.
//!
//! The pipeline follows Kuse & Shen, *Learning Whole-Image Descriptors for Real-time Loop
//! Detection and Kidnap Recovery under Large Viewpoint Difference*: whole-image descriptors
//! propose loop candidates, stereo geometry verifies them, and a multi-world pose graph turns
//! verified loops into corrections of the VIO pose sent to the flight controller.
//!
//! The daemon's stages ([`ipc`], [`place`], [`geometry`], [`pose_graph`], [`fc_link`]) are wired
//! by [`daemon`]; the tooling around it ([`sitl`], [`eval`], [`mod@bench`], [`dataset`]) imports the
//! daemon, never the other way round. `docs/architecture.md` tables the layers. Each module has
//! its own typed error.

// Library code reports fallible input as typed errors; tests may unwrap (clippy.toml).
#![warn(clippy::unwrap_used, clippy::expect_used)]

pub mod bench;
pub mod daemon;
pub mod dataset;
pub mod eval;
pub mod fc_link;
pub mod geometry;
pub mod install;
pub mod ipc;
pub mod map_store;
pub mod params;
pub mod place;
pub mod pose_graph;
pub mod record;
pub mod ros2;
pub mod sitl;
pub mod trajectory;
pub mod util;
