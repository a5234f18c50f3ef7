//! Helpers shared by the integration tests.

use std::path::PathBuf;

/// The shared real-data folder: `$RELOCD_SHARED_DATA` if set, else `../shared/data` beside the
/// checkout; `None` (tests then print a skip notice) when it does not exist.
pub fn shared_data() -> Option<PathBuf> {
    let dir = std::env::var_os("RELOCD_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    dir.is_dir().then_some(dir)
}
