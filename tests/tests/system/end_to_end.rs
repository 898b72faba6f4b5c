//! The whole product, as processes: the bridge replays labelled sequences, the agent windows, embeds, retrieves and
//! publishes, and a client (`failrag-agent watch`) receives one verdict per window naming the right scenario.

use failrag_process::log_events;
use failrag_tests::*;
use std::process::Command;
use std::time::Duration;

const SCENARIOS: [&str; 3] = ["normal", "box_dropped", "box_upside_down"];

#[test]
fn replayed_sequences_get_one_verdict_per_window_naming_the_scenario() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let d = Deployment::new(dir.path(), "e2e", &index, "threads = 2\n").expect("deployment");
    let camera = d.camera.clone();
    let mut agent = d.agent().expect("agent starts");
    let watch_out = dir.path().join("watch.jsonl");
    let mut watch = d.watch(3, 60, &watch_out).expect("watch starts");
    // The replay loops, so the bridge is still running when it gets SIGTERM.
    let mut bridge = d.replay_bridge().expect("bridge");

    let watch_status = watch.wait(Duration::from_secs(70)).expect("watch exits");
    assert!(watch_status.success(), "watch failed: {watch_status}");
    let verdicts = read_verdicts(&watch_out).expect("each line is one JSON verdict");
    assert_eq!(verdicts.len(), 3, "{verdicts:?}");
    for (i, (v, scenario)) in verdicts.iter().zip(SCENARIOS).enumerate() {
        assert_eq!(v["window_id"], (i + 1) as u64, "windows are numbered in order");
        assert_eq!(v["revision"], 1);
        assert_eq!(v["mode"], "retrieval_only");
        assert_eq!(v["camera"], camera.as_str());
        assert_eq!(v["window"]["frames"], 6);
        let nearest = &v["references"][0];
        assert_eq!(
            nearest["scenario"],
            scenario,
            "window {} names {} instead of {scenario}",
            i + 1,
            nearest["scenario"]
        );
        assert!(nearest["distance"].as_f64().expect("distance") < 1e-4, "replayed instance should match exactly");
        assert_eq!(v["references"].as_array().expect("refs").len(), 3, "top-k");
        let expected_status = if scenario == "normal" { "normal" } else { "anomalous" };
        assert_eq!(v["overall_status"], expected_status);
        assert_eq!(v["objects"]["overall_operation"]["status"], expected_status);
        assert_eq!(v["model"]["embedding_dim"], 32);
    }
    assert_eq!(verdicts[1]["objects"]["payload"]["sub_failure"], "dropped");
    assert_eq!(verdicts[2]["objects"]["payload"]["sub_failure"], "upside_down");

    bridge.terminate().expect("SIGTERM bridge");
    let bridge_status = bridge.wait(Duration::from_secs(10)).expect("bridge exits");
    assert!(bridge_status.success(), "bridge exit on SIGTERM: {bridge_status}");
    agent.terminate().expect("SIGTERM agent");
    let agent_status = agent.wait(Duration::from_secs(15)).expect("agent exits");
    assert!(agent_status.success(), "agent exit on SIGTERM: {agent_status}");
    agent.wait_for_log(log_events::AGENT_STOPPED, Duration::from_secs(2)).expect("agent logs its stop");

    let left = d.leftover_shm();
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

/// The index settings of format 1.1 reach the live pipeline: an index of raw vectors whose operation composes 2.5 Hz
/// windows of 6 frames while its default is 3. The agent must compose 6 frames (a 3-frame window matches no
/// reference) and query with raw vectors under L2 (unit queries would be far from every raw entry).
#[test]
fn raw_vectors_and_the_frames_of_the_camera_rate_reach_the_live_pipeline() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("dataset");
    copy_dir(&workspace_root().join("tests/fixtures/dataset"), &data).expect("copy the dataset");
    std::fs::write(data.join("pick_place/operation.toml"), "frames_per_window = 3\n[frames_per_rate]\n\"2.5hz\" = 6\n")
        .expect("operation.toml");
    let index = dir.path().join("raw.fidx");
    build_index(&data, &index, &["--embeddings", "raw"]).expect("index build");
    let inspect = Command::new(binary("failrag-agent").expect("agent"))
        .args(["index", "inspect", "--json"])
        .arg(&index)
        .output()
        .expect("inspect runs");
    let report: serde_json::Value = serde_json::from_slice(&inspect.stdout).expect("inspect JSON");
    assert_eq!(report["embeddings"], "raw");
    assert_eq!(report["format_version"], "1.4");
    assert_eq!(report["compositor"], 2, "the compositor that made the entries is recorded");
    assert_eq!(report["operations"][0]["composition"]["frames_per_window"], 3);
    assert_eq!(report["rate_compositions"][0]["composition"]["frames_per_window"], 6);

    let d = Deployment::new(dir.path(), "raw", &index, "threads = 2\n").expect("deployment");
    let config = std::fs::read_to_string(&d.config).expect("config");
    std::fs::write(&d.config, format!("{config}metric = \"l2\"\n")).expect("config");
    let mut agent = d.agent().expect("agent starts");
    let watch_out = dir.path().join("watch.jsonl");
    let mut watch = d.watch(3, 60, &watch_out).expect("watch starts");
    let mut bridge = d.replay_bridge().expect("bridge");
    assert!(watch.wait(Duration::from_secs(70)).expect("watch exits").success());
    let verdicts = read_verdicts(&watch_out).expect("verdicts");
    assert_eq!(verdicts.len(), 3);
    for (v, scenario) in verdicts.iter().zip(SCENARIOS) {
        assert_eq!(v["window"]["frames"], 6, "the N of 2.5 Hz, not the operation's 3");
        assert_eq!(v["references"][0]["scenario"], scenario);
        assert!(v["references"][0]["distance"].as_f64().expect("distance") < 1e-3, "{v}");
    }
    bridge.terminate().expect("SIGTERM bridge");
    let _ = bridge.wait(Duration::from_secs(10));
    agent.terminate().expect("SIGTERM agent");
    assert!(agent.wait(Duration::from_secs(15)).expect("agent exits").success());
}

/// Retrieval frame by frame, live: an index with frame vectors, the operation configured `retrieval = "frames"`;
/// every sampled frame is embedded as it arrives and each window names the replayed scenario exactly. Then
/// `retrieval = "both"`: the frames' distance mixed with the composite's, which is embedded at window close too,
/// and the frames through the frame batcher (`embed_batch = 4`): the same references, as close.
/// Without frame vectors the same config is refused before anything starts.
#[test]
fn frame_by_frame_retrieval_runs_live_and_is_refused_without_frame_vectors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let plain = build_fixture_index(dir.path()).expect("index without frame vectors");
    let d = Deployment::new(dir.path(), "frm", &plain, "threads = 2\n").expect("deployment");
    let base = std::fs::read_to_string(&d.config).expect("config");
    std::fs::write(&d.config, format!("{base}[operation.pick_place]\nretrieval = \"frames\"\n")).expect("config");
    let check = Command::new(binary("failrag-agent").expect("agent"))
        .args(["config", "check"])
        .arg(&d.config)
        .output()
        .expect("config check runs");
    assert!(!check.status.success());
    let err = String::from_utf8_lossy(&check.stderr);
    assert!(err.contains("no frame vectors") && err.contains("--frame-vectors"), "{err}");

    let framed = dir.path().join("frames.fidx");
    build_fixture_index_at(&framed, &["--frame-vectors"]).expect("index with frame vectors");
    let base = base.replace(&format!("{plain:?}"), &format!("{framed:?}"));
    for mode in ["frames", "both"] {
        let batch = if mode == "both" { "embed_batch = 4\n" } else { "" };
        std::fs::write(&d.config, format!("{batch}{base}[operation.pick_place]\nretrieval = \"{mode}\"\n"))
            .expect("config");
        let mut agent = d.agent().expect("agent starts");
        assert_eq!(
            agent.seen.iter().any(|l| l.contains("frame batcher started")),
            mode == "both",
            "{mode}: the frame batcher runs when embed_batch asks for it: {:?}",
            agent.seen
        );
        assert!(
            agent
                .seen
                .iter()
                .any(|l| l.contains(&format!("retrieval=\"{mode}\"")) || l.contains(&format!("retrieval={mode}"))),
            "{mode}: the plan is logged"
        );
        let watch_out = dir.path().join(format!("watch-{mode}.jsonl"));
        let mut watch = d.watch(3, 60, &watch_out).expect("watch starts");
        let mut bridge = d.replay_bridge().expect("bridge");
        assert!(watch.wait(Duration::from_secs(70)).expect("watch exits").success());
        let verdicts = read_verdicts(&watch_out).expect("verdicts");
        assert_eq!(verdicts.len(), 3);
        for (v, scenario) in verdicts.iter().zip(SCENARIOS) {
            assert_eq!(v["retrieval"]["mode"], mode, "{v}");
            assert_eq!(v["references"][0]["scenario"], scenario, "{mode}: {v}");
            // The composite's part is the live composition of the replayed frames (as close as the composite test's).
            let limit = if mode == "frames" { 1e-4 } else { 1e-3 };
            assert!(
                v["references"][0]["distance"].as_f64().expect("distance") < limit,
                "{mode}, the replayed frames: {v}"
            );
            let embed_ms = v["latency"]["embed_ms"].as_f64().expect("embed_ms");
            match mode {
                "frames" => assert_eq!(embed_ms, 0.0, "no composite embedding at window close"),
                _ => assert!(embed_ms > 0.0, "both: the composite is embedded at window close: {v}"),
            }
        }
        bridge.terminate().expect("SIGTERM bridge");
        let _ = bridge.wait(Duration::from_secs(10));
        agent.terminate().expect("SIGTERM agent");
        assert!(agent.wait(Duration::from_secs(15)).expect("agent exits").success());
    }
}

#[test]
fn a_frame_source_that_cannot_be_read_is_an_error_not_a_hang() {
    let status = Command::new(binary("failrag-camera-bridge").expect("bridge binary"))
        .args(["--camera", "cam", "--source", "dir:/nonexistent/frames"])
        .output()
        .expect("runs");
    assert!(!status.status.success());
    assert!(String::from_utf8_lossy(&status.stderr).contains("/nonexistent/frames"));
}

#[test]
fn the_agent_refuses_an_index_built_with_another_model() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let other_model = dir.path().join("other.onnx");
    let mut bytes = std::fs::read(fixture_model()).expect("model");
    // Same graph, different file: an unknown protobuf field (number 1000, varint 1) appended at the end is skipped
    // by the ONNX parser but changes the file's digest.
    bytes.extend_from_slice(&[0xC0, 0x3E, 0x01]);
    std::fs::write(&other_model, bytes).expect("write");
    let config = dir.path().join("agent.toml");
    std::fs::write(
        &config,
        format!("model = {other_model:?}\nindex = {index:?}\n[[camera]]\nname = \"c\"\noperation = \"pick_place\"\nrate_hz = 2.5\n"),
    )
    .expect("config");
    let out = Command::new(binary("failrag-agent").expect("agent"))
        .args(["run", "--config"])
        .arg(&config)
        .output()
        .expect("runs");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("was built with model"), "{err}");
}

/// A stage that cannot go on stops the agent with a non-zero exit, so that systemd counts a failure and restarts it
/// (exit 0 is a deliberate stop to systemd). Here the verdict service already exists with another payload type — a
/// foreign or older program holds the name — so the publisher stage cannot open it.
#[test]
fn a_fatal_stage_error_exits_non_zero_naming_it() {
    use iceoryx2::prelude::*;
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let d = Deployment::new(dir.path(), "fatal", &index, "").expect("deployment");
    let ipc = failrag_ipc::services::ipc_config(Some(&d.prefix)).expect("ipc config");
    let node = NodeBuilder::new().config(&ipc).create::<ipc::Service>().expect("node");
    let name = failrag_ipc::names::verdict_service(&d.camera);
    let _foreign = node
        .service_builder(&ServiceName::new(&name).expect("service name"))
        .publish_subscribe::<u64>()
        .create()
        .expect("a service of another type under the verdicts' name");
    let mut agent = Process::spawn(
        "agent",
        Command::new(binary("failrag-agent").expect("binary")).args(["run", "--config"]).arg(&d.config),
    )
    .expect("agent");
    let status = agent.wait(Duration::from_secs(30)).expect("the agent stops by itself");
    assert!(!status.success(), "a fatal stage error must not exit 0: {status}");
    let lines = agent.all_lines().join("\n");
    assert!(lines.contains("cannot publish verdicts"), "{lines}");
    assert!(lines.contains("a stage could not go on"), "{lines}");
    assert!(!lines.contains(log_events::AGENT_STOPPED), "not reported as a clean stop: {lines}");
}

/// Overlapping windows: with `stride = 1` a window completes at every sampled frame once the first six are in, each
/// of the last six frames — the first one still the replayed `normal` instance exactly, the later ones sliding on.
#[test]
fn a_stride_of_one_gives_a_verdict_per_sampled_frame() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let d = Deployment::new(dir.path(), "strd", &index, "threads = 2\n").expect("deployment");
    let mut config = std::fs::read_to_string(&d.config).expect("config");
    config.push_str("stride = 1\n"); // the [[camera]] table is the file's last
    std::fs::write(&d.config, config).expect("write");
    let mut agent = d.agent().expect("agent starts");
    agent.wait_for_log("stride=1", Duration::from_secs(1)).expect("the pipeline says its stride");
    let watch_out = dir.path().join("watch.jsonl");
    let mut watch = d.watch(4, 60, &watch_out).expect("watch starts");
    let _bridge = d.replay_bridge().expect("bridge");
    assert!(watch.wait(Duration::from_secs(70)).expect("watch exits").success());
    let verdicts = read_verdicts(&watch_out).expect("verdicts");
    assert_eq!(verdicts.len(), 4);
    assert_eq!(verdicts[0]["references"][0]["scenario"], SCENARIOS[0]);
    assert!(verdicts[0]["references"][0]["distance"].as_f64().expect("distance") < 1e-4, "the first window is i0");
    for (i, pair) in verdicts.windows(2).enumerate() {
        let (a, b) = (&pair[0]["window"], &pair[1]["window"]);
        assert_eq!(pair[1]["window_id"], (i + 2) as u64);
        assert_eq!(b["frames"], 6, "every window still holds N frames");
        let step =
            b["first_sequence"].as_u64().expect("seq") as i64 - a["first_sequence"].as_u64().expect("seq") as i64;
        assert!(step > 0 && step <= 2, "windows start one sampled frame apart: {a} then {b}");
        let gap_ms = (b["end_wall_ns"].as_u64().expect("t") - a["end_wall_ns"].as_u64().expect("t")) as f64 / 1e6;
        assert!((300.0..=500.0).contains(&gap_ms), "one window per 0.4 s sampled frame: {gap_ms:.0} ms");
    }
    agent.terminate().expect("SIGTERM");
    assert!(agent.wait(Duration::from_secs(15)).expect("exits").success());
}

/// An index that composes the operation of frame differences (`index build --difference`): the agent composes its
/// windows the same way — a replayed instance meets its own reference at distance ~0 (a plain composite against the
/// differences' references lies 0.004 away, nearest to another scenario, with this encoder).
#[test]
fn an_index_of_frame_differences_is_matched_by_the_live_pipeline() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = dir.path().join("difference.fidx");
    build_fixture_index_at(&index, &["--difference", "pick_place"]).expect("index build");
    let inspect = Command::new(binary("failrag-agent").expect("agent"))
        .args(["index", "inspect", "--json"])
        .arg(&index)
        .output()
        .expect("inspect");
    let report: serde_json::Value = serde_json::from_slice(&inspect.stdout).expect("json");
    assert_eq!(report["difference"], serde_json::json!(["pick_place"]));
    assert_eq!(report["format_version"], "1.4");
    let refused = Command::new(binary("failrag-agent").expect("agent"))
        .args(["index", "build", "--dataset"])
        .arg(workspace_root().join("tests/fixtures/dataset"))
        .arg("--model")
        .arg(fixture_model())
        .arg("--out")
        .arg(dir.path().join("x.fidx"))
        .args(["--difference", "welding"])
        .output()
        .expect("runs");
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--difference \"welding\""));

    let d = Deployment::new(dir.path(), "diff", &index, "").expect("deployment");
    let mut agent = d.agent().expect("agent starts");
    agent.wait_for_log("difference=true", Duration::from_secs(20)).expect("the pipeline composes differences");
    let watch_out = dir.path().join("watch.jsonl");
    let mut watch = d.watch(3, 60, &watch_out).expect("watch starts");
    let _bridge = d.replay_bridge().expect("bridge");
    assert!(watch.wait(Duration::from_secs(70)).expect("watch exits").success());
    let verdicts = read_verdicts(&watch_out).expect("verdicts");
    for (v, scenario) in verdicts.iter().zip(SCENARIOS) {
        let nearest = &v["references"][0];
        assert_eq!(nearest["scenario"], scenario, "{v}");
        assert!(nearest["distance"].as_f64().expect("distance") < 1e-5, "the replayed instance exactly: {v}");
    }
    agent.terminate().expect("SIGTERM");
    assert!(agent.wait(Duration::from_secs(15)).expect("exits").success());
}
