//! Software-in-the-loop: missions, the synthetic sequence renderer, the simulated VIO, the
//! replay through the real daemon and its report, and the viewpoint sweep built on them.

pub mod bag;
pub mod flight;
pub mod mission;
pub mod recording;
pub mod render;
pub mod replay;
pub mod report;
mod rig;
pub mod ros2_replay;
pub mod tlog;
pub mod viewpoint;
pub mod vio_sim;
