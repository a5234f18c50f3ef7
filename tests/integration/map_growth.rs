//! #39: a map that grows with the area flown, not the hours. Ten minutes circling the
//! default room (`missions/circling.yaml`) through the real daemon, and a map compacted
//! between two flights (`missions/two_flights.yaml` with `compact_map`) against the full one.

use serde_json::Value;

use crate::common;

#[test]
fn ten_minutes_of_circling_grow_the_map_by_at_most_a_tenth_after_minute_two() {
    let dir = tempfile::tempdir().expect("tempdir");
    let r = {
        let _cpu = common::cpu(1.0);
        common::sitl_report(
            "missions/circling.yaml",
            &dir.path().join("circling"),
            &["--autopilot", "standin"],
        )
    };
    let g = &r["growth"];
    let n = |k: &str| g[k].as_u64().unwrap_or_else(|| panic!("growth.{k} in {g}"));
    let growth = r["map_growth_2_to_10_min"]
        .as_f64()
        .unwrap_or_else(|| panic!("map_growth_2_to_10_min in {r}"));
    assert!(growth <= 0.10, "{g}");
    assert!(n("stored_at_2_min") > 0, "{g}");
    // Every keyframe was described and is in the graph; most were queries only.
    assert_eq!(
        n("keyframes_seen"),
        r["keyframes_in_graph"].as_u64().expect("graph")
    );
    assert!(n("keyframes_stored") * 5 < n("keyframes_seen"), "{g}");
    // Loops still hold the output to the truth over the ten minutes.
    assert!(r["loops_accepted"].as_u64().expect("loops") >= 100, "{r}");
    assert!(r["ate_output_m"].as_f64().expect("ate") <= 0.10, "{r}");
    assert_eq!(r["unflagged_jumps"], 0, "{r}");
}

/// The two-flight mission with every keyframe stored (`map.admission: all`): flight 2 loads
/// the full map, or one compacted while relocd was off.
fn two_flights(dir: &std::path::Path, compact: bool) -> Value {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("missions/two_flights.yaml"),
    )
    .expect("mission");
    let kidnap = "  - {start_s: 20.0, end_s: 23.0, restart: true}";
    assert!(text.contains(kidnap), "the mission's restart kidnap");
    let text = text.replace(
        kidnap,
        &format!("  - {{start_s: 20.0, end_s: 23.0, restart: true, compact_map: {compact}}}"),
    ) + "params:\n  map:\n    admission: all\n";
    let name = if compact { "compacted" } else { "full" };
    let mission = dir.join(format!("{name}.yaml"));
    std::fs::write(&mission, text).expect("write mission");
    common::sitl_report(
        mission.to_str().expect("path"),
        &dir.join(name),
        &["--autopilot", "standin"],
    )
}

#[test]
fn a_map_compacted_between_flights_relocalizes_the_next_as_fast_as_the_full_map() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (full, compacted) = {
        let _cpu = common::cpu(0.7);
        (
            two_flights(dir.path(), false),
            two_flights(dir.path(), true),
        )
    };
    let loaded = |r: &Value| r["map"]["loaded_keyframes"].as_u64().expect("loaded");
    assert!(
        loaded(&compacted) * 2 <= loaded(&full),
        "compacted {} vs full {} keyframes",
        loaded(&compacted),
        loaded(&full)
    );
    for r in [&full, &compacted] {
        assert_eq!(r["map_relocalized"], true, "{r}");
        assert!(r["ate_output_map_m"].as_f64().expect("ate") <= 0.10, "{r}");
    }
    let delay = |r: &Value| r["map_relocalization_delay_s"].as_f64().expect("delay");
    assert!(
        delay(&compacted) <= delay(&full) + 0.25,
        "compacted {} s vs full {} s",
        delay(&compacted),
        delay(&full)
    );
}
