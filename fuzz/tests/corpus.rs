//! Every committed corpus input (`fuzz/corpus/TARGET/`: minimised by `fuzz/run.sh`, and every
//! input that ever found a bug) through its target's body, on each `cargo test`: a parser change
//! that breaks a property an input once exercised fails here, without a fuzzing run.

use std::path::Path;

type Target = fn(&[u8]);

const TARGETS: &[(&str, Target)] = &[
    ("params_loader", relocd_fuzz::params_loader::run),
    ("mission_loader", relocd_fuzz::mission_loader::run),
    ("ipc_validator", relocd_fuzz::ipc_validator::run),
    ("mavlink_input", relocd_fuzz::mavlink_input::run),
    ("ros2_messages", relocd_fuzz::ros2_messages::run),
    ("fleet_records", relocd_fuzz::fleet_records::run),
];

/// Inputs of `target`'s committed corpus, sorted by name.
fn corpus(target: &str) -> Vec<std::path::PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("corpus")
        .join(target);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e} (the corpus is committed)", dir.display()))
        .map(|e| e.expect("corpus entry").path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files
}

#[test]
fn every_committed_corpus_input_holds_its_targets_properties() {
    for (name, run) in TARGETS {
        let files = corpus(name);
        assert!(
            files.len() >= 10,
            "{name}: only {} corpus inputs",
            files.len()
        );
        for f in &files {
            let data = std::fs::read(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            if let Err(panic) = std::panic::catch_unwind(|| run(&data)) {
                let why = panic
                    .downcast_ref::<String>()
                    .map(String::as_str)
                    .or_else(|| panic.downcast_ref::<&str>().copied())
                    .unwrap_or("a panic");
                panic!("{name}: {} fails: {why}", f.display());
            }
        }
        eprintln!("{name}: {} corpus inputs hold", files.len());
    }
}
