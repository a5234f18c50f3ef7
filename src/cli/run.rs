//! `relocd run`: the daemon.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use relocd_core::params::Params;
use relocd_core::params::overrides::{self, Overrides};
use relocd_core::trajectory::KeyframeRow;
use relocd_flight::daemon::map::{MapSession, map_file};
use relocd_flight::fc_link::LinkConfig;

/// One start-up line per file the daemon reads or writes, with where its name came from, so
/// that an install can be checked from its journal.
fn file_line(what: &str, path: &std::path::Path, from: &str) {
    tracing::info!(file = %path.display(), from, "{what}");
}

pub fn command(
    params_file: Option<PathBuf>,
    state_dir: Option<PathBuf>,
    mavlink: Option<String>,
    trajectory_out: Option<PathBuf>,
    record: Option<PathBuf>,
) -> anyhow::Result<ExitCode> {
    let params_from = match &params_file {
        Some(_) => "--params".to_string(),
        None => format!(
            "default ({})",
            relocd_core::install::layout().default_params.1
        ),
    };
    let params_file = super::params_file(params_file);
    let mut params = Params::load(&params_file)
        .with_context(|| format!("loading parameters from {}", params_file.display()))?;
    file_line("parameters", &params_file, &params_from);
    // Ground-station changes of earlier runs, layered over the user's file (never written).
    let (state_dir, state_from) = super::state_dir(state_dir);
    create_private_dir(&state_dir)?;
    file_line("state folder", &state_dir, &state_from);
    let overrides_file = overrides::file_in(&state_dir);
    Overrides::remove_stale_temporaries(&overrides_file);
    file_line("ground-station overrides", &overrides_file, "state folder");
    let overrides = Overrides::load(&overrides_file).with_context(|| {
        format!(
            "loading ground-station overrides {}",
            overrides_file.display()
        )
    })?;
    params
        .apply(&overrides.entries(), &overrides_file.display().to_string())
        .with_context(|| format!("applying {}", overrides_file.display()))?;
    if !overrides.is_empty() {
        tracing::info!(file = %overrides_file.display(), count = overrides.entries().len(), "ground-station overrides applied");
    }
    // A command-line override holds for this run only.
    if let Some(url) = mavlink {
        params.mavlink.connection = url;
    }
    // Fail at start-up, with one clear error, when anything the daemon needs cannot be used,
    // rather than at the first keyframe.
    relocd_flight::fc_link::check_connection(&params.mavlink.connection)
        .map_err(|e| anyhow::anyhow!("mavlink.connection: {e}"))?;
    let link = LinkConfig::from_params(&params.mavlink, Some(state_dir.clone()), overrides)
        .context("start-up check of the MAVLink link")?;
    if !params.mavlink.signing_key_file.is_empty() {
        let key = std::path::Path::new(&params.mavlink.signing_key_file);
        file_line("signing key", key, "mavlink.signing_key_file");
    }
    let descriptor = relocd_flight::place::descriptor::Descriptor::load(&params.descriptor)
        .context("start-up check of the descriptor model (descriptor.model_path)")?;
    let (model, model_from) =
        relocd_flight::place::descriptor::resolve_model_path(&params.descriptor.model_path);
    file_line("descriptor model", &model, &model_from);
    let runtime = relocd_flight::place::onnx_runtime::runtime(&params.descriptor.ort_library)
        .context("ONNX Runtime")?;
    file_line(
        "ONNX Runtime library",
        &runtime.located.path,
        &runtime.located.source.to_string(),
    );
    let calibration = relocd_flight::daemon::image_stages::load_calibration(&params)
        .context("start-up check of the stereo calibration")?;
    if calibration.is_some() {
        let c = std::path::Path::new(&params.camera.calibration);
        file_line("stereo calibration", c, "camera.calibration");
    }
    let map = match (map_file(&params.map, &state_dir), &calibration) {
        (None, _) => None,
        (Some(file), None) => {
            tracing::warn!(file = %file.display(), "map.path is set but camera.calibration is empty: no map without the image stages");
            None
        }
        (Some(file), Some(c)) => {
            file_line("map", &file, "map.path");
            let camera = c
                .rectification()
                .context("start-up check of the stereo calibration")?
                .camera;
            MapSession::open(&params, file.clone(), descriptor.identity(), &camera).with_context(
                || {
                    format!(
                        "start-up check of the map file {} (map.path)",
                        file.display()
                    )
                },
            )?
        }
    };
    let record = match (&record, params.record.path.trim()) {
        (None, "") => None,
        (Some(file), _) => Some((file.clone(), "--record")),
        (None, p) => Some((
            relocd_flight::record::recording_path(p, &state_dir),
            "record.path",
        )),
    };
    let record = match record {
        None => None,
        Some((file, from)) => {
            file_line("flight recording", &file, from);
            Some(start_recording(&file, &params, descriptor.identity())?)
        }
    };
    let image_stages = calibration.map(|c| (descriptor, c));
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let outcome = runtime.block_on(async {
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            wait_for_signal().await;
            tracing::info!("shutting down");
            let _ = stop_tx.send(true);
        });
        relocd_flight::daemon::run_daemon(
            relocd_flight::daemon::DaemonConfig {
                params,
                link,
                image_stages,
                map,
                state_dir: Some(state_dir),
                record,
            },
            stop_rx,
        )
        .await
    })?;
    if let Some(path) = trajectory_out {
        // This vehicle's keyframes (and a prior map's); fleet peers' are theirs to report.
        let rows: Vec<KeyframeRow> = outcome
            .trajectory
            .iter()
            .filter(|k| relocd_flight::fleet::peer_of_graph_id(k.id).is_none())
            .map(|k| KeyframeRow {
                t_ns: k.t_ns,
                id: k.id,
                world: k.world.0,
                reference: k.reference.0,
                ref_from_body: k.ref_from_body,
            })
            .collect();
        relocd_core::trajectory::write_keyframes_csv(&path, &rows)
            .context("writing the keyframe trajectory (--trajectory-out)")?;
    }
    println!(
        "{}",
        serde_json::to_string(&outcome.summary).context("summary as JSON")?
    );
    Ok(ExitCode::SUCCESS)
}

/// Opens the flight recording, with the parameters, the model's identity and the calibration's
/// files in it, so that `relocd sitl --recording` can replay it on another computer.
fn start_recording(
    file: &std::path::Path,
    params: &Params,
    model_identity: &str,
) -> anyhow::Result<relocd_flight::record::RecordSession> {
    use relocd_flight::geometry::calibration::StereoCalibration;
    let mut calibration_files = Vec::new();
    if !params.camera.calibration.is_empty() {
        for (name, path) in
            StereoCalibration::source_files(std::path::Path::new(&params.camera.calibration))
        {
            let text = relocd_core::util::text_file::read_text(
                &path,
                relocd_core::util::text_file::CONFIG_MAX_BYTES,
            )
            .with_context(|| format!("reading {} for the recording", path.display()))?;
            calibration_files.push((name, text.into_bytes()));
        }
    }
    relocd_flight::record::RecordSession::start(
        file,
        relocd_flight::record::StartInfo {
            params,
            model_identity: model_identity.to_string(),
            calibration_files,
        },
    )
    .context("start-up of the flight recording")
}

/// The state folder, created owner-only when missing (it holds the signing timestamp).
fn create_private_dir(dir: &std::path::Path) -> anyhow::Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    if dir.is_dir() {
        return Ok(());
    }
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
        .with_context(|| format!("creating the state folder {}", dir.display()))
}

/// A flag that a small runtime thread sets at SIGINT or SIGTERM, for a command whose loop is
/// synchronous (`relocd bridge ros2`, `relocd station`).
pub fn stop_on_signal() -> anyhow::Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            if let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                rt.block_on(wait_for_signal());
            }
            tracing::info!("shutting down");
            flag.store(true, std::sync::atomic::Ordering::Relaxed);
        })
        .context("starting the signal thread")?;
    Ok(stop)
}

/// SIGINT or SIGTERM (what systemd and Ctrl-C send).
pub async fn wait_for_signal() {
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
