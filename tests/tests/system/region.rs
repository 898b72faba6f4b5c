//! A region of interest live: an index built with `--roi` records the region its references' frames were cropped
//! to; the agent crops every live frame alike before it is tiled (the captured composite is the very image
//! `index query` composes of the same frames) and before it is embedded alone (frame-by-frame retrieval names each
//! replayed scenario at distance ~0); the capture store keeps the whole frames with the region, and a captured
//! window is taught back. A camera `roi` over references of whole frames is refused before anything starts.

use failrag_tests::*;
use std::ffi::OsStr;
use std::process::Command;
use std::time::Duration;

const SCENARIOS: [&str; 3] = ["normal", "box_dropped", "box_upside_down"];
const REGION: &str = "0.2,0.1,0.6,0.8";

fn os(s: &str) -> &OsStr {
    OsStr::new(s)
}

#[test]
fn live_frames_are_cropped_as_the_index_cropped_its_references() {
    let dir = tempfile::tempdir().expect("tempdir");
    let plain = build_fixture_index(dir.path()).expect("index of whole frames");
    let d = Deployment::new(dir.path(), "roi", &plain, "").expect("deployment");
    let base = std::fs::read_to_string(&d.config).expect("config");
    std::fs::write(&d.config, format!("{base}roi = [{REGION}]\n")).expect("config");
    let check = Command::new(binary("failrag-agent").expect("agent")).args(["config", "check"]).arg(&d.config).output();
    let check = check.expect("config check runs");
    let err = String::from_utf8_lossy(&check.stderr);
    assert!(!check.status.success() && err.contains("whole frames") && err.contains("--roi pick_place="), "{err}");

    let cropped = dir.path().join("cropped.fidx");
    build_fixture_index_at(&cropped, &["--roi", &format!("pick_place={REGION}"), "--frame-vectors"]).expect("index");
    let (ok, out, err) = agent_cli(&[os("index"), os("inspect"), cropped.as_os_str(), os("--json")]).expect("runs");
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(&out).expect("JSON");
    assert_eq!(report["format_version"], "1.4");
    assert_eq!(report["regions"][0]["region"], serde_json::json!({"x": 0.2, "y": 0.1, "width": 0.6, "height": 0.8}));

    let capture = dir.path().join("capture");
    let config = base.replace(&format!("{plain:?}"), &format!("{cropped:?}"));
    std::fs::write(
        &d.config,
        format!("{config}[capture]\ndir = {capture:?}\nmax_mb = 50\n[operation.pick_place]\nretrieval = \"frames\"\n"),
    )
    .expect("config");
    let check = Command::new(binary("failrag-agent").expect("agent")).args(["config", "check"]).arg(&d.config).output();
    let check = check.expect("config check runs");
    let said = String::from_utf8_lossy(&check.stdout);
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    assert!(said.contains(&format!("frames cropped to the region {REGION}")) && said.contains("the index's"), "{said}");

    let mut agent = d.agent().expect("agent starts");
    assert!(agent.seen.iter().any(|l| l.contains(REGION)), "the plan is logged with its region");
    let watch_out = dir.path().join("watch.jsonl");
    let mut watch = d.watch(3, 60, &watch_out).expect("watch starts");
    let mut bridge = d.replay_bridge().expect("bridge");
    assert!(watch.wait(Duration::from_secs(70)).expect("watch exits").success());
    let verdicts = read_verdicts(&watch_out).expect("verdicts");
    for (v, scenario) in verdicts.iter().zip(SCENARIOS) {
        assert_eq!(v["references"][0]["scenario"], scenario, "{v}");
        // Each live frame, cropped, against its own cropped reference frame.
        assert!(v["references"][0]["distance"].as_f64().expect("distance") < 1e-4, "{v}");
    }
    bridge.terminate().expect("SIGTERM bridge");
    let _ = bridge.wait(Duration::from_secs(10));

    // The first window as the store keeps it: whole frames, the region, and the composite of the cropped tiles,
    // which is what `index query` composes of the same six frames with this index (and not with the plain one).
    let key = format!("{:013}-1", verdicts[0]["window"]["start_wall_ns"].as_u64().expect("start") / 1_000_000);
    let stored = capture.join(&d.camera).join(&key);
    for _ in 0..50 {
        if stored.join("verdict-1.json").is_file() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(stored.join("window.json")).expect("window.json")).expect("JSON");
    assert_eq!(meta["region"], report["regions"][0]["region"], "{meta}");
    let replay = workspace_root().join("tests/fixtures/replay/pick_place");
    let frame = image::open(stored.join("frame-00.jpg")).expect("stored frame");
    let mut names: Vec<_> = std::fs::read_dir(&replay).expect("replay").flatten().map(|e| e.path()).collect();
    names.sort();
    let source = image::open(&names[0]).expect("replayed frame");
    let aspect = |w: u32, h: u32| w as f64 / h as f64;
    assert!((aspect(frame.width(), frame.height()) - aspect(source.width(), source.height())).abs() < 0.02, "whole");
    let frames = dir.path().join("window-1-frames");
    std::fs::create_dir_all(&frames).expect("mkdir");
    for p in names.iter().take(6) {
        std::fs::copy(p, frames.join(p.file_name().expect("name"))).expect("copy");
    }
    let composed = |index: &std::path::Path, png: &std::path::Path| {
        let (ok, _, err) = agent_cli(&[
            os("index"),
            os("query"),
            index.as_os_str(),
            os("--model"),
            fixture_model().as_os_str(),
            frames.as_os_str(),
            os("--save-composite"),
            png.as_os_str(),
        ])
        .expect("runs");
        assert!(ok, "{err}");
        image::open(png).expect("composite").to_rgb8()
    };
    let live = image::open(stored.join("composite.png")).expect("live composite").to_rgb8();
    assert!(live == composed(&cropped, &dir.path().join("cropped.png")), "the live crop is the index's");
    assert!(live != composed(&plain, &dir.path().join("plain.png")), "and not the whole frames'");

    // Taught back: the window's stored frames are cropped as the live frame embedder cropped them.
    let (ok, out, err) = agent_cli(&[
        os("index"),
        os("add"),
        os("--config"),
        d.config.as_os_str(),
        os("--window"),
        os(&format!("{}/{key}", d.camera)),
        os("--scenario"),
        os("normal"),
        os("--json"),
    ])
    .expect("runs");
    assert!(ok, "{err}");
    let added: serde_json::Value = serde_json::from_str(out.trim()).expect("JSON");
    let (ok, out, _) = agent_cli(&[os("index"), os("inspect"), cropped.as_os_str(), os("--json")]).expect("runs");
    let after: serde_json::Value = serde_json::from_str(&out).expect("JSON");
    assert!(ok && after["entries"] == report["entries"].as_u64().expect("n") + 1, "{added}");
    assert_eq!(after["regions"], report["regions"], "the taught index keeps the region");
    agent.terminate().expect("SIGTERM agent");
    assert!(agent.wait(Duration::from_secs(15)).expect("agent exits").success());
}
