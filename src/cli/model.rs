//! `relocd model`: descriptor model tooling.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use relocd_flight::place::descriptor::{Descriptor, resolve_model_path};

use super::load_params;

#[derive(Subcommand)]
pub enum ModelAction {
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
    /// Train the head (squash + NetVLAD) with the all-pair and/or triplet loss on cached backbone
    /// features (model/train/config.toml documents the keys); writes metrics, plots and the
    /// trained heads under the config's output dir, never model/head.
    Train {
        #[arg(long)]
        config: PathBuf,
        /// Overrides one config value, `SECTION.KEY=VALUE` in TOML syntax (repeatable), e.g.
        /// `--set tuples.seed=1 --set 'output.dir="build/train/seed1"'`: one row of a study.
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        overrides: Vec<String>,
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

/// Runs a script of the Python model tooling in the project's .venv.
fn run_model_tool(script: &str, args: &[&std::ffi::OsStr]) -> anyhow::Result<()> {
    let checkout = relocd_core::install::layout()
        .require_checkout("the model tooling")
        .map_err(anyhow::Error::msg)?;
    let python = checkout.join(".venv/bin/python");
    anyhow::ensure!(
        python.exists(),
        "{} is missing: run ./setup.sh to create the Python environment of the model tooling",
        python.display()
    );
    let status = std::process::Command::new(&python)
        .arg(checkout.join("model").join(script))
        .args(args)
        .status()
        .with_context(|| format!("starting {} model/{script}", python.display()))?;
    anyhow::ensure!(status.success(), "model/{script} failed ({status})");
    Ok(())
}

pub fn command(action: ModelAction) -> anyhow::Result<ExitCode> {
    match action {
        ModelAction::Build { out } => {
            run_model_tool("build.py", &["--out".as_ref(), out.as_os_str()])?;
        }
        ModelAction::Fit { images, head, out } => {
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
                    out.as_os_str(),
                ],
            )?;
        }
        ModelAction::Train { config, overrides } => {
            // The script renders missing scenes and scores the heads with this same binary.
            let relocd = std::env::current_exe().context("locating the relocd binary")?;
            let mut args: Vec<&std::ffi::OsStr> = vec![
                "--config".as_ref(),
                config.as_os_str(),
                "--relocd".as_ref(),
                relocd.as_os_str(),
            ];
            for o in &overrides {
                args.extend([std::ffi::OsStr::new("--set"), std::ffi::OsStr::new(o)]);
            }
            run_model_tool("train.py", &args)?;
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
            let (path, _) = resolve_model_path(&p.model_path);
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
