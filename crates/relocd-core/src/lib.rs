//! relocd's core: what every layer shares and what crosses a trust boundary, with no OpenCV,
//! ONNX Runtime, SQLite or DDS, so that the fuzz targets and the tools build it alone.
//!
//! The parameter table ([`params`]), the iceoryx2 message contract and its validator ([`ipc`]),
//! the flight-controller protocol ([`fc_protocol`]: MAVLink framing, signing, the parameter
//! protocol, NED/FRD frames), the fleet's records over Zenoh ([`fleet`]), the ROS 2 wire
//! format ([`ros2_msg`]), the schemas of a flight recording ([`recorded`]), the SITL mission
//! schema ([`mission`]), trajectories ([`trajectory`]), where relocd's own files are
//! ([`install`]) and small helpers ([`util`]).
//! `docs/architecture.md` tables the layers.

// Library code reports fallible input as typed errors; tests may unwrap (clippy.toml).
#![warn(clippy::unwrap_used, clippy::expect_used)]

pub mod fc_protocol;
pub mod fleet;
pub mod install;
pub mod ipc;
pub mod mission;
pub mod params;
pub mod recorded;
pub mod ros2_msg;
pub mod trajectory;
pub mod util;
