//! The subcommands of the `relocd` binary, one module each, and what they share.

pub mod bench;
pub mod eval;
pub mod map;
pub mod model;
pub mod params;
pub mod run;
pub mod sitl;

use std::path::PathBuf;

use anyhow::Context;
use relocd::params::Params;
use relocd::place::onnx_runtime::project_dir;

pub fn load_params(file: &Option<PathBuf>) -> anyhow::Result<Params> {
    match file {
        Some(f) => Params::load(f).with_context(|| format!("loading parameters {}", f.display())),
        None => Ok(Params::default()),
    }
}

/// The daemon's state folder (ground-station overrides, signing timestamp): `--state-dir`,
/// else systemd's `$STATE_DIRECTORY`, else `$XDG_STATE_HOME/relocd`, else
/// `~/.local/state/relocd`.
pub fn state_dir(given: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    if let Some(d) = given {
        return Ok(d);
    }
    let env = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    if let Some(d) = std::env::var("STATE_DIRECTORY")
        .ok()
        .and_then(|v| v.split(':').next().map(PathBuf::from))
        .filter(|d| !d.as_os_str().is_empty())
    {
        return Ok(d);
    }
    if let Some(d) = env("XDG_STATE_HOME") {
        return Ok(d.join("relocd"));
    }
    env("HOME")
        .map(|h| h.join(".local/state/relocd"))
        .ok_or_else(|| anyhow::anyhow!("no state folder: pass --state-dir (HOME is not set)"))
}

/// Paths given on the command line relative to the project directory, like parameter paths.
pub fn in_project(p: &std::path::Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        project_dir().join(p)
    }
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
