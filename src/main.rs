//! The `relocd` command line: the daemon, the SITL replay, evaluation, benchmarks, model tooling
//! and parameter files. Errors from the library are reported here with context.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use relocd::params::{PARAMS, Params, ParamsError};
use relocd::sitl::mission::Mission;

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
        /// Parameters file; ground-station changes are persisted back into it.
        #[arg(long, default_value = "params/default.yaml")]
        params: PathBuf,
        /// Override `mavlink.connection` (e.g. udpout:127.0.0.1:14540, serial:/dev/ttyACM0:921600).
        #[arg(long)]
        mavlink: Option<String>,
    },
    /// Software-in-the-loop: render the synthetic sequence of a mission.
    Sitl {
        #[command(subcommand)]
        action: SitlAction,
    },
    /// Benchmarks that print their figures (with --json, one JSON object as the last line).
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Parameter files: check, list, print defaults.
    Params {
        #[command(subcommand)]
        action: ParamsAction,
    },
}

#[derive(Subcommand)]
enum SitlAction {
    /// Render a mission's stereo sequence in the EuRoC ASL layout (cam0, cam1, ground truth).
    Render {
        mission: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Folder of texture photographs (default: build/textures from ./setup.sh).
        #[arg(long)]
        textures: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Latency from a VIO sample over iceoryx2 to its MAVLink pose on a UDP peer (loopback).
    Io {
        #[arg(long, default_value_t = 2000)]
        samples: usize,
        #[arg(long, default_value_t = 100.0)]
        rate_hz: f64,
        #[arg(long)]
        json: bool,
    },
    /// Synthetic rendering speed: stereo frames per second, PNGs written, all cores.
    Render {
        #[arg(long, default_value = "missions/default.yaml")]
        mission: PathBuf,
        /// Seconds of the mission to render.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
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
        Command::Run { params, mavlink } => run_command(params, mavlink),
        Command::Params { action } => params_command(action),
        Command::Bench { what } => bench_command(what),
        Command::Sitl { action } => sitl_command(action),
    }
}

fn run_command(params_file: PathBuf, mavlink: Option<String>) -> anyhow::Result<ExitCode> {
    let mut params = Params::load(&params_file)
        .with_context(|| format!("loading parameters from {}", params_file.display()))?;
    if let Some(url) = mavlink {
        params.mavlink.connection = url;
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let summary = runtime.block_on(async {
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            wait_for_signal().await;
            tracing::info!("shutting down");
            let _ = stop_tx.send(true);
        });
        relocd::pipeline::run_daemon(
            relocd::pipeline::DaemonConfig {
                params,
                params_file: Some(params_file),
            },
            stop_rx,
        )
        .await
    })?;
    println!(
        "{}",
        serde_json::to_string(&summary).context("summary as JSON")?
    );
    Ok(ExitCode::SUCCESS)
}

/// SIGINT or SIGTERM (what systemd and Ctrl-C send).
async fn wait_for_signal() {
    use tokio::signal::unix::{SignalKind, signal};
    match (
        signal(SignalKind::interrupt()),
        signal(SignalKind::terminate()),
    ) {
        (Ok(mut int), Ok(mut term)) => {
            tokio::select! { _ = int.recv() => {}, _ = term.recv() => {} }
        }
        _ => {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

fn bench_command(what: BenchCommand) -> anyhow::Result<ExitCode> {
    match what {
        BenchCommand::Io {
            samples,
            rate_hz,
            json,
        } => {
            let r = relocd::bench_io::run(samples, rate_hz).context("bench io")?;
            println!(
                "bench io: {} samples at {:.1} Hz, {} poses matched; latency p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms ({})",
                r.samples_sent,
                r.rate_hz,
                r.poses_matched,
                r.latency_ms_p50,
                r.latency_ms_p99,
                r.latency_ms_max,
                machine()
            );
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::Render {
            mission,
            seconds,
            json,
        } => {
            let m = Mission::load(&mission).with_context(|| "loading the mission")?;
            let frames = (seconds * m.camera_rate_hz).round() as usize;
            let out = tempfile::tempdir().context("temporary output folder")?;
            let textures = relocd::sitl::render::default_texture_dir();
            let r = relocd::sitl::render::render_sequence(&m, &textures, out.path(), Some(frames))
                .context("rendering")?;
            println!(
                "bench render: {} stereo frames 752x480 in {:.2} s: {:.1} frames/s ({} threads; {})",
                r.frames,
                r.seconds,
                r.frames_per_second,
                rayon::current_num_threads(),
                machine()
            );
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn sitl_command(action: SitlAction) -> anyhow::Result<ExitCode> {
    match action {
        SitlAction::Render {
            mission,
            out,
            textures,
            json,
        } => {
            let m = Mission::load(&mission).with_context(|| "loading the mission")?;
            let textures = textures.unwrap_or_else(relocd::sitl::render::default_texture_dir);
            let r = relocd::sitl::render::render_sequence(&m, &textures, &out, None).with_context(
                || {
                    format!(
                        "rendering mission {} into {}",
                        mission.display(),
                        out.display()
                    )
                },
            )?;
            println!(
                "rendered {} stereo frames into {} in {:.1} s ({:.1} frames/s)",
                r.frames,
                out.display(),
                r.seconds,
                r.frames_per_second
            );
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// The machine a figure was measured on, printed beside it.
fn machine() -> String {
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
