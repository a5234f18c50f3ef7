//! ROS 2 in: the bridge from a ROS 2 VIO (`nav_msgs/Odometry` and stereo `sensor_msgs/Image`)
//! to relocd's iceoryx2 input, run as `relocd bridge ros2`.
//!
//! [`bridge`] decides (sessions, stereo pairs, interpolated poses, keyframes) apart from any
//! transport, and [`dds`] runs it on DDS with RustDDS. The wire encoding and the two message
//! types are in [`relocd_core::ros2_msg`].

pub mod bridge;
pub mod dds;
