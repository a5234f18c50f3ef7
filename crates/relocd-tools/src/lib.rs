//! relocd's tooling: what the `relocd` binary offers around the daemon. SITL replay through a
//! real daemon process ([`sitl`]), evaluations against ground truth ([`eval`]), benchmarks that
//! print their figures ([`mod@bench`]), EuRoC datasets ([`dataset`]), and the image reading
//! and plots they share ([`image`], [`plot`]). None of it flies: `relocd-flight` does not depend
//! on this crate.

// Library code reports fallible input as typed errors; tests may unwrap (clippy.toml).
#![warn(clippy::unwrap_used, clippy::expect_used)]

pub mod bench;
pub mod dataset;
pub mod eval;
pub mod image;
pub mod plot;
pub mod sitl;
