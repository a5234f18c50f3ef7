//! `relocd params`: check, list and print parameter files.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use relocd::params::{PARAMS, Params, ParamsError};

#[derive(Subcommand)]
pub enum ParamsAction {
    /// Validate a parameters file; every problem is reported with its key path.
    Check { file: PathBuf },
    /// Print every parameter with its value, unit and range (defaults, or those of --file).
    List {
        #[arg(long)]
        file: Option<PathBuf>,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Print the documented default parameters file (what params/default.yaml holds).
    Default,
}

pub fn command(action: ParamsAction) -> anyhow::Result<ExitCode> {
    match action {
        ParamsAction::Check { file } => match Params::load(&file) {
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
        },
        ParamsAction::List { file, json } => {
            let params = match &file {
                Some(f) => Params::load(f).with_context(|| "loading parameters for listing")?,
                None => Params::default(),
            };
            if json {
                let rows: serde_json::Map<String, serde_json::Value> = PARAMS
                    .iter()
                    .map(|p| {
                        let value = params
                            .get(p.path)
                            .map(|v| v.to_string())
                            .unwrap_or_default();
                        (
                            p.path.to_string(),
                            serde_json::json!({
                                "value": value, "unit": p.unit, "range": p.kind.range_text(),
                                "mav_id": p.mav_id, "live": p.live,
                            }),
                        )
                    })
                    .collect();
                println!("{}", serde_json::Value::Object(rows));
            } else {
                println!(
                    "{:<32} {:<16} {:<40} {:<18} range",
                    "name", "mavlink id", "value", "unit"
                );
                for p in PARAMS {
                    let value = params
                        .get(p.path)
                        .map(|v| v.to_string())
                        .unwrap_or_default();
                    println!(
                        "{:<32} {:<16} {:<40} {:<18} {}",
                        p.path,
                        p.mav_id.unwrap_or("-"),
                        value,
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
