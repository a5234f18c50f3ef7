//! Shared helpers of the integration tests.

use std::path::PathBuf;

/// The shared real-data folder: `$RELOCD_SHARED_DATA` if set, else `../shared/data` beside the
/// checkout; `None` (and the caller prints a SKIPPED notice) when it does not exist.
pub fn shared_data() -> Option<PathBuf> {
    let dir = match std::env::var_os("RELOCD_SHARED_DATA") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"),
    };
    dir.is_dir().then_some(dir)
}
