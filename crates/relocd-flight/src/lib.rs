//! relocd's flight code: the daemon's stages and the wiring that runs them.
//!
//! The pipeline follows Kuse & Shen, *Learning Whole-Image Descriptors for Real-time Loop
//! Detection and Kidnap Recovery under Large Viewpoint Difference*: whole-image descriptors
//! propose loop candidates ([`place`]), stereo geometry verifies them ([`geometry`]), and a
//! multi-world pose graph ([`pose_graph`]) turns verified loops into corrections of the VIO pose
//! sent to the flight controller ([`fc_link`]). [`daemon`] wires them; [`map_store`] keeps maps
//! across flights, [`fleet`] shares keyframes between vehicles over Zenoh, [`record`] writes
//! flight recordings, [`ros2`] bridges a ROS 2 VIO in.
//!
//! This crate builds on `relocd-core` and cannot name the tooling (`relocd-tools`): it is not
//! a dependency. `docs/architecture.md` tables the layers. Each module has its own typed error.

// Library code reports fallible input as typed errors; tests may unwrap (clippy.toml).
#![warn(clippy::unwrap_used, clippy::expect_used)]

pub mod daemon;
pub mod fc_link;
pub mod fleet;
pub mod geometry;
pub mod map_store;
pub mod place;
pub mod pose_graph;
pub mod record;
pub mod ros2;
