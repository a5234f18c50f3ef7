//! `relocd params …` on real files: every problem is reported with its exact key path, and the
//! shipped defaults file is exactly what the parameter table documents.

use std::process::{Command, Output};

fn relocd(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_relocd"))
        .args(args)
        .output()
        .expect("run relocd")
}

fn check(yaml: &str) -> (bool, String) {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("p.yaml");
    std::fs::write(&path, yaml).expect("write");
    let out = relocd(&["params", "check", path.to_str().expect("utf-8 path")]);
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn wrong_type_is_reported_with_its_path() {
    let (ok, err) = check("vio:\n  kidnap_min_feat: \"ten\"\n");
    assert!(!ok);
    assert!(
        err.contains("vio.kidnap_min_feat: expected an integer in [0, 10000], found \"ten\""),
        "{err}"
    );
}

#[test]
fn out_of_range_is_reported_with_its_path() {
    let (ok, err) = check("place_recognition:\n  threshold: 1.5\n");
    assert!(!ok);
    assert!(
        err.contains("place_recognition.threshold: 1.5 is outside the range [0, 1]"),
        "{err}"
    );
}

#[test]
fn unknown_key_is_an_error_not_ignored() {
    let (ok, err) = check("place_recognition:\n  treshold: 0.7\n");
    assert!(!ok);
    assert!(
        err.contains("place_recognition.treshold: unknown key"),
        "{err}"
    );
    let (ok, err) = check("placerecognition:\n  threshold: 0.7\n");
    assert!(!ok);
    assert!(err.contains("placerecognition: unknown section"), "{err}");
}

#[test]
fn all_three_problems_in_one_file_give_three_messages() {
    let (ok, err) = check(
        "vio:\n  kidnap_min_feat: \"ten\"\nplace_recognition:\n  threshold: 1.5\n  treshold: 0.7\n",
    );
    assert!(!ok);
    assert!(err.contains("3 problem(s)"), "{err}");
    for needle in [
        "vio.kidnap_min_feat",
        "place_recognition.threshold:",
        "place_recognition.treshold",
    ] {
        assert!(err.contains(needle), "missing {needle} in {err}");
    }
}

#[test]
fn malformed_yaml_names_the_file() {
    let (ok, err) = check("vio: [unclosed\n");
    assert!(!ok);
    assert!(err.contains("p.yaml is not valid YAML"), "{err}");
}

#[test]
fn hostile_files_are_refused_before_parsing() {
    // 200 KB of nested brackets once cost 53 s of CPU before the parser gave up.
    let (ok, err) = check(&format!("vio: {}\n", "[".repeat(200_000)));
    assert!(!ok);
    assert!(
        err.contains("p.yaml is not valid YAML: line 1: more than 32 nested brackets"),
        "{err}"
    );
    // A device is not read until memory runs out; a file over the size limit is not read.
    let out = relocd(&["params", "check", "/dev/zero"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("/dev/zero: not a regular file"), "{err}");
    let (ok, err) = check(&format!("# {}\n", "x".repeat(2 << 20)));
    assert!(!ok);
    assert!(err.contains("more than the limit of 1048576"), "{err}");
}

#[test]
fn shipped_defaults_file_matches_the_parameter_table() {
    let generated = relocd(&["params", "default"]);
    assert!(generated.status.success());
    let shipped =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/params/default.yaml"))
            .expect("params/default.yaml");
    assert_eq!(
        String::from_utf8_lossy(&generated.stdout),
        shipped,
        "params/default.yaml is stale: regenerate it with `relocd params default > params/default.yaml`"
    );
    let (ok, err) = check(&shipped);
    assert!(ok, "{err}");
}

#[test]
fn list_json_carries_unit_and_range() {
    let out = relocd(&["params", "list", "--json"]);
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().last().expect("a JSON line");
    let v: serde_json::Value = serde_json::from_str(last).expect("JSON");
    assert_eq!(v["vio.kidnap_hold_s"]["unit"], "s");
    assert_eq!(v["vio.kidnap_hold_s"]["range"], "[0, 30]");
    assert_eq!(v["vio.kidnap_hold_s"]["mav_id"], "VIO_KID_HOLD");
}
