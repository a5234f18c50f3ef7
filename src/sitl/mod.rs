//! Software-in-the-loop: mission files, the flight trajectory and the synthetic stereo
//! renderer that writes EuRoC-layout sequences.

pub mod flight;
pub mod mission;
pub mod render;
