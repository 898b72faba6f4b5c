//! `failrag-agent index`, `eval` and `dataset synth` as a user runs them: query, verify on a damaged file, separability,
//! the evaluation report, the synthetic dataset.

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
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("checksum mismatch"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let truncated = dir.path().join("truncated.fidx");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).expect("write");
    assert!(!agent().args(["index", "verify"]).arg(&truncated).status().expect("runs").success());

    // A byte changed in the padding between sections: no checksum covers it, verify still refuses it.
    let mut sound = std::fs::read(&index).expect("read");
    let u64_at = |b: &[u8], at: usize| u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"));
    let sections = u32::from_le_bytes(sound[20..24].try_into().expect("4 bytes")) as usize;
    let mut covered = vec![false; sound.len()];
    covered[..64 + sections * 32].iter_mut().for_each(|c| *c = true);
    for i in 0..sections {
        let (off, len) = (u64_at(&sound, 64 + i * 32 + 8) as usize, u64_at(&sound, 64 + i * 32 + 16) as usize);
        covered[off..off + len].iter_mut().for_each(|c| *c = true);
    }
    let pad = covered.iter().position(|c| !c).expect("the fixture index has padding");
    sound[pad] = 0x42;
    let altered = dir.path().join("altered.fidx");
    std::fs::write(&altered, &sound).expect("write");
    let out = agent().args(["index", "verify"]).arg(&altered).output().expect("runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains(&format!("padding byte at offset {pad}")), "{err}");
}

#[test]
fn separability_draws_a_heatmap_per_operation() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let plots = dir.path().join("plots");
    let out = agent()
        .args(["index", "separability"])
        .arg(&index)
        .arg("--out")
        .arg(&plots)
        .arg("--json")
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(report[0]["operation"], "pick_place");
    assert_eq!(report[0]["entries"].as_array().expect("entries").len(), 9);
    assert!(report[0]["mean_distance"].as_f64().expect("mean") > 0.0);
    let png = image::open(plots.join("pick_place.png")).expect("heatmap PNG");
    assert!(png.width() >= 300);
}

/// An open-set threshold for the fixture camera's operation and rate, under `metric`, as eval writes it.
fn open_set(metric: &str) -> String {
    format!("[[operation.pick_place.open_set]]\nrate_hz = 2.5\nmetric = {metric:?}\nmode = \"composite\"\nmax_distance = 0.0125\n")
}

#[test]
fn config_check_accepts_a_sound_config_and_names_the_key_at_fault() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "cfg", &index, "").expect("deployment");
    let ok = agent().args(["config", "check"]).arg(&d.config).output().expect("runs");
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(String::from_utf8_lossy(&ok.stdout).contains("ok (1 cameras"));
    assert!(String::from_utf8_lossy(&ok.stdout).contains("no open-set threshold"));

    let text = std::fs::read_to_string(&d.config).expect("read");
    let bad_rate = dir.path().join("bad-rate.toml");
    std::fs::write(&bad_rate, text.replace("rate_hz = 2.5", "rate_hz = 1.0")).expect("write");
    let out = agent().args(["config", "check"]).arg(&bad_rate).output().expect("runs");
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no \"pick_place\" entries at 1 Hz"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let no_model = dir.path().join("no-model.toml");
    std::fs::write(&no_model, text.replace(".onnx\"", ".missing.onnx\"")).expect("write");
    let out = agent().args(["config", "check"]).arg(&no_model).output().expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("key `model`"), "{}", String::from_utf8_lossy(&out.stderr));

    // What `run` checks beyond the config file itself, `config check` checks too.
    let garbage_model = dir.path().join("garbage.onnx");
    std::fs::write(&garbage_model, b"not an ONNX protobuf").expect("write");
    let vlm =
        "[vlm]\nurl = \"http://127.0.0.1:9\"\nmodel = \"qwen2.5vl:7b\"\nca_file = \"/nonexistent/plant-ca.pem\"\n";
    for (name, config, expected) in [
        ("stride.toml", format!("{text}stride = 7\n"), "stride 7 must be 1..=6"),
        ("ipc.toml", text.replace("ipc_prefix = \"", "ipc_prefix = \"bad/"), "ipc_prefix"),
        // eval calibrated a threshold for l2; the camera measures cosine.
        (
            "open-set.toml",
            text.replace("[[camera]]", &format!("{}[[camera]]", open_set("l2"))),
            "open_set has thresholds for 2.5 Hz l2 composite but none for camera",
        ),
        ("ca.toml", text.replace("[[camera]]", &format!("{vlm}[[camera]]")), "vlm.ca_file"),
        ("model.toml", text.replacen(&format!("{:?}", fixture_model()), &format!("{garbage_model:?}"), 1), "model"),
        // The capture store `run` would open, in a folder that cannot exist (its parent is a file).
        (
            "capture.toml",
            text.replace("[[camera]]", &format!("[capture]\ndir = {:?}\n[[camera]]", garbage_model.join("capture"))),
            "section [capture]",
        ),
    ] {
        let file = dir.path().join(name);
        std::fs::write(&file, &config).expect("write");
        assert_ne!(config, text, "{name}: the case changed the config");
        let out = agent().args(["config", "check"]).arg(&file).output().expect("runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name}: accepted");
        assert!(err.contains(expected), "{name}: {err}");
    }

    // A sound capture store is looked at, not changed: `config check` names it and makes no folder.
    let store = dir.path().join("capture-store");
    let with_capture = dir.path().join("with-capture.toml");
    std::fs::write(&with_capture, text.replace("[[camera]]", &format!("[capture]\ndir = {store:?}\n[[camera]]")))
        .expect("write");
    let out = agent().args(["config", "check"]).arg(&with_capture).output().expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("capture store"), "{}", String::from_utf8_lossy(&out.stdout));
    assert!(!store.exists(), "config check made the capture folder");

    let with_open_set = dir.path().join("with-open-set.toml");
    std::fs::write(&with_open_set, text.replace("[[camera]]", &format!("{}[[camera]]", open_set("cosine"))))
        .expect("write");
    let out = agent().args(["config", "check"]).arg(&with_open_set).output().expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("open-set threshold 0.0125"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );

    let example = agent().args(["config", "example"]).output().expect("runs");
    let example: toml::Value = toml::from_str(&String::from_utf8_lossy(&example.stdout)).expect("the example parses");
    assert!(example.get("camera").is_some());
}

/// `eval` as a user runs it on the bundled dataset: the report and its files appear, the untrained model is named
/// so, a second run embeds nothing, and a dataset too small for the split is refused with what to change.
#[test]
fn eval_on_the_bundled_dataset_writes_the_report() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("eval");
    // `eval` of the bundled dataset into `out`, with the flags given (the others as a user leaves them).
    let eval = |flags: &[&str]| {
        agent()
            .arg("eval")
            .arg("--dataset")
            .arg(workspace_root().join("tests/fixtures/dataset"))
            .arg("--model")
            .arg(fixture_model())
            .arg("--out")
            .arg(&out)
            .args(flags)
            .output()
            .expect("runs")
    };
    let run = |references: &str| eval(&["--references", references, "--k", "1,3"]);
    let first = run("2");
    let stdout = String::from_utf8_lossy(&first.stdout);
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    assert!(stdout.contains("3 held-out instances against 6 references") && stdout.contains("UNTRAINED"), "{stdout}");
    assert!(stdout.contains("9 embedded, 0 from the cache"), "{stdout}");
    for f in ["report.html", "results.csv", "summary.json", "split.json", "manifest.json"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let figures = std::fs::read_dir(out.join("figures")).expect("figures").count();
    assert_eq!(figures, 4, "accuracy vs rate, one heatmap, the alarm's ROC, distance vs accuracy");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).expect("manifest")).expect("json");
    assert_eq!(manifest["untrained"], true);
    assert_eq!(manifest["model_sha256"].as_str().map(str::len), Some(64));
    // The alarm as a plant counts it: of the 3 held-out windows 2 are failures (box dropped, box upside down) and 1
    // normal; per operation and over all, for each k; false alarms per hour at 2.5 Hz and 6 frames a window (1500
    // windows an hour).
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).expect("summary")).expect("json");
    let alarms = summary["alarms"].as_array().expect("alarm figures");
    assert_eq!(alarms.len(), 3 * 2 * 2, "three metrics, k = 1 and 3, pick_place and all");
    for a in alarms {
        assert_eq!((a["failures"].as_u64(), a["normal_windows"].as_u64()), (Some(2), Some(1)), "{a}");
        assert_eq!(a["recall"]["n"], 2);
        let rate = a["false_alarm_rate"]["accuracy"].as_f64().expect("rate");
        let per_hour = a["false_alarms_per_hour"]["per_hour"].as_f64().expect("per hour");
        assert!((per_hour - rate * 1500.0).abs() < 1e-6, "{a}");
        let curve = a["curve"].as_array().expect("curve");
        assert!(curve.len() >= 2 && curve[0]["recall"] == 0.0 && curve[curve.len() - 1]["recall"] == 1.0, "{a}");
    }
    let csv = std::fs::read_to_string(out.join("results.csv")).expect("results.csv");
    assert!(csv.lines().next().is_some_and(|h| h.contains(",alarm_score,")), "the score is a column");
    let digest = manifest["dataset_sha256"].as_str().expect("the dataset's digest").to_string();
    assert!(digest.len() == 64 && digest.bytes().all(|b| b.is_ascii_hexdigit()), "{digest}");
    assert!(manifest["dataset_files"].as_u64().is_some_and(|n| n >= 9), "{manifest}");
    let second = run("2");
    assert!(String::from_utf8_lossy(&second.stdout).contains("0 embedded, 9 from the cache"));
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).expect("manifest")).expect("json");
    assert_eq!(manifest["dataset_sha256"], digest.as_str(), "the same dataset, the same digest");
    // A run killed while it appends leaves the cache's last line cut: the resumed run makes that entry again and
    // the one after it still finds all nine (appended to the cut line, the new entry would be lost with it).
    let cache = out.join("cache/embeddings.jsonl");
    let bytes = std::fs::read(&cache).expect("cache");
    let last_start = bytes[..bytes.len() - 1].iter().rposition(|&b| b == b'\n').expect("lines") + 1;
    std::fs::write(&cache, &bytes[..last_start + (bytes.len() - last_start) / 2]).expect("cut the last line");
    let resumed = run("2");
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    assert!(
        String::from_utf8_lossy(&resumed.stdout).contains("1 embedded, 8 from the cache"),
        "{}",
        String::from_utf8_lossy(&resumed.stdout)
    );
    let after = run("2");
    assert!(
        String::from_utf8_lossy(&after.stdout).contains("0 embedded, 9 from the cache"),
        "{}",
        String::from_utf8_lossy(&after.stdout)
    );
    // Never-seen failures: each anomalous scenario left out in turn, its windows counted as flagged, misnamed or
    // called normal (from the cache: nothing embedded again).
    let never_seen = eval(&["--references", "2", "--k", "1", "--metric", "cosine", "--leave-out-scenario"]);
    let stdout = String::from_utf8_lossy(&never_seen.stdout);
    assert!(never_seen.status.success(), "{}", String::from_utf8_lossy(&never_seen.stderr));
    assert!(stdout.contains("never seen (pick_place composite cosine)") && stdout.contains("of 2 windows"), "{stdout}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).expect("summary")).expect("json");
    let left_out: Vec<&str> =
        summary["novelty"].as_array().expect("novelty").iter().filter_map(|n| n["scenario"].as_str()).collect();
    assert_eq!(left_out, ["box_dropped", "box_upside_down", "all"]);
    assert!(
        String::from_utf8_lossy(&std::fs::read(out.join("report.html")).expect("report")).contains("never seen before")
    );
    // The calibrated threshold, written in the config's form: the agent's `config check` takes it for the camera.
    let threshold = summary["novelty_thresholds"][0][4].as_f64().expect("a threshold") as f32;
    let open_set = std::fs::read_to_string(out.join("open-set.toml")).expect("open-set.toml");
    assert!(open_set.contains("[[operation.pick_place.open_set]]") && open_set.contains("rate_hz = 2.5"), "{open_set}");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "evalopenset", &index, &open_set).expect("deployment");
    let check = agent().args(["config", "check"]).arg(&d.config).output().expect("runs");
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    assert!(
        String::from_utf8_lossy(&check.stdout).contains(&format!("open-set threshold {threshold}")),
        "{threshold}: {}",
        String::from_utf8_lossy(&check.stdout)
    );
    let refused = run("5");
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("lower --references"));
}

/// The synthetic dataset as CI makes it (two operations, few instances, small frames): deterministic from its
/// seed, readable by `index build` and `eval` with each gradation's N, and with replay windows for the bridge.
#[test]
fn a_small_synthetic_dataset_is_deterministic_and_feeds_index_build_and_eval() {
    let dir = tempfile::tempdir().expect("tempdir");
    let synth = |out: &std::path::Path, seed: &str| {
        let status = agent()
            .args(["dataset", "synth", "--operations", "moma_transport,assembly", "--instances", "3"])
            .args(["--frame-size", "64x48", "--gradations", "2", "--seed", seed, "--out"])
            .arg(out)
            .status()
            .expect("runs");
        assert!(status.success());
    };
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    synth(&a, "3");
    synth(&b, "3");
    synth(&c, "4");
    let frame = "dataset/moma_transport/stack_fallen/1hz/i2/frame-07.jpg";
    let read = |root: &std::path::Path| std::fs::read(root.join(frame)).expect("frame");
    assert_eq!(read(&a), read(&b), "same seed, same bytes");
    assert_ne!(read(&a), read(&c), "another seed, another recording");
    let op_toml = std::fs::read_to_string(a.join("dataset/moma_transport/operation.toml")).expect("operation.toml");
    assert!(op_toml.contains("\"0.5hz\" = 5") && op_toml.contains("\"1hz\" = 10"), "{op_toml}");
    let replay: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("replay/assembly/windows.json")).expect("windows.json"))
            .expect("json");
    assert_eq!(replay["windows"], serde_json::json!(["normal", "fixture_shifted", "paused_between_steps"]));
    assert_eq!(replay["frames_per_window"], 10);
    let replay_frames = std::fs::read_dir(a.join("replay/assembly")).expect("replay").count();
    assert_eq!(replay_frames, 3 * 10 + 1, "three windows of 10 frames and windows.json");
    // The reserved look: other recordings of the same scenarios.
    let reserved = dir.path().join("reserved");
    let status = agent()
        .args(["dataset", "synth", "--operations", "assembly", "--instances", "1", "--frame-size", "64x48"])
        .args(["--gradations", "1", "--seed", "3", "--look", "reserved", "--out"])
        .arg(&reserved)
        .status()
        .expect("runs");
    assert!(status.success());
    let first = "dataset/assembly/normal/0.2hz/i0/frame-00.jpg";
    assert_ne!(
        std::fs::read(reserved.join(first)).expect("reserved frame"),
        std::fs::read(a.join(first)).expect("tuned frame"),
        "the reserved look is another recording"
    );

    let index = dir.path().join("synth.fidx");
    build_index(&a.join("dataset"), &index, &["--frame-vectors"]).expect("index build");
    let inspect = agent().args(["index", "inspect", "--json"]).arg(&index).output().expect("inspect");
    let report: serde_json::Value = serde_json::from_slice(&inspect.stdout).expect("json");
    assert_eq!(report["entries"], (4 + 3) * 2 * 3, "7 scenarios x 2 rates x 3 instances");
    assert_eq!(report["rate_compositions"].as_array().map(Vec::len), Some(2), "the 10-frame rate of each operation");
    assert_eq!(report["frame_vectors"], 7 * (5 + 10) * 3, "every frame of every instance");

    let out = dir.path().join("eval");
    let eval = agent()
        .arg("eval")
        .arg("--dataset")
        .arg(a.join("dataset"))
        .arg("--model")
        .arg(fixture_model())
        .arg("--out")
        .arg(&out)
        .args(["--references", "2", "--k", "1", "--mode", "composite,frames"])
        .output()
        .expect("eval runs");
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).expect("summary")).expect("json");
    assert_eq!(summary["held_out"], 14, "one held out per set");
    let n: Vec<u64> =
        summary["frames_per_window"].as_array().expect("N").iter().filter_map(|e| e[2].as_u64()).collect();
    assert_eq!(n, [5, 10, 5, 10]);
    let modes: std::collections::BTreeSet<&str> =
        summary["macro_averages"].as_array().expect("macro").iter().filter_map(|m| m["mode"].as_str()).collect();
    assert_eq!(modes.into_iter().collect::<Vec<_>>(), ["composite", "frames"]);
    assert_eq!(summary["recommended_modes"].as_array().map(Vec::len), Some(2), "one per operation");
    let stdout = String::from_utf8_lossy(&eval.stdout);
    assert!(stdout.contains("recommended for assembly: retrieval ="), "{stdout}");
}
