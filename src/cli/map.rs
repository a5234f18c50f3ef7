//! `relocd map`: look into a map file without changing it.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Subcommand;
use relocd::map_store::MapStore;

#[derive(Subcommand)]
pub enum MapAction {
    /// Keyframes, worlds, time span, size and descriptor model of a map file.
    Info {
        file: PathBuf,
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
                    "  keyframes        {} in {} world(s)",
                    info.keyframes, info.worlds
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
