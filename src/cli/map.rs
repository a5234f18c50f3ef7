//! `relocd map`: look into a map file, check it or export it, without changing it; or
//! compact it (the one action that writes).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use relocd_core::trajectory::{StampedPose, write_tum};
use relocd_flight::map_store::MapStore;
use relocd_flight::place::coverage::CoverRule;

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
    /// Removes the keyframes that newer ones make redundant, by the admission rule
    /// (`map.cover_distance_m`, `map.cover_angle_deg`), with their loops, in one transaction,
    /// then rewrites the file without the freed space; the first `pose_graph.merge_min_loops`
    /// loops between each pair of worlds (the joins' evidence) stay. Prints before and after.
    Compact {
        file: PathBuf,
        /// Parameters whose `map.cover_*` rule applies (default: the built-in defaults).
        #[arg(long)]
        params: Option<PathBuf>,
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
                if let Some(seen) = info.keyframes_seen {
                    println!(
                        "  stored / seen    {} of {} keyframes ({:.1} %)",
                        info.keyframes,
                        seen,
                        100.0 * info.keyframes as f64 / seen.max(1) as f64
                    );
                }
                if let Some(flown) = info.flown_s.filter(|_| !info.cpu_per_flight_s.is_empty()) {
                    let stages: Vec<String> = info
                        .cpu_per_flight_s
                        .iter()
                        .map(|(k, v)| format!("{k} {v:.3}"))
                        .collect();
                    println!(
                        "  cpu per flight s {:.3} s over {:.0} s flown ({})",
                        info.cpu_per_flight_s.values().sum::<f64>(),
                        flown,
                        stages.join(", ")
                    );
                }
                println!(
                    "  area covered     {:.2} m²{}",
                    info.area_m2,
                    info.bytes_per_m2
                        .map(|b| format!(" ({:.1} KB per m²)", b / 1024.0))
                        .unwrap_or_default()
                );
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
        MapAction::Compact { file, params, json } => {
            let params = super::load_params(&params)?;
            let mut store = MapStore::open_header(&file, true)?;
            // Never rewrite a damaged map: the operator decides what to keep of it.
            store.check()?;
            let rule = CoverRule::from_params(&params.map);
            let r = store
                .compact(rule, params.pose_graph.merge_min_loops as usize, true)
                .with_context(|| format!("compacting {}", file.display()))?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{}: {} keyframes -> {} ({} kept as join evidence), {} loops -> {}; {} bytes -> {} ({:.1}x smaller); rule: {} m, {} deg",
                    file.display(),
                    r.keyframes_before,
                    r.keyframes_after,
                    r.pinned,
                    r.loops_before,
                    r.loops_after,
                    r.file_bytes_before,
                    r.file_bytes_after,
                    r.file_bytes_before as f64 / r.file_bytes_after.max(1) as f64,
                    params.map.cover_distance_m,
                    params.map.cover_angle_deg
                );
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
