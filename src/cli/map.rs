//! `relocd map`: look into a map file, check it or export it, without changing it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use relocd_core::trajectory::{StampedPose, write_tum};
use relocd_flight::map_store::MapStore;

#[derive(Subcommand)]
pub enum MapAction {
    /// Keyframes, worlds, time span, size and descriptor model of a map file.
    Info {
        file: PathBuf,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Keyframe trajectories per world, as TUM files: `world_N.tum` in the world's own VIO
    /// frame and, for worlds that joined the map, `world_N_map.tum` in the map frame.
    Export {
        file: PathBuf,
        /// Folder for the TUM files (created when missing).
        #[arg(long, required = true)]
        tum: Option<PathBuf>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Integrity: SQLite's check of the file, and every keyframe against its checksum.
    Check {
        file: PathBuf,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
}

pub fn command(action: MapAction) -> anyhow::Result<ExitCode> {
    match action {
        MapAction::Info { file, json } => {
            let info = MapStore::open_read_only(&file)?.info()?;
            if json {
                println!("{}", serde_json::to_string(&info)?);
            } else {
                println!("map {}", info.file);
                println!("  format version   {}", info.format_version);
                println!("  descriptor model {}", info.model_sha256);
                println!(
                    "  keyframes        {} in {} world(s) from {} flight(s); {} in the map frame",
                    info.keyframes, info.worlds, info.flights, info.keyframes_in_map
                );
                println!("  loops            {}", info.loops);
                if let (Some(a), Some(b)) = (info.first_t_ns, info.last_t_ns) {
                    println!("  time span        {:.1} s", (b - a) as f64 * 1e-9);
                }
                println!(
                    "  size             {} bytes{}",
                    info.file_bytes,
                    info.bytes_per_keyframe
                        .map(|b| format!(" ({:.1} KB per keyframe)", b / 1024.0))
                        .unwrap_or_default()
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        MapAction::Export { file, tum, json } => {
            let Some(dir) = tum else {
                anyhow::bail!("relocd map export needs --tum DIR");
            };
            let written = export_tum(&file, &dir)?;
            if json {
                let files: Vec<_> = written
                    .iter()
                    .map(|(f, n)| serde_json::json!({"file": f.display().to_string(), "keyframes": n}))
                    .collect();
                println!(
                    "{}",
                    serde_json::json!({"map": file.display().to_string(), "files": files})
                );
            } else {
                for (f, n) in &written {
                    println!("{}: {n} keyframes", f.display());
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        MapAction::Check { file, json } => {
            let verdict =
                MapStore::open_read_only(&file).and_then(|m| m.keyframes().map(|k| k.len()));
            let (ok, text) = match &verdict {
                Ok(n) => (true, format!("{}: ok ({n} keyframes)", file.display())),
                Err(e) => (false, e.to_string()),
            };
            if json {
                println!(
                    "{}",
                    serde_json::json!({"file": file.display().to_string(), "ok": ok, "detail": text})
                );
            } else if ok {
                println!("{text}");
            } else {
                eprintln!("{text}");
            }
            Ok(if ok {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
    }
}

/// Writes the TUM files of `relocd map export`; returns each file with its keyframe count.
fn export_tum(file: &Path, dir: &Path) -> anyhow::Result<Vec<(PathBuf, usize)>> {
    let store = MapStore::open_read_only(file)?;
    let keyframes = store.keyframes()?;
    let map_poses = store.map_poses(&keyframes)?;
    let mut by_world: BTreeMap<u32, (Vec<StampedPose>, Vec<StampedPose>)> = BTreeMap::new();
    for (k, map_pose) in keyframes.iter().zip(map_poses) {
        let (own, in_map) = by_world.entry(k.world).or_default();
        own.push(StampedPose {
            t_ns: k.t_ns,
            world_from_body: k.world_from_body,
        });
        if let Some(p) = map_pose {
            in_map.push(StampedPose {
                t_ns: k.t_ns,
                world_from_body: p,
            });
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut written = Vec::new();
    for (world, (mut own, mut in_map)) in by_world {
        // A world is one VIO session: its keyframe times increase (ids follow them).
        own.sort_by_key(|p| p.t_ns);
        in_map.sort_by_key(|p| p.t_ns);
        for (poses, name) in [
            (own, format!("world_{world}.tum")),
            (in_map, format!("world_{world}_map.tum")),
        ] {
            if poses.is_empty() {
                continue;
            }
            let path = dir.join(name);
            write_tum(&path, &poses).with_context(|| format!("writing {}", path.display()))?;
            written.push((path, poses.len()));
        }
    }
    Ok(written)
}
