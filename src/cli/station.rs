//! `relocd station`: the fleet's map on the ground (docs/fleet.md). No camera, no autopilot:
//! Zenoh in, one map file out (`map.path`, in the state folder when relative).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use relocd_core::params::Params;
use relocd_flight::daemon::map::map_file;
use relocd_flight::fleet::station::{StationConfig, run_station};

pub fn command(params: Option<PathBuf>, state_dir: Option<PathBuf>) -> anyhow::Result<ExitCode> {
    let file = super::params_file(params);
    let params = Params::load(&file)
        .with_context(|| format!("loading parameters from {}", file.display()))?;
    tracing::info!(file = %file.display(), "parameters");
    if !params.fleet.enabled {
        anyhow::bail!(
            "fleet.enabled is false in {}: a station needs the fleet link",
            file.display()
        );
    }
    let (state_dir, _) = super::state_dir(state_dir);
    std::fs::create_dir_all(&state_dir)
        .with_context(|| format!("creating the state folder {}", state_dir.display()))?;
    let Some(map) = map_file(&params.map, &state_dir) else {
        anyhow::bail!("map.path is empty: the station needs a file to write the fleet's map to");
    };
    // The map holds one camera: the fleet's, from the calibration the vehicles share.
    let calibration = relocd_flight::daemon::image_stages::load_calibration(&params)
        .context("camera.calibration (the fleet's camera, which the map records)")?
        .ok_or_else(|| {
            anyhow::anyhow!(
                "camera.calibration is empty: the station records the fleet's camera in the map"
            )
        })?;
    let camera = calibration
        .rectification()
        .context("rectifying camera.calibration")?
        .camera;
    let (model, _) =
        relocd_flight::place::descriptor::resolve_model_path(&params.descriptor.model_path);
    let identity = relocd_flight::place::descriptor::model_identity(
        &model,
        params.descriptor.input_width,
        params.descriptor.input_height,
    )
    .context("the descriptor model's identity (descriptor.model_path), recorded in the map")?;
    let calibration_from_vio =
        relocd_flight::geometry::calibration::vio_body_from_calibration(&params.camera).inverse();
    tracing::info!(file = %map.display(), "station map");
    let stop = super::run::stop_on_signal()?;
    let config = StationConfig {
        write_period: Duration::from_secs_f64(params.fleet.station_write_s),
        params,
        file: map,
        model: identity,
        camera,
        calibration_from_vio,
    };
    let summary = run_station(config, &stop).context("relocd station")?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(ExitCode::SUCCESS)
}
