//! `relocd eval`: evaluations that print accuracy figures.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use relocd::descriptor::Descriptor;
use relocd::place_eval;

use super::{in_project, load_params};

#[derive(Subcommand)]
pub enum EvalAction {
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

pub fn command(action: EvalAction) -> anyhow::Result<ExitCode> {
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
