//! Replacing the index while the agent runs: a sound new file takes over between windows without a restart and
//! without losing a window; a corrupt one, or one whose vectors are prepared otherwise (raw instead of unit), is
//! refused and the old index stays in service; SIGHUP forces a reload.

use failrag_process::log_events;
use failrag_tests::*;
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
    let raw = dir.path().join("raw.fidx");
    build_fixture_index_at(&raw, &["--embeddings", "raw"]).expect("index C, raw vectors");

    let d = Deployment::new(dir.path(), "hot", &live, "").expect("deployment");
    let mut agent = d.agent().expect("agent starts");
    let watch_out = dir.path().join("watch.jsonl");
    let mut watch = d.watch(7, 90, &watch_out).expect("watch starts");
    let _bridge = d.replay_bridge().expect("bridge");

    agent.wait_for_log(&format!(" {} camera=", log_events::VERDICT), Duration::from_secs(20)).expect("first verdict");
    std::fs::rename(&replacement, &live).expect("atomic replacement");
    agent.wait_for_log(log_events::INDEX_REPLACED, Duration::from_secs(5)).expect("new index taken");

    let garbage = dir.path().join("garbage.tmp");
    std::fs::write(&garbage, b"FAILRAGX but nothing else that makes an index").expect("write");
    std::fs::rename(&garbage, &live).expect("replace with garbage");
    agent.wait_for_log(log_events::INDEX_REFUSED, Duration::from_secs(5)).expect("bad file refused");
    signal(agent.child.id(), "HUP").expect("SIGHUP");
    agent
        .wait_for_logged(log_events::INDEX_REFUSED, 2, Duration::from_secs(5))
        .expect("SIGHUP forces a reload attempt");
    assert!(
        agent.seen.iter().any(|l| l.contains("new index refused") && l.contains("trigger=SIGHUP")),
        "the second refusal was the SIGHUP's"
    );
    // A sound index whose vectors are prepared otherwise than the running embedder's queries: refused too.
    std::fs::rename(&raw, &live).expect("replace with the raw index");
    agent.wait_for_logged(log_events::INDEX_REFUSED, 3, Duration::from_secs(5)).expect("raw index refused");
    assert!(agent.seen.iter().any(|l| l.contains("holds raw embeddings")), "the refusal says why");

    assert!(watch.wait(Duration::from_secs(90)).expect("watch exits").success());
    let verdicts = read_verdicts(&watch_out).expect("JSON lines");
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
}

/// `cp new.fidx live.fidx` rewrites the served file in place: it is truncated first, then written. A reader that
/// mapped the file would die of SIGBUS at its next search. Here the file is truncated and left so for two windows,
/// then `cp` writes the new index over it: the agent keeps serving its own copy, refuses the empty file, takes the
/// finished one, and no window is lost.
#[test]
fn an_index_rewritten_in_place_under_the_agent_is_survived() {
    let dir = tempfile::tempdir().expect("tempdir");
    let live = dir.path().join("live.fidx");
    build_fixture_index_at(&live, &[]).expect("index A");
    let replacement = dir.path().join("b.fidx");
    build_fixture_index_at(&replacement, &["--f16"]).expect("index B");
    let (id_a, id_b) = (content_id(&live).expect("A"), content_id(&replacement).expect("B"));

    let d = Deployment::new(dir.path(), "cpi", &live, "").expect("deployment");
    let mut agent = d.agent().expect("agent starts");
    let watch_out = dir.path().join("watch.jsonl");
    let mut watch = d.watch(8, 90, &watch_out).expect("watch starts");
    let _bridge = d.replay_bridge().expect("bridge");
    agent.wait_for_log(&format!(" {} camera=", log_events::VERDICT), Duration::from_secs(20)).expect("first verdict");

    let served = std::fs::OpenOptions::new().write(true).open(&live).expect("open in place");
    served.set_len(0).expect("truncate in place, as cp's O_TRUNC does");
    drop(served);
    agent.wait_for_log(log_events::INDEX_REFUSED, Duration::from_secs(5)).expect("the empty file is refused");
    agent.drain();
    let verdicts_then = agent.count_logged(&format!(" {} camera=", log_events::VERDICT));
    agent
        .wait_for_logged(&format!(" {} camera=", log_events::VERDICT), verdicts_then + 2, Duration::from_secs(20))
        .expect("windows go on being searched while the file is empty");
    let status = std::process::Command::new("cp").arg(&replacement).arg(&live).status().expect("cp");
    assert!(status.success());
    agent.wait_for_log(log_events::INDEX_REPLACED, Duration::from_secs(5)).expect("the finished file is taken");

    assert!(watch.wait(Duration::from_secs(90)).expect("watch exits").success());
    assert!(agent.child.try_wait().expect("status").is_none(), "the agent survived the rewrite");
    let verdicts = read_verdicts(&watch_out).expect("JSON lines");
    assert_eq!(verdicts.len(), 8);
    for (i, v) in verdicts.iter().enumerate() {
        assert_eq!(v["window_id"], (i + 1) as u64, "no window lost");
        assert_eq!(v["references"][0]["scenario"], SCENARIOS[i % 3], "window {}", i + 1);
    }
    assert_eq!(verdicts[0]["index"]["content_id"], id_a.as_str());
    assert_eq!(verdicts[7]["index"]["content_id"], id_b.as_str(), "index B serves after the cp");
    agent.terminate().expect("SIGTERM");
    assert!(agent.wait(Duration::from_secs(15)).expect("exits").success());
}
