//! The flight-controller link's protocol, apart from the link task that runs it
//! (`relocd_flight::fc_link`): what the fuzz targets reach without OpenCV or ONNX Runtime.
//!
//! | file | part |
//! |---|---|
//! | `wire.rs` | framing (resynchronising), encoding |
//! | `signing.rs` | MAVLink 2 signing: key file, signatures, replay and stale-stream checks |
//! | `params_protocol.rs` | PARAM_* messages to and from the parameter table |
//! | `frames.rs` | ENU/FLU to NED/FRD |

pub mod frames;
pub mod params_protocol;
pub mod signing;
pub mod wire;
