//! Small helpers that more than one layer needs. Only what is truly shared lives here; each
//! helper exists once.

pub mod image;
pub mod plot;
pub mod pose;
pub mod process;
pub mod rng;
pub mod stats;
pub mod text_file;
