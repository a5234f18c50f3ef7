//! Reading camera images from files.

use std::path::{Path, PathBuf};

use opencv::core::{CV_8UC1, Mat};
use opencv::imgcodecs;
use opencv::prelude::*;

#[derive(Debug, thiserror::Error)]
#[error("{}: cannot decode as an image (missing, corrupt or not an image)", file.display())]
pub struct ImageError {
    pub file: PathBuf,
    #[source]
    pub source: Option<opencv::Error>,
}

/// A grey image, row-major without padding.
#[derive(Clone, Debug)]
pub struct Mono8 {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// Reads an image file (PNG, JPEG, ...) as 8-bit grey.
pub fn read_mono8(path: &Path) -> Result<Mono8, ImageError> {
    let bad = |source: Option<opencv::Error>| ImageError {
        file: path.to_path_buf(),
        source,
    };
    let m: Mat = imgcodecs::imread(&*path.to_string_lossy(), imgcodecs::IMREAD_GRAYSCALE)
        .map_err(|e| bad(Some(e)))?;
    if m.empty() || m.typ() != CV_8UC1 {
        return Err(bad(None));
    }
    let m = if m.is_continuous() {
        m
    } else {
        m.try_clone().map_err(|e| bad(Some(e)))?
    };
    let data = m.data_bytes().map_err(|e| bad(Some(e)))?.to_vec();
    Ok(Mono8 {
        width: m.cols() as u32,
        height: m.rows() as u32,
        data,
    })
}
