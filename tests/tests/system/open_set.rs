//! The open-set rule live: a failure nobody has taught (the fixture's `box_dropped`, left out of the index) matches
//! nothing in memory — its verdict names no scenario, says which was nearest, and the VLM is told — while the
//! scenarios the index knows are named as before.

use failrag_tests::*;
use std::time::Duration;

const SCENARIOS: [&str; 3] = ["normal", "box_dropped", "box_upside_down"];

/// Replayed windows of a taught scenario are its references' own frames (distance ~0); `box_dropped` lies ~4.5e-4
/// from anything left in the index under the fixture's untrained encoder. The threshold sits between.
const MAX_DISTANCE: f32 = 5e-5;

#[test]
fn a_failure_nobody_taught_matches_nothing_names_the_nearest_and_the_vlm_is_told() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (_dataset, index) = dataset_without(dir.path(), "box_dropped").expect("dataset and index");
    let emu = OllamaEmulator::start(0, &[]).expect("emulator");
    let extra = format!(
        "[vlm]\nurl = {:?}\nmodel = \"qwen2.5vl:7b\"\ndeadline_s = 10\n\
         [[operation.pick_place.open_set]]\nrate_hz = 2.5\nmetric = \"cosine\"\nmode = \"composite\"\nmax_distance = {MAX_DISTANCE:?}\n",
        emu.url()
    );
    let d = Deployment::new(dir.path(), "openset", &index, &extra).expect("deployment");
    let mut agent = d.agent().expect("agent starts");
    let mut tail = VerdictTail::start(&d).expect("watch");
    let _bridge = d.replay_bridge().expect("bridge");
    agent.wait_for_log(failrag_process::log_events::VLM_HOST_READY, Duration::from_secs(20)).expect("VLM ready");
    let (mut unmatched, mut matched) = (0, 0);
    for _ in 0..6 {
        let (first, last, _) = tail.next_window(Duration::from_secs(40)).expect("a window");
        let id = first["window_id"].as_u64().expect("id");
        let scenario = SCENARIOS[((id - 1) % 3) as usize];
        let check = &first["retrieval"]["open_set"];
        let nearest = first["references"][0]["distance"].as_f64().expect("a nearest reference");
        assert_eq!(check["max_distance"].as_f64().map(|d| d as f32), Some(MAX_DISTANCE), "{first}");
        assert_eq!(check["nearest_scenario"], first["references"][0]["scenario"]);
        if scenario == "box_dropped" {
            unmatched += 1;
            assert_eq!(check["matched"], false, "window {id} at {nearest}: {first}");
            assert!(nearest > f64::from(MAX_DISTANCE));
            assert_eq!(first["overall_status"], "unknown");
            for (name, o) in first["objects"].as_object().expect("objects") {
                assert_eq!(
                    (o["status"].as_str(), o["sub_failure"].as_str()),
                    (Some("unknown"), Some("unmatched")),
                    "{name}"
                );
                let reason = o["reason"].as_str().expect("reason");
                assert!(
                    reason.contains("nothing in memory matched")
                        && reason.contains(check["nearest_scenario"].as_str().expect("s")),
                    "{reason}"
                );
            }
            // The VLM's revision keeps the check: a client sees that memory matched nothing, whatever the VLM said.
            assert_eq!(last["retrieval"]["open_set"]["matched"], false, "{last}");
        } else {
            matched += 1;
            assert_eq!(check["matched"], true, "window {id} ({scenario}) at {nearest}: {first}");
            assert_eq!(first["retrieval"]["winner"], scenario);
            assert_ne!(first["overall_status"], "unknown", "{first}");
        }
        assert_eq!(last["vlm"]["state"], "answered", "{last}");
    }
    assert_eq!((unmatched, matched), (2, 4));
    // The chats: the unmatched windows' requests say so, the others do not.
    let stats = emu.stats().expect("stats");
    let requests: Vec<&str> =
        stats["recent_requests"].as_array().expect("recent").iter().filter_map(|r| r.as_str()).collect();
    let told = requests.iter().filter(|r| r.contains("Nothing in the labelled memory matched this window")).count();
    assert!(told >= 2 && requests.len() - told >= 4, "{told} of {} told: {requests:#?}", requests.len());
    agent.terminate().expect("SIGTERM");
    assert!(agent.wait(Duration::from_secs(20)).expect("exits").success());
}
