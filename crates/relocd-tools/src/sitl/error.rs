//! The SITL's one error type: each stage's own error as its source, and the file or process
//! it concerns.

use std::path::{Path, PathBuf};

use super::render::RenderError;
use super::tlog::TlogError;
use crate::dataset::DatasetError;
use crate::image::ImageError;
use crate::plot::PlotError;
use relocd_core::ipc::IpcError;
use relocd_core::trajectory::TrajectoryError;
use relocd_flight::geometry::calibration::CalibrationError;

#[derive(Debug, thiserror::Error)]
pub enum SitlError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Render(#[from] RenderError),
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    #[error(transparent)]
    Tlog(#[from] TlogError),
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error(transparent)]
    Mission(#[from] relocd_core::mission::MissionError),
    #[error("{what} {path}: {source}")]
    Io {
        what: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("mission parameters: {0}")]
    Params(String),
    #[error("{0}")]
    Setup(String),
    #[error("no free UDP port on 127.0.0.1")]
    NoUdpPort(#[source] std::io::Error),
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("the daemon {0}; see daemon.log in the output folder")]
    Daemon(String),
    #[error("describing {path}: {source}")]
    Describe {
        path: PathBuf,
        source: relocd_flight::place::descriptor::DescriptorError,
    },
    #[error("reading {path}: {source}")]
    OpenCv {
        path: PathBuf,
        source: opencv::Error,
    },
}

pub(super) fn io<'a>(
    what: &'static str,
    path: &'a Path,
) -> impl Fn(std::io::Error) -> SitlError + 'a {
    move |source| SitlError::Io {
        what,
        path: path.to_path_buf(),
        source,
    }
}
