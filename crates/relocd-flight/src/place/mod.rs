//! Place recognition: the whole-image descriptor run through ONNX Runtime, and the
//! store-and-compare loop detector that turns descriptors into loop candidates.
//!
//! | file | what it holds |
//! |---|---|
//! | `onnx_runtime.rs` | finding and starting ONNX Runtime; single-input f32 models |
//! | `descriptor.rs` | a keyframe image to a unit-length descriptor |
//! | `detector.rs` | the descriptor index and the loop detector with its consistency rule |
//! | `coverage.rs` | which views the map holds: the admission and compaction rule (#39) |

pub mod coverage;
pub mod descriptor;
pub mod detector;
pub mod onnx_runtime;
