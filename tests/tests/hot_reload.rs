//! Replacing the index while the agent runs: a sound new file takes over between windows without a restart and
//! without losing a window; a corrupt one is refused and the old index stays in service; SIGHUP forces a reload.

use failrag_tests::*;
use std::process::Command;
use std::time::Duration;

const SCENARIOS: [&str; 3] = ["normal", "box_dropped", "box_upside_down"];

#[test]
fn the_index_is_replaced_between_windows_and_a_bad_file_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let live = dir.path().join("live.fidx");
    build_fixture_index_at(&live, &[]).expect("index A");
    let replacement = dir.path().join("b.fidx");
    build_fixture_index_at(&replacement, &["--f16"]).expect("index B");
    let (id_a, id_b) = (content_id(&live).expect("A"), content_id(&replacement).expect("B"));
    assert_ne!(id_a, id_b, "f16 storage gives a different content id");

    let prefix = unique_prefix("hot");
    let camera = format!("hot{}", std::process::id());
    let config = dir.path().join("agent.toml");
    std::fs::write(
        &config,
        format!(
            "model = {:?}\nindex = {live:?}\nipc_prefix = {prefix:?}\n[[camera]]\nname = {camera:?}\noperation = \"pick_place\"\nrate_hz = 2.5\n",
            fixture_model()
        ),
    )
    .expect("config");
    let agent_bin = binary("failrag-agent").expect("agent binary");
    let mut agent = Process::spawn("agent", Command::new(&agent_bin).args(["run", "--config"]).arg(&config)).expect("agent");
    agent.wait_for_log("agent running", Duration::from_secs(30)).expect("agent starts");
    let watch_out = dir.path().join("watch.jsonl");
    let mut watch = Process::spawn(
        "watch",
        Command::new(&agent_bin)
            .args(["watch", "--camera", &camera, "--ipc-prefix", &prefix, "--count", "7", "--timeout", "90"])
            .stdout(std::fs::File::create(&watch_out).expect("stdout file")),
    )
    .expect("watch");
    watch.wait_for_log("watching verdicts", Duration::from_secs(10)).expect("watch starts");
    let _bridge = Process::spawn(
        "bridge",
        Command::new(binary("failrag-camera-bridge").expect("bridge binary"))
            .args(["--camera", &camera, "--fps", "2.5", "--loop", "--wait-for-subscriber", "10", "--ipc-prefix", &prefix])
            .arg("--source")
            .arg(format!("dir:{}", workspace_root().join("tests/fixtures/replay/pick_place").display())),
    )
    .expect("bridge");

    agent.wait_for_log(" verdict camera=", Duration::from_secs(20)).expect("first verdict");
    std::fs::rename(&replacement, &live).expect("atomic replacement");
    agent.wait_for_log("index replaced", Duration::from_secs(5)).expect("new index taken");

    let garbage = dir.path().join("garbage.tmp");
    std::fs::write(&garbage, b"FAILRAGX but nothing else that makes an index").expect("write");
    std::fs::rename(&garbage, &live).expect("replace with garbage");
    agent.wait_for_log("new index refused", Duration::from_secs(5)).expect("bad file refused");
    signal(agent.child.id(), "HUP").expect("SIGHUP");
    agent.wait_for_logged("new index refused", 2, Duration::from_secs(5)).expect("SIGHUP forces a reload attempt");
    assert!(
        agent.seen.iter().any(|l| l.contains("new index refused") && l.contains("trigger=SIGHUP")),
        "the second refusal was the SIGHUP's"
    );

    assert!(watch.wait(Duration::from_secs(90)).expect("watch exits").success());
    let verdicts: Vec<serde_json::Value> = std::fs::read_to_string(&watch_out)
        .expect("output")
        .lines()
        .map(|l| serde_json::from_str(l).expect("JSON line"))
        .collect();
    assert_eq!(verdicts.len(), 7);
    for (i, v) in verdicts.iter().enumerate() {
        assert_eq!(v["window_id"], (i + 1) as u64, "no window lost across the replacements");
        assert_eq!(v["references"][0]["scenario"], SCENARIOS[i % 3], "window {}", i + 1);
        let id = v["index"]["content_id"].as_str().expect("content id");
        assert!(id == id_a || id == id_b, "verdict from an unknown index {id}");
    }
    assert_eq!(verdicts[0]["index"]["content_id"], id_a.as_str());
    assert_eq!(verdicts[6]["index"]["content_id"], id_b.as_str(), "the refused file did not displace index B");

    agent.terminate().expect("SIGTERM");
    assert!(agent.wait(Duration::from_secs(15)).expect("exits").success());
    remove_global_mgmt(&prefix);
}
