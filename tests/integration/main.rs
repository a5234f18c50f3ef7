//! relocd's integration tests, one binary: each module was once a test binary of its own.
//! Real parts throughout (ONNX Runtime, OpenCV, iceoryx2 between processes, pymavlink peers);
//! tests that need `../shared/data` print a SKIPPED line without it.

mod common;
mod geometry_support;

mod autopilot_model;
mod bridge_ros2;
mod cli_place;
mod daemon_io;
mod descriptor;
mod eval_loops;
mod fleet;
mod geometry;
mod geometry_calibration;
mod geometry_gms;
mod layout;
mod link_burst;
mod link_security;
mod map_cli;
mod map_crash;
mod map_growth;
mod model_graph;
mod model_train;
mod package;
mod params_cli;
mod place_recognition;
mod recording;
mod sitl_e2e;
mod smoke_ipc;
mod smoke_mavlink;
mod smoke_onnx;
mod smoke_opencv;
mod synthetic;
mod systemd_notify;
mod viewpoint;
mod vpr_flight;
mod worlds_euroc;
mod worlds_graph;
