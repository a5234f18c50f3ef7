//! ROS 2 in: the bridge from a ROS 2 VIO (`nav_msgs/Odometry` and stereo `sensor_msgs/Image`)
//! to relocd's iceoryx2 input, run as `relocd bridge ros2`.
//!
//! [`cdr`] reads the wire encoding, [`messages`] the two message types, [`bridge`] decides
//! (sessions, stereo pairs, interpolated poses, keyframes) apart from any transport, and
//! [`dds`] runs it on DDS with RustDDS.

pub mod bridge;
pub mod cdr;
pub mod dds;
pub mod messages;
