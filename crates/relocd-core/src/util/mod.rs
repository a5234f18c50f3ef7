//! Small helpers that more than one layer needs. Only what is truly shared lives here; each
//! helper exists once. (Image reading and plots, which need OpenCV, are the tooling's:
//! `relocd_tools::image`, `relocd_tools::plot`.)

pub mod pose;
pub mod process;
pub mod rng;
pub mod stats;
pub mod text_file;
