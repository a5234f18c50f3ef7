//! `relocd sitl`: software-in-the-loop.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use relocd::sitl::mission::Mission;

#[derive(Subcommand)]
pub enum SitlAction {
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

pub fn command(action: SitlAction) -> anyhow::Result<ExitCode> {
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
