//! The `relocd` command line: the daemon, the SITL replay, evaluation, benchmarks, model tooling
//! and parameter files. Errors from the library are reported here with context.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use relocd::descriptor::{Descriptor, resolve_model_path};
use relocd::onnx_runtime::project_dir;
use relocd::params::{PARAMS, Params, ParamsError};
use relocd::place_eval;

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
    /// Descriptor model tooling: build the ONNX networks, refit the head, inspect a model.
    Model {
        #[command(subcommand)]
        action: ModelAction,
    },
    /// Evaluations that print accuracy figures.
    Eval {
        #[command(subcommand)]
        action: EvalAction,
    },
    /// Benchmarks that print timings.
    Bench {
        #[command(subcommand)]
        action: BenchAction,
    },
}

#[derive(Subcommand)]
enum ModelAction {
    /// Build build/models/*.onnx from the MobileNetV2 checkpoint and model/head (setup.sh does this).
    Build {
        #[arg(long, default_value = "build/models")]
        out: PathBuf,
    },
    /// Refit the head (PCA squash, k-means clusters, alpha) on a folder of images, then rebuild.
    Fit {
        #[arg(long)]
        images: PathBuf,
        /// Where the head is written (model/head is the committed one).
        #[arg(long, default_value = "model/head")]
        head: PathBuf,
        #[arg(long, default_value = "build/models")]
        out: PathBuf,
    },
    /// Load the descriptor model as the daemon would and print its contract.
    Info {
        /// Model file (default: descriptor.model_path).
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long)]
        params: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum EvalAction {
    /// Recall@1/@5 and PR-AUC on a VPR-Bench folder (query/, ref/, ground_truth.csv).
    Vpr {
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long)]
        params: Option<PathBuf>,
        /// Where the precision-recall PNG goes.
        #[arg(long, default_value = "build/eval/vpr_pr.png")]
        plot: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum BenchAction {
    /// ms per frame (one thread) of the 512-D, 1536-D and VGG16-shaped networks.
    Descriptor {
        /// Folder holding the built networks.
        #[arg(long, default_value = "build/models")]
        models: PathBuf,
        #[arg(long, default_value_t = 20)]
        iterations: usize,
        #[arg(long)]
        json: bool,
    },
    /// ms per query of the descriptor index (4,000 rows exact; 1,000,000 rows approximate) with
    /// recall against exact search, and the machine's read bandwidth.
    Index {
        /// Rows of the large map (the JSON keys keep their `_1m` names).
        #[arg(long, default_value_t = 1_000_000)]
        large_rows: usize,
        #[arg(long, default_value_t = 100)]
        queries: usize,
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
        Command::Model { action } => model_command(action),
        Command::Eval { action } => eval_command(action),
        Command::Bench { action } => bench_command(action),
    }
}

fn load_params(file: &Option<PathBuf>) -> anyhow::Result<Params> {
    match file {
        Some(f) => Params::load(f).with_context(|| format!("loading parameters {}", f.display())),
        None => Ok(Params::default()),
    }
}

/// Paths given on the command line relative to the project directory, like parameter paths.
fn in_project(p: &std::path::Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        project_dir().join(p)
    }
}

/// Runs a script of the Python model tooling in the project's .venv.
fn run_model_tool(script: &str, args: &[&std::ffi::OsStr]) -> anyhow::Result<()> {
    let python = project_dir().join(".venv/bin/python");
    anyhow::ensure!(
        python.exists(),
        "{} is missing: run ./setup.sh to create the Python environment of the model tooling",
        python.display()
    );
    let status = std::process::Command::new(&python)
        .arg(project_dir().join("model").join(script))
        .args(args)
        .status()
        .with_context(|| format!("starting {} model/{script}", python.display()))?;
    anyhow::ensure!(status.success(), "model/{script} failed ({status})");
    Ok(())
}

fn model_command(action: ModelAction) -> anyhow::Result<ExitCode> {
    match action {
        ModelAction::Build { out } => {
            run_model_tool(
                "build.py",
                &["--out".as_ref(), in_project(&out).as_os_str()],
            )?;
        }
        ModelAction::Fit { images, head, out } => {
            let head = in_project(&head);
            run_model_tool(
                "fit.py",
                &[
                    "--images".as_ref(),
                    images.as_os_str(),
                    "--out".as_ref(),
                    head.as_os_str(),
                ],
            )?;
            run_model_tool(
                "build.py",
                &[
                    "--head".as_ref(),
                    head.as_os_str(),
                    "--out".as_ref(),
                    in_project(&out).as_os_str(),
                ],
            )?;
        }
        ModelAction::Info {
            model,
            params,
            json,
        } => {
            let mut p = load_params(&params)?.descriptor;
            if let Some(m) = model {
                p.model_path = m.display().to_string();
            }
            let path = resolve_model_path(&p.model_path);
            let d = Descriptor::load(&p)
                .with_context(|| format!("loading descriptor model {}", path.display()))?;
            let m = d.model();
            let info = serde_json::json!({
                "model": path.display().to_string(),
                "input_name": m.input_name(), "input_shape": m.input_shape,
                "output_name": m.output_name(), "output_shape": m.output_shape,
                "descriptor_dim": d.dim(),
                "input_width_px": p.input_width, "input_height_px": p.input_height,
            });
            println!("model       {}", path.display());
            println!(
                "input       {} {:?} (float32 NCHW, -1 = dynamic)",
                m.input_name(),
                m.input_shape
            );
            println!("output      {} {:?}", m.output_name(), m.output_shape);
            println!(
                "descriptor  {}-D, unit length checked at load on a {}x{} test image",
                d.dim(),
                p.input_width,
                p.input_height
            );
            if json {
                println!("{info}");
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn eval_command(action: EvalAction) -> anyhow::Result<ExitCode> {
    match action {
        EvalAction::Vpr {
            dataset,
            params,
            plot,
            json,
        } => {
            let p = load_params(&params)?.descriptor;
            let mut d = Descriptor::load(&p).context("loading the descriptor model")?;
            let r = place_eval::eval_vpr(&mut d, &dataset)
                .with_context(|| format!("evaluating on {}", dataset.display()))?;
            let plot = in_project(&plot);
            let title = format!(
                "{} {}x{}: R@1 {:.3} R@5 {:.3} PR-AUC {:.3}",
                dataset
                    .file_name()
                    .map(|n| n.to_string_lossy())
                    .unwrap_or_default(),
                p.input_width,
                p.input_height,
                r.recall_at_1,
                r.recall_at_5,
                r.pr_auc
            );
            place_eval::write_pr_png(&r.pr_curve, &title, &plot).context("writing the PR plot")?;
            println!(
                "{title} over {} queries; PR curve: {}",
                r.queries,
                plot.display()
            );
            if json {
                println!(
                    "{}",
                    serde_json::json!({"queries": r.queries, "recall_at_1": r.recall_at_1,
                        "recall_at_5": r.recall_at_5, "pr_auc": r.pr_auc})
                );
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The 1-minute load average, printed with timings: on a shared machine it explains slow runs.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "unknown".to_string())
}

fn bench_command(action: BenchAction) -> anyhow::Result<ExitCode> {
    println!(
        "machine: {} CPUs, 1-minute load average {} at start",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        load_average()
    );
    let mut print = |line: &str| println!("{line}");
    let (figures, json) = match action {
        BenchAction::Descriptor {
            models,
            iterations,
            json,
        } => {
            let ort_library = Params::default().descriptor.ort_library;
            let figures = place_eval::bench_descriptor(
                &in_project(&models),
                &ort_library,
                iterations,
                &mut print,
            )
            .context("benchmarking the descriptor networks (built by `relocd model build`)")?;
            (figures, json)
        }
        BenchAction::Index {
            large_rows,
            queries,
            json,
        } => {
            let shortlist = Params::default().place_recognition.approx_shortlist as usize;
            let figures = place_eval::bench_index(large_rows, queries, shortlist, &mut print)
                .context("benchmarking the descriptor index")?;
            (figures, json)
        }
    };
    if json {
        println!("{figures}");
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
