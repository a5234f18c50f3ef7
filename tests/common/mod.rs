//! Helpers shared by the integration tests.

use std::path::PathBuf;

/// The real data folder: `$RELOCD_SHARED_DATA` if set, else `<CARGO_MANIFEST_DIR>/../shared/data`;
/// `None` when it does not exist (the caller prints a SKIPPED notice).
pub fn shared_data() -> Option<PathBuf> {
    let dir = std::env::var_os("RELOCD_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    dir.is_dir().then_some(dir)
}
