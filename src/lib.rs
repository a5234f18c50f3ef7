//! relocd: relocalisation daemon for drone companion computers.
//!
//! The pipeline follows Kuse & Shen, *Learning Whole-Image Descriptors for Real-time Loop
//! Detection and Kidnap Recovery under Large Viewpoint Difference*: whole-image descriptors
//! propose loop candidates, stereo geometry verifies them, and a multi-world pose graph turns
//! verified loops into corrections of the VIO pose sent to the flight controller.
//!
//! One module per pipeline stage; each has its own typed error.

pub mod bench_io;
pub mod calibration;
pub mod dataset;
pub mod descriptor;
pub mod fc_link;
pub mod geometry;
pub mod ipc;
pub mod keyframe_stages;
pub mod metrics;
pub mod onnx_runtime;
pub mod params;
pub mod pipeline;
pub mod place_eval;
pub mod place_recognition;
pub mod pose_graph;
pub mod sitl;
pub mod trajectory;
pub mod worlds;
