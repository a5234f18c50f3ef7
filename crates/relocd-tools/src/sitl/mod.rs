//! Software-in-the-loop: a mission (its schema is `relocd_core::mission`) replayed through a
//! real daemon process, with a PX4 autopilot model (or a flight-controller stand-in), and its
//! report.
//!
//! | file | part |
//! |---|---|
//! | `sequence.rs` | the mission's stereo sequence (recorded, or rendered and cached) and its VIO |
//! | `render.rs`, `flight.rs`, `vio_sim.rs` | the synthetic room, the flown trajectory, the simulated VIO |
//! | `harness.rs` | the processes: stand-in and daemon, the daemon's progress, timeouts |
//! | `autopilot/` | the PX4 model (its receiver, timesync and EKF2) and the ArduPilot reading |
//! | `replay.rs` | a mission over iceoryx2, deterministic (lockstep) or in real time |
//! | `ros2_replay.rs` | a mission as ROS 2 messages through `relocd bridge ros2` |
//! | `rig.rs` | a daemon fed in lockstep from a file: bags (`bag.rs`) and recordings (`recording.rs`) |
//! | `tlog.rs`, `report.rs` | what the stand-in received, and the report against the truth |
//! | `growth.rs`, `admission.rs` | the report's map-growth and CPU figures; `relocd eval admission` |
//! | `viewpoint.rs` | the viewpoint sweep (`relocd eval viewpoint`) |
//! | `fleet.rs`, `fleet_clock.rs` | a fleet mission: vehicles at once over Zenoh, on one mission clock, and their report |
//! | `error.rs` | the SITL's error type |

pub mod admission;
pub mod autopilot;
pub mod bag;
pub mod error;
pub mod fleet;
pub mod fleet_clock;
pub mod flight;
pub mod growth;
pub mod harness;
pub mod recording;
pub mod render;
pub mod replay;
pub mod report;
mod rig;
pub mod ros2_replay;
pub mod sequence;
pub mod tlog;
pub mod viewpoint;
pub mod vio_sim;
