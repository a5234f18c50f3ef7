//! The corridor set of `../shared/data/vpr` replayed as one monocular flight (reference
//! traversal, then query traversal) through the real descriptor and loop detector with the
//! three-query consistency rule: loop candidates appear on the second traversal.

use crate::common;

use std::process::Command;

#[test]
fn the_corridor_flight_yields_consistent_candidates_on_the_second_traversal() {
    let Some(shared) = common::shared_data() else {
        common::skip_without_shared("corridor flight replay");
        return;
    };
    let out = Command::new(env!("CARGO_BIN_EXE_relocd"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["eval", "vpr-flight", "--json", "--dataset"])
        .arg(shared.join("vpr/corridor"))
        .output()
        .expect("run relocd");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{stdout}");
    let r: serde_json::Value =
        serde_json::from_str(stdout.lines().last().expect("line")).expect("JSON");
    assert_eq!(r["keyframes"], 222);
    assert_eq!(r["revisits"], 111);
    assert_eq!(r["consistent_queries"], 3, "the paper's rule is on");
    let correct = r["correct"].as_u64().expect("correct");
    let candidates = r["candidates"].as_u64().expect("candidates");
    assert!(correct >= 5, "second-traversal loops found: {r}");
    assert!(correct <= candidates);
    let precision = r["precision"].as_f64().expect("precision");
    assert!((precision - correct as f64 / candidates as f64).abs() < 1e-12);
}
