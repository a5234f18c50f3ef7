//! ROS 2 messages as they travel: [`cdr`] reads and writes the wire encoding (bounded, for
//! untrusted input), [`messages`] the two message types the bridge takes in
//! (`nav_msgs/Odometry`, `sensor_msgs/Image`).

pub mod cdr;
pub mod messages;
