//! The `relocd` command line: the daemon, the SITL replay, evaluation, benchmarks, model tooling
//! and parameter files. Errors from the library are reported here with context.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use relocd::params::{PARAMS, Params, ParamsError};

#[derive(Parser)]
#[command(
    name = "relocd",
    version,
    about = "Relocalisation daemon for drone companion computers"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Benchmarks that print figures.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
    /// Parameter files: check, list, print defaults.
    Params {
        #[command(subcommand)]
        action: ParamsAction,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Pose graph update time on a scripted multi-world run (one loop added, graph re-solved).
    Graph {
        #[arg(long, default_value_t = 50)]
        worlds: usize,
        #[arg(long, default_value_t = 20_000)]
        keyframes: usize,
        /// Loops in the graph before the timed updates.
        #[arg(long, default_value_t = 400)]
        loops: usize,
        #[arg(long, default_value_t = 50)]
        updates: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Parameters file (pose_graph section used); defaults otherwise.
        #[arg(long)]
        params: Option<PathBuf>,
        /// Print one JSON object as the last line.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum ParamsAction {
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

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match dispatch(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn dispatch(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Params { action } => params_command(action),
        Command::Bench { what } => bench_command(what),
    }
}

fn bench_command(what: BenchWhat) -> anyhow::Result<ExitCode> {
    match what {
        BenchWhat::Graph {
            worlds,
            keyframes,
            loops,
            updates,
            seed,
            params,
            json,
        } => {
            let params = match &params {
                Some(f) => Params::load(f).with_context(|| "loading parameters for the bench")?,
                None => Params::default(),
            };
            let config = relocd::pose_graph::GraphBenchConfig {
                worlds,
                keyframes,
                initial_loops: loops,
                updates,
                seed,
            };
            let r = relocd::pose_graph::bench_graph(params.pose_graph, &config)
                .context("pose graph benchmark")?;
            println!(
                "pose graph ({}): {} worlds ({} joined to w0), {} keyframes, {} loops; reduced graph {} nodes, {} factors",
                r.dof,
                r.worlds,
                r.worlds_in_reference_set,
                r.keyframes,
                r.loops,
                r.graph_nodes,
                r.graph_factors
            );
            println!(
                "first solve {:.1} ms; per update over {}: median {:.2} ms, p90 {:.2} ms, max {:.2} ms, median {} iterations",
                r.ms_first_solve,
                r.updates,
                r.ms_per_update_median,
                r.ms_per_update_p90,
                r.ms_per_update_max,
                r.iterations_median
            );
            // The machine is shared: the load beside the figures says how much to trust them.
            let load_1m = std::fs::read_to_string("/proc/loadavg").ok().and_then(|t| {
                t.split_whitespace()
                    .next()
                    .and_then(|x| x.parse::<f64>().ok())
            });
            if let Some(l) = load_1m {
                println!("load average (1 min) at the end: {l:.2}");
            }
            if json {
                let mut v = serde_json::to_value(&r).context("encoding the report")?;
                if let Some(obj) = v.as_object_mut() {
                    obj.insert("load_average_1m".to_string(), serde_json::json!(load_1m));
                }
                println!("{v}");
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn params_command(action: ParamsAction) -> anyhow::Result<ExitCode> {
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
