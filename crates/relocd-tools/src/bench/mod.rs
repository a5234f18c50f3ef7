//! The benchmarks `relocd bench` runs. Each prints its figures; none is part of the daemon.
//!
//! | file | benchmark |
//! |---|---|
//! | `bridge.rs` | ROS 2 odometry through `relocd bridge ros2` to its iceoryx2 VIO sample |
//! | `io.rs` | VIO sample over iceoryx2 to its MAVLink pose on a UDP peer |
//! | `memory.rs` | resident memory of the keyframe stores after a long flight |
//! | `map.rs` | map file: writing it, and loading a large one as a daemon does at start-up |
//! | `graph.rs` | pose-graph update time with many worlds and keyframes |
//! | `place.rs` | descriptor networks per frame; descriptor index per query |
//! | `relpose.rs` | loop-pair geometry per stage; one keyframe's work (`relocd bench keyframe`) |
//! | `kernels.rs` | the OpenCV kernels under a keyframe's features, each timed alone |

pub mod bridge;
pub mod graph;
pub mod io;
pub mod kernels;
pub mod map;
pub mod memory;
pub mod place;
pub mod relpose;
