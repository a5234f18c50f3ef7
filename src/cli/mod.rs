//! The subcommands of the `relocd` binary, one module each, and what they share.

pub mod bench;
pub mod bridge;
pub mod eval;
pub mod map;
pub mod model;
pub mod params;
pub mod run;
pub mod sitl;
pub mod station;

use std::path::PathBuf;

use anyhow::Context;
use relocd_core::install::layout;
use relocd_core::params::Params;
use relocd_tools::sitl::harness::{Autopilot, ReplayInput, ReplayOptions};

pub fn load_params(file: &Option<PathBuf>) -> anyhow::Result<Params> {
    match file {
        Some(f) => Params::load(f).with_context(|| format!("loading parameters {}", f.display())),
        None => Ok(Params::default()),
    }
}

/// The daemon's state folder (ground-station overrides, signing timestamp, maps) and why it is
/// that one: `--state-dir`, else systemd's `$STATE_DIRECTORY`, else the layout's
/// (`$RELOCD_STATE_DIR`; `$XDG_STATE_HOME/relocd` or `~/.local/state/relocd` in a checkout;
/// `/var/lib/relocd` installed).
pub fn state_dir(given: Option<PathBuf>) -> (PathBuf, String) {
    if let Some(d) = given {
        return (d, "--state-dir".to_string());
    }
    if let Some(d) = std::env::var("STATE_DIRECTORY")
        .ok()
        .and_then(|v| v.split(':').next().map(PathBuf::from))
        .filter(|d| !d.as_os_str().is_empty())
    {
        return (d, "$STATE_DIRECTORY (systemd)".to_string());
    }
    let (d, origin) = &layout().state_dir;
    (d.clone(), origin.to_string())
}

/// How a replay reaches the daemon (this binary) and the flight controller: the PX4 model, or
/// the stand-in of this layout (`relocd_core::install`).
pub fn replay_options(
    out: PathBuf,
    realtime: bool,
    input: ReplayInput,
    autopilot: Autopilot,
) -> anyhow::Result<ReplayOptions> {
    Ok(ReplayOptions {
        out,
        realtime,
        input,
        autopilot,
        daemon_bin: std::env::current_exe().context("finding the relocd binary")?,
        python: layout().python.0.clone(),
        standin: layout().standin_script.0.clone(),
        record: None,
        fleet: None,
    })
}

/// The parameters file named on the command line, else this layout's default one.
pub fn params_file(given: Option<PathBuf>) -> PathBuf {
    given.unwrap_or_else(|| layout().default_params.0.clone())
}

/// The machine a figure was measured on, printed beside it.
pub fn machine() -> String {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(0);
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".to_string());
    format!("{cpu}, {cores} cores")
}
