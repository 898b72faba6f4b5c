//! `failrag-agent index` as a user runs it: query, verify on a damaged file, separability.

use failrag_tests::*;
use std::process::Command;

fn agent() -> Command {
    Command::new(binary("failrag-agent").expect("agent binary"))
}

#[test]
fn query_finds_the_window_it_was_built_from() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let window = workspace_root().join("tests/fixtures/dataset/pick_place/box_dropped/2.5hz/i1");
    let out = agent()
        .args(["index", "query"])
        .arg(&index)
        .arg("--model")
        .arg(fixture_model())
        .arg(&window)
        .args(["--k", "3", "--metric", "l2"])
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let hits: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).expect("JSON line")).collect();
    assert_eq!(hits.len(), 3);
    assert_eq!(hits[0]["scenario"], "box_dropped");
    assert_eq!(hits[0]["instance"], "i1");
    assert_eq!(hits[0]["metric"], "l2");
    assert!(hits[0]["distance"].as_f64().expect("distance") < 1e-3);
    assert!(hits[1]["distance"].as_f64() >= hits[0]["distance"].as_f64());
}

#[test]
fn verify_fails_on_a_damaged_index_and_names_the_problem() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let mut bytes = std::fs::read(&index).expect("read");
    let last = bytes.len() - 10;
    bytes[last] ^= 0xFF; // inside the thumbnail section
    let damaged = dir.path().join("damaged.fidx");
    std::fs::write(&damaged, &bytes).expect("write");
    let out = agent().args(["index", "verify"]).arg(&damaged).output().expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("checksum mismatch"), "{}", String::from_utf8_lossy(&out.stderr));
    let truncated = dir.path().join("truncated.fidx");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).expect("write");
    assert!(!agent().args(["index", "verify"]).arg(&truncated).status().expect("runs").success());
}

#[test]
fn separability_draws_a_heatmap_per_operation() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let plots = dir.path().join("plots");
    let out = agent().args(["index", "separability"]).arg(&index).arg("--out").arg(&plots).arg("--json").output().expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(report[0]["operation"], "pick_place");
    assert_eq!(report[0]["entries"].as_array().expect("entries").len(), 9);
    assert!(report[0]["mean_distance"].as_f64().expect("mean") > 0.0);
    let png = image::open(plots.join("pick_place.png")).expect("heatmap PNG");
    assert!(png.width() >= 300);
}
