//! `relocd params`: check, list and print parameter files.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use relocd_core::params::overrides::{self, Overrides};
use relocd_core::params::{PARAMS, Params, ParamsError, entries_from_yaml_str};

#[derive(Subcommand)]
pub enum ParamsAction {
    /// Validate a parameters file (default: the one `relocd run` reads); every problem is
    /// reported with its key path.
    Check { file: Option<PathBuf> },
    /// Print every parameter with its value, where the value comes from (default, the file, or
    /// a ground station's override in the state folder), unit, range, and whether a change
    /// takes effect live or at restart.
    List {
        #[arg(long)]
        file: Option<PathBuf>,
        /// State folder whose ground-station overrides to layer over --file (as `relocd run
        /// --state-dir`); without it, overrides are not shown.
        #[arg(long)]
        state_dir: Option<PathBuf>,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Print the documented default parameters file (what params/default.yaml holds).
    Default,
}

pub fn command(action: ParamsAction) -> anyhow::Result<ExitCode> {
    match action {
        ParamsAction::Check { file } => {
            let file = super::params_file(file);
            check(&file)
        }
        ParamsAction::List {
            file,
            state_dir,
            json,
        } => {
            let mut params = Params::default();
            let mut from_file = std::collections::HashSet::new();
            if let Some(f) = &file {
                let name = f.display().to_string();
                let text = relocd_core::util::text_file::read_text(
                    f,
                    relocd_core::util::text_file::CONFIG_MAX_BYTES,
                )
                .with_context(|| format!("reading parameters {name}"))?;
                let entries = entries_from_yaml_str(&text, &name)?;
                params.apply(&entries, &name)?;
                from_file.extend(entries.iter().map(|e| e.info.path));
            }
            let overrides = match &state_dir {
                Some(d) => {
                    let o = overrides::file_in(d);
                    let loaded = Overrides::load(&o)?;
                    params.apply(&loaded.entries(), &o.display().to_string())?;
                    loaded
                }
                None => Overrides::default(),
            };
            let source = |path: &str| {
                if overrides.contains(path) {
                    "ground station"
                } else if from_file.contains(path) {
                    "file"
                } else {
                    "default"
                }
            };
            let value_of = |path: &str| params.get(path).map(|v| v.to_string()).unwrap_or_default();
            if json {
                let rows: serde_json::Map<String, serde_json::Value> = PARAMS
                    .iter()
                    .map(|p| {
                        (
                            p.path.to_string(),
                            serde_json::json!({
                                "value": value_of(p.path), "source": source(p.path),
                                "unit": p.unit, "range": p.kind.range_text(),
                                "mav_id": p.mav_id, "live": p.live,
                            }),
                        )
                    })
                    .collect();
                println!("{}", serde_json::Value::Object(rows));
            } else {
                println!(
                    "{:<34} {:<16} {:<32} {:<15} {:<8} {:<18} range",
                    "name", "mavlink id", "value", "source", "applies", "unit"
                );
                for p in PARAMS {
                    println!(
                        "{:<34} {:<16} {:<32} {:<15} {:<8} {:<18} {}",
                        p.path,
                        p.mav_id.unwrap_or("-"),
                        value_of(p.path),
                        source(p.path),
                        if p.live { "live" } else { "restart" },
                        p.unit,
                        p.kind.range_text()
                    );
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        ParamsAction::Default => {
            print!("{}", Params::default().to_documented_yaml());
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// `relocd params check`: every problem of `file`, each with its key path.
fn check(file: &std::path::Path) -> anyhow::Result<ExitCode> {
    match Params::load(file) {
        Ok(_) => {
            println!("{}: ok ({} parameters)", file.display(), PARAMS.len());
            Ok(ExitCode::SUCCESS)
        }
        Err(ParamsError::Invalid { file, problems }) => {
            for p in &problems {
                eprintln!("{file}: {p}");
            }
            eprintln!("{file}: {} problem(s)", problems.len());
            Ok(ExitCode::FAILURE)
        }
        Err(e) => Err(e.into()),
    }
}
