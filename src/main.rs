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
    /// Parameter files: check, list, print defaults.
    Params {
        #[command(subcommand)]
        action: ParamsAction,
    },
    /// Accuracy evaluations against ground truth.
    Eval {
        #[command(subcommand)]
        what: EvalWhat,
    },
    /// Timing benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

#[derive(Subcommand)]
enum EvalWhat {
    /// Loop-pair relative pose vs ground truth, and false accepts over non-matching pairs.
    Relpose {
        /// Loop-closure fixture (poses.csv, left_img_i.png, ...) or EuRoC sequence (mav0/).
        #[arg(long)]
        pairs: PathBuf,
        /// A second ground truth in the IMU (body) frame, EuRoC state_groundtruth_estimate0
        /// data.csv, looked up by the frames' timestamps; errors are also reported against it.
        #[arg(long)]
        imu_truth: Option<PathBuf>,
        /// Parameters file (defaults otherwise).
        #[arg(long)]
        params: Option<PathBuf>,
        /// Print one JSON object as the last line.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Milliseconds per loop pair from raw 752x480 stereo images, one thread, per stage.
    Relpose {
        /// Pairs to time (default: $RELOCD_SHARED_DATA or ../shared/data, euroc/lcd_pairs).
        #[arg(long)]
        pairs: Option<PathBuf>,
        #[arg(long, default_value_t = 20)]
        rounds: u32,
        #[arg(long)]
        params: Option<PathBuf>,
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
        Command::Eval {
            what:
                EvalWhat::Relpose {
                    pairs,
                    imu_truth,
                    params,
                    json,
                },
        } => eval_relpose(&pairs, imu_truth.as_deref(), params.as_deref(), json),
        Command::Bench {
            what:
                BenchWhat::Relpose {
                    pairs,
                    rounds,
                    params,
                    json,
                },
        } => bench_relpose(pairs, rounds, params.as_deref(), json),
    }
}

fn load_params(file: Option<&std::path::Path>) -> anyhow::Result<Params> {
    match file {
        Some(f) => Params::load(f).with_context(|| format!("loading parameters {}", f.display())),
        None => Ok(Params::default()),
    }
}

fn eval_relpose(
    dir: &std::path::Path,
    imu_truth: Option<&std::path::Path>,
    params: Option<&std::path::Path>,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use relocd::geometry::eval;
    let params = load_params(params)?;
    let mut set =
        eval::load_pairs(dir).with_context(|| format!("loading pairs from {}", dir.display()))?;
    if let Some(file) = imu_truth {
        let traj = eval::load_euroc_ground_truth(file)
            .with_context(|| format!("loading {}", file.display()))?;
        set.add_imu_truth(&traj);
    }
    let report = eval::evaluate(&set, &params.geometry).context("evaluating relative poses")?;
    for r in &report.results {
        let c = r.verdict.counts();
        let outcome = match (&r.verdict, r.errors()) {
            (_, Some(e)) => format!(
                "accepted  PnP {:.1} cm {:.2} deg | 3-D-3-D {:.1} cm {:.2} deg",
                e[0] * 100.0,
                e[1],
                e[2] * 100.0,
                e[3]
            ),
            (relocd::geometry::LoopVerdict::Rejected { reason, .. }, None) => {
                format!("rejected ({reason:?})")
            }
            _ => String::new(),
        };
        println!(
            "{} {:>22} -> {:<22} gms {:>4} pnp {:>4} icp {:>4} {:>6.1} ms  {outcome}",
            if r.positive { "pos" } else { "neg" },
            r.a,
            r.b,
            c.gms_inliers,
            c.pnp_inliers,
            c.icp_inliers,
            r.match_ms
        );
        if let Some(e) = r.imu_errors() {
            println!(
                "    vs IMU-frame truth: PnP {:.1} cm {:.2} deg | 3-D-3-D {:.1} cm {:.2} deg",
                e[0] * 100.0,
                e[1],
                e[2] * 100.0,
                e[3]
            );
        }
    }
    let (mt, mr) = report.max_errors();
    println!(
        "positives {} (rejected {}), max error {:.1} cm / {:.2} deg; negatives {}, false accepts {}; features {:.1} ms per keyframe",
        report.positives().count(),
        report.rejected_positives(),
        mt * 100.0,
        mr,
        report.negatives(),
        report.false_accepts(),
        report.features_ms
    );
    if json {
        println!("{}", report.to_json());
    }
    Ok(ExitCode::SUCCESS)
}

fn bench_relpose(
    dir: Option<PathBuf>,
    rounds: u32,
    params: Option<&std::path::Path>,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use relocd::geometry::eval;
    let params = load_params(params)?;
    let dir = dir.unwrap_or_else(eval::default_pairs_dir);
    opencv::core::set_num_threads(1).context("making OpenCV single-threaded")?;
    let set =
        eval::load_pairs(&dir).with_context(|| format!("loading pairs from {}", dir.display()))?;
    let report = eval::bench(&set, &params.geometry, rounds).context("timing relative poses")?;
    let t = &report.per_pair;
    let size = set
        .frames
        .first()
        .map(|f| (f.width, f.height))
        .unwrap_or_default();
    let stages = [
        ("rectify", t.rectify_ms),
        ("orb", t.orb_ms),
        ("stereo", t.stereo_ms),
        ("match", t.match_ms),
        ("gms", t.gms_ms),
        ("pnp", t.pnp_ms),
        ("icp", t.icp_ms),
    ];
    println!(
        "{} pairs at {}x{}, 1 thread: {:.2} ms per pair = one keyframe's features {:.2} ms (the candidate's are stored) + check {:.2} ms",
        report.pairs,
        size.0,
        size.1,
        t.total_ms(),
        report.keyframe_ms,
        report.check_ms
    );
    for (name, ms) in stages {
        println!("  {name:<8} {ms:>7.2} ms");
    }
    println!(
        "  both keyframes from raw images + check: {:.2} ms",
        report.raw_pair_ms
    );
    if let Some(cpu) = report.cpu_ms_per_pair {
        println!(
            "  on-CPU time {cpu:.2} ms per pair (excludes waiting for a core on a loaded machine)"
        );
    }
    if json {
        let mut o = serde_json::json!({
            "ms_per_pair": t.total_ms(),
            "ms_keyframe_features": report.keyframe_ms,
            "ms_pair_check": report.check_ms,
            "ms_per_pair_both_raw": report.raw_pair_ms,
            "pairs": report.pairs,
            "width": size.0,
            "height": size.1,
            "threads": 1,
            "cpu_ms_per_pair": report.cpu_ms_per_pair,
        });
        for (name, ms) in stages {
            o[format!("ms_{name}")] = ms.into();
        }
        println!("{o}");
    }
    Ok(ExitCode::SUCCESS)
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
