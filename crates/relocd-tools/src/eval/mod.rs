//! The evaluations `relocd eval` runs: accuracy figures against ground truth. None of this is
//! part of the daemon.
//!
//! | file | evaluation |
//! |---|---|
//! | `place.rs` | place recognition: VPR recall and PR-AUC, the VPR set as a flight, EuRoC loops |
//! | `relpose.rs` | loop-pair geometry against ground truth, false accepts over negatives |

pub mod place;
pub mod relpose;
