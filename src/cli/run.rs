//! `relocd run`: the daemon.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use relocd::params::Params;

pub fn command(params_file: PathBuf, mavlink: Option<String>) -> anyhow::Result<ExitCode> {
    let mut params = Params::load(&params_file)
        .with_context(|| format!("loading parameters from {}", params_file.display()))?;
    if let Some(url) = mavlink {
        params.mavlink.connection = url;
    }
    // Fail at start-up, with one clear error, when ONNX Runtime or the descriptor model cannot be
    // used, rather than at the first keyframe.
    relocd::descriptor::Descriptor::load(&params.descriptor)
        .context("start-up check of the descriptor model (descriptor.model_path)")?;
    tracing::info!(model = %params.descriptor.model_path, "descriptor model loads");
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
