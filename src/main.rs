//! The `relocd` command line: the daemon, the SITL replay, evaluation, benchmarks, model tooling
//! and parameter files. Errors from the library are reported here with context.

mod cli;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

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
    /// Run the daemon: VIO and keyframes in over iceoryx2, corrected poses out over MAVLink,
    /// until SIGINT or SIGTERM. Prints a JSON summary of its counters on exit.
    Run {
        /// Parameters file (read only: ground-station changes go to the state folder; default:
        /// params/default.yaml in a checkout, /etc/relocd/relocd.yaml installed).
        #[arg(long)]
        params: Option<PathBuf>,
        /// State folder: ground-station parameter overrides, the signing timestamp, maps
        /// (default: $STATE_DIRECTORY, else $RELOCD_STATE_DIR, else $XDG_STATE_HOME/relocd or
        /// ~/.local/state/relocd in a checkout and /var/lib/relocd installed).
        #[arg(long)]
        state_dir: Option<PathBuf>,
        /// Override `mavlink.connection` (e.g. udpout:127.0.0.1:14540, serial:/dev/ttyACM0:921600).
        #[arg(long)]
        mavlink: Option<String>,
        /// On shutdown, write the pose graph's final keyframe trajectory here (CSV: t_ns, id,
        /// world, reference world, position ENU m, quaternion xyzw of the FLU body).
        #[arg(long)]
        trajectory_out: Option<PathBuf>,
        /// Record the flight as MCAP into this file (overrides `record.path`): what the daemon
        /// received and decided, for Foxglove and `relocd sitl --recording`.
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// The fleet's ground station: takes the vehicles' keyframes and loops over Zenoh
    /// (`fleet.*`), joins their frames and writes the fleet's map (`map.path`), a file a
    /// vehicle loads as its prior map; until SIGINT or SIGTERM. Prints a JSON summary on exit.
    Station {
        /// Parameters file: `fleet.*` (the station's own id among them), `map.path`, and the
        /// fleet's camera calibration and descriptor model, which the map records.
        #[arg(long)]
        params: Option<PathBuf>,
        /// State folder, where a relative `map.path` is (as for `relocd run`).
        #[arg(long)]
        state_dir: Option<PathBuf>,
    },
    /// Bridges from other middleware into the daemon's iceoryx2 input.
    Bridge {
        #[command(subcommand)]
        action: cli::bridge::BridgeAction,
    },
    /// Software-in-the-loop: replay a mission through the real daemon and report
    /// (`relocd sitl MISSION --out DIR`), or only render its synthetic sequence
    /// (`relocd sitl render MISSION --out DIR`).
    #[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
    Sitl {
        #[command(flatten)]
        replay: cli::sitl::ReplayArgs,
        #[command(subcommand)]
        action: Option<cli::sitl::SitlAction>,
    },
    /// Evaluations that print accuracy figures.
    Eval {
        #[command(subcommand)]
        action: cli::eval::EvalAction,
    },
    /// Benchmarks that print their figures (with --json, one JSON object as the last line).
    Bench {
        #[command(subcommand)]
        action: cli::bench::BenchAction,
    },
    /// Descriptor model tooling: build the ONNX networks, refit the head, inspect a model.
    Model {
        #[command(subcommand)]
        action: cli::model::ModelAction,
    },
    /// Parameter files: check, list, print defaults.
    Params {
        #[command(subcommand)]
        action: cli::params::ParamsAction,
    },
    /// Map files: info, integrity check, TUM export.
    Map {
        #[command(subcommand)]
        action: cli::map::MapAction,
    },
}

fn main() -> ExitCode {
    // RustDDS (the ROS 2 bridge) logs what is normal in a unicast-only setup as warnings and
    // errors, many per second; it is silent unless RUST_LOG names it (RUST_LOG=info,rustdds=info).
    let rust_log = std::env::var("RUST_LOG").unwrap_or_default();
    let mut filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    if !rust_log.contains("rustdds")
        && let Ok(d) = "rustdds=off".parse()
    {
        filter = filter.add_directive(d);
    }
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    let result = match Cli::parse().command {
        Command::Run {
            params,
            state_dir,
            mavlink,
            trajectory_out,
            record,
        } => cli::run::command(params, state_dir, mavlink, trajectory_out, record),
        Command::Station { params, state_dir } => cli::station::command(params, state_dir),
        Command::Bridge { action } => cli::bridge::command(action),
        Command::Sitl { replay, action } => cli::sitl::command(replay, action),
        Command::Eval { action } => cli::eval::command(action),
        Command::Bench { action } => cli::bench::command(action),
        Command::Model { action } => cli::model::command(action),
        Command::Params { action } => cli::params::command(action),
        Command::Map { action } => cli::map::command(action),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

/// An error and its causes on one line. The crate's errors name their source in their own
/// message as well as chaining it (so a log line of one error says everything), so a cause
/// whose text is already in the line is not repeated.
fn error_chain(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("cannot read {file}: {source}")]
    struct ReadError {
        file: &'static str,
        source: std::io::Error,
    }

    #[test]
    fn a_cause_already_in_the_message_is_said_once() {
        let e = anyhow::Error::from(ReadError {
            file: "cal.yaml",
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        })
        .context("loading the calibration");
        assert_eq!(
            error_chain(&e),
            "loading the calibration: cannot read cal.yaml: no such file"
        );
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_chain(&plain), "outer: inner");
    }
}
