//! `relocd model train`: the losses and their gradients (model/test_train.py: explicit loops,
//! finite differences), the view-overlap tuple rule, a tiny real training run (render, cache, train, export) whose all-pair
//! loss must fall, and the error for a malformed config.

use crate::common;

use std::path::Path;
use std::process::Command;

/// A 6-s flight at 10 Hz: the west wall twice (0-1.5 s and 4.5-6 s, other heights and
/// headings) and the east wall between, so the west frames have positives at least 3 s apart
/// and negatives in the east.
const TINY_MISSION: &str = "name: tiny
camera_rate_hz: 10
scene: {room_size_m: [8.0, 6.0, 3.0], seed: 31}
trajectory:
  waypoints:
    - {t_s: 0.0, position_m: [2.0, 3.0, 1.2], yaw_deg: 180}
    - {t_s: 1.5, position_m: [2.2, 2.8, 1.3], yaw_deg: 190}
    - {t_s: 3.0, position_m: [6.0, 3.0, 1.4], yaw_deg: 0}
    - {t_s: 4.5, position_m: [2.3, 3.2, 1.6], yaw_deg: 175}
    - {t_s: 6.0, position_m: [2.1, 3.0, 1.5], yaw_deg: 185}
";

fn tiny_config(dir: &Path) -> String {
    let mission = dir.join("tiny.yaml");
    std::fs::write(&mission, TINY_MISSION).expect("write mission");
    format!(
        r#"[data]
train_missions = ["{m}"]
val_missions = ["{m}"]
train_rooms = 0
val_rooms = 0
train_room_seed = 0
val_room_seed = 1
fit_images = ""
textures = "build/textures"
corridor = ""
backbone = "build/models/relocd_mobilenetv2_f13.onnx"
init_head = "model/head"
cache_dir = "{d}/cache"
[tuples]
positives = 6
negatives = 6
train_tuples = 32
val_tuples = 16
positive_min_overlap = 0.25
positive_max_distance_m = 1.0
positive_max_angle_deg = 30.0
positive_min_gap_s = 3.0
negative_max_overlap = 0.0
other_room_negatives = 0.0
hard_negative_pool = 8
corridor_negative_min_offset = 10
seed = 0
[augment]
probability = 1.0
roll_deg_max = 5.0
blur_sigma_px_max = 1.5
gain_max = 1.6
gamma_max = 1.3
vignette_max = 0.8
noise_std_dn_max = 6.0
[train]
losses = ["all_pair", "triplet"]
frozen = []
margin = 0.1
epochs = 3
batch_tuples = 8
learning_rate = 1.0
adadelta_rho = 0.95
adadelta_eps = 1e-6
weight_decay = 0.001
lr_decay = 0.7
plateau_patience = 1
[output]
dir = "{d}/run"
"#,
        m = mission.display(),
        d = dir.display()
    )
}

fn run_train(config: &Path) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(["model", "train", "--config"])
        .arg(config)
        .output()
        .expect("run relocd model train");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

#[test]
fn losses_and_gradients_match_explicit_loops_and_finite_differences() {
    // Loss and gradient checks of both losses.
    common::run_checks("test_train.py", &["--gradients"], 4);
}

#[test]
fn view_overlap_makes_turned_views_positives_and_opposite_walls_negatives() {
    // The tuple rule on hand-placed cameras (model/test_train.py --relations).
    common::run_checks("test_train.py", &["--relations"], 6);
}

#[test]
fn tiny_training_run_lowers_the_all_pair_loss_and_exports_the_onnx_contract() {
    let _cpu = common::cpu(1.0);
    let dir = tempfile::tempdir().expect("temporary folder");
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, tiny_config(dir.path())).expect("write config");
    let (ok, text) = run_train(&config);
    eprintln!("{text}");
    assert!(ok, "relocd model train failed:\n{text}");
    assert!(
        text.contains("train all_pair: epoch 3/3"),
        "no progress lines:\n{text}"
    );

    let run = dir.path().join("run");
    let metrics: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("metrics.json")).expect("metrics.json"),
    )
    .expect("metrics.json is JSON");
    for loss in ["all_pair", "triplet"] {
        let history = metrics["results"][loss]["history"]
            .as_array()
            .expect("history list");
        assert_eq!(history.len(), 4, "{loss}: epochs 0..=3");
        for m in history {
            for key in [
                "zero_loss_fraction",
                "ranked_fraction",
                "pos_mean",
                "neg_std",
            ] {
                assert!(m["val_scene"][key].is_f64(), "{loss}: {key} missing in {m}");
            }
        }
    }
    let history = &metrics["results"]["all_pair"]["history"];
    let first = history[0]["train"]["loss"].as_f64().expect("loss");
    let last = history[3]["train"]["loss"].as_f64().expect("loss");
    assert!(first > 0.0, "the initial all-pair loss is already zero");
    assert!(
        last < 0.9 * first,
        "all-pair loss on the fixed training tuples went {first} -> {last}"
    );

    for plot in ["loss_rel", "zero_loss", "val_ranked", "val_separation"] {
        let png = std::fs::read(run.join("plots").join(format!("{plot}.png"))).expect("plot");
        assert!(png.starts_with(b"\x89PNG"), "{plot}.png is not a PNG");
    }
    // The exported head has model/head's files plus the free assignment, and its ONNX model
    // computes what the training network computes.
    let head = run.join("all_pair/head");
    for f in std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("model/head"))
        .expect("model/head")
        .flatten()
    {
        let name = f.file_name();
        if name != "README.md" {
            assert!(head.join(&name).is_file(), "{name:?} missing from {head:?}");
        }
    }
    let frames = dir.path().join("cache/scenes/tiny/mav0/cam0/data");
    let image = std::fs::read_dir(&frames)
        .expect("rendered frames")
        .flatten()
        .map(|e| e.path())
        .min()
        .expect("a frame");
    let out = Command::new(common::venv_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("model/test_train.py"))
        .arg("--export")
        .arg(run.join("all_pair"))
        .arg("--image")
        .arg(&image)
        .output()
        .expect("run model/test_train.py --export");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains(" ok"),
        "export check failed:\n{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn malformed_config_names_the_file_and_key() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let config = dir.path().join("bad.toml");
    let text = tiny_config(dir.path()).replace("epochs = 3", "epochs = \"three\"");
    std::fs::write(&config, text).expect("write config");
    let (ok, out) = run_train(&config);
    assert!(!ok, "a malformed config was accepted:\n{out}");
    assert!(
        out.contains("bad.toml") && out.contains("[train] epochs") && !out.contains("Traceback"),
        "error does not name the file and key cleanly:\n{out}"
    );

    std::fs::write(&config, "[data\n").expect("write config");
    let (ok, out) = run_train(&config);
    assert!(
        !ok && out.contains("not valid TOML") && !out.contains("Traceback"),
        "{out}"
    );
}
