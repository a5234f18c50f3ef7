//! `relocd bridge ros2`: ROS 2 odometry and stereo images in, relocd's iceoryx2 input out.
//!
//! A process of its own beside `relocd run`, rather than a mode of it: the DDS stack (its
//! sockets, its event-loop thread, its discovery traffic) stays out of the daemon, a fault in it
//! cannot stop relocalisation, and the daemon sees the same iceoryx2 contract as from any VIO.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use relocd_core::params::Params;

#[derive(Subcommand)]
pub enum BridgeAction {
    /// Subscribe to a ROS 2 VIO's odometry and stereo images (the `ros2` parameters) and
    /// publish them on the daemon's services (the `ipc` parameters) until SIGINT or SIGTERM;
    /// prints a JSON object of its counters on exit.
    Ros2 {
        /// Parameters file (default: params/default.yaml in a checkout, /etc/relocd/relocd.yaml
        /// installed); the daemon's own file, so both agree on the services.
        #[arg(long)]
        params: Option<PathBuf>,
    },
}

pub fn command(action: BridgeAction) -> anyhow::Result<ExitCode> {
    let BridgeAction::Ros2 { params } = action;
    let file = super::params_file(params);
    let params = Params::load(&file)
        .with_context(|| format!("loading parameters from {}", file.display()))?;
    tracing::info!(file = %file.display(), "parameters");
    let stop = super::run::stop_on_signal()?;
    let counters = relocd_flight::ros2::dds::run(&params, &stop).context("relocd bridge ros2")?;
    println!("{}", serde_json::to_string(&counters)?);
    Ok(ExitCode::SUCCESS)
}
