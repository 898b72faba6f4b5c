//! The operator's loop without the page: the capture store of a running agent, `index add` of a captured window
//! taken over by the running agent, `index add | remove` of dataset instances with their refusals, and the store's
//! budget on a full disk.

use failrag_process::log_events;
use failrag_tests::*;
use std::ffi::OsStr;
use std::path::Path;
use std::time::Duration;

const SCENARIOS: [&str; 3] = ["normal", "box_dropped", "box_upside_down"];

fn fixture(rel: &str) -> std::path::PathBuf {
    workspace_root().join("tests/fixtures/dataset/pick_place").join(rel)
}

fn os(s: &str) -> &OsStr {
    OsStr::new(s)
}

fn query_top(index: &Path, instance: &Path) -> serde_json::Value {
    let (ok, out, err) = agent_cli(&[
        os("index"),
        os("query"),
        index.as_os_str(),
        os("--model"),
        fixture_model().as_os_str(),
        instance.as_os_str(),
        os("--k"),
        os("1"),
    ])
    .expect("runs");
    assert!(ok, "{err}");
    serde_json::from_str(out.lines().next().expect("a hit")).expect("JSON")
}

#[test]
fn index_add_and_remove_keep_the_other_entries_and_the_dataset_in_step() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (dataset, index) = dataset_without(dir.path(), "box_dropped").expect("dataset and index");
    let before = std::fs::read(&index).expect("read");
    let instance = fixture("box_dropped/2.5hz/i1");
    let answer = fixture("box_dropped/ground_truth.json");
    let add = |extra: &[&OsStr]| {
        let mut args =
            vec![os("index"), os("add"), index.as_os_str(), os("--model"), fixture_model().into_os_string().leak()];
        args.extend_from_slice(extra);
        agent_cli(&args).expect("runs")
    };
    let base = [os("--instance"), instance.as_os_str(), os("--operation"), os("pick_place"), os("--rate"), os("2.5")];

    // Refusals, each naming its reason; the index is untouched by every one.
    let bad_answer = dir.path().join("bad.json");
    std::fs::write(&bad_answer, r#"{"payload": {"status": "broken"}}"#).expect("write");
    let wide = dir.path().join("wide.png");
    image::RgbImage::new(300, 200).save(&wide).expect("png");
    let trained = workspace_root().join("tests/fixtures/models/efficientnet-lite0-imagenet-not-clip.onnx");
    for (extra, want) in [
        (vec![os("--scenario"), os("box_dropped")], "is new to pick_place: give its ground truth"),
        (
            vec![os("--scenario"), os("box_dropped"), os("--answer"), bad_answer.as_os_str()],
            "does not fit pick_place's template",
        ),
        (vec![os("--scenario"), os("normal"), os("--answer"), answer.as_os_str()], "already has another ground truth"),
        (vec![os("--scenario"), os("../x"), os("--answer"), answer.as_os_str()], "scenario \"../x\""),
    ] {
        let mut args: Vec<&OsStr> = base.to_vec();
        args.extend(extra);
        let (ok, _, err) = add(&args);
        assert!(!ok && err.contains(want), "{want}: {err}");
    }
    for (source, want) in [
        (
            vec![os("--instance"), instance.as_os_str(), os("--operation"), os("welding"), os("--rate"), os("2.5")],
            "operation \"welding\" is not in the index",
        ),
        (
            vec![os("--instance"), instance.as_os_str(), os("--operation"), os("pick_place"), os("--rate"), os("1")],
            "no entries at 1 Hz",
        ),
        (
            vec![os("--instance"), wide.as_os_str(), os("--operation"), os("pick_place"), os("--rate"), os("2.5")],
            "another composition",
        ),
    ] {
        let mut args = source;
        args.extend([os("--scenario"), os("box_dropped"), os("--answer"), answer.as_os_str()]);
        let (ok, _, err) = add(&args);
        assert!(!ok && err.contains(want), "{want}: {err}");
    }
    let (ok, _, err) = agent_cli(&[
        os("index"),
        os("add"),
        index.as_os_str(),
        os("--model"),
        trained.as_os_str(),
        os("--instance"),
        instance.as_os_str(),
        os("--operation"),
        os("pick_place"),
        os("--rate"),
        os("2.5"),
        os("--scenario"),
        os("normal"),
    ])
    .expect("runs");
    assert!(!ok && err.contains("another model's vectors cannot be mixed in"), "{err}");
    assert_eq!(std::fs::read(&index).expect("read"), before, "refusals leave the index as it was");

    // The new scenario: one entry more, the others as they were, the window now found.
    let mut args: Vec<&OsStr> = base.to_vec();
    args.extend([
        os("--scenario"),
        os("box_dropped"),
        os("--answer"),
        answer.as_os_str(),
        os("--dataset"),
        dataset.as_os_str(),
        os("--json"),
    ]);
    let (ok, out, err) = add(&args);
    assert!(ok, "{err}");
    let added: serde_json::Value = serde_json::from_str(out.trim()).expect("JSON");
    assert_eq!(added["new_scenario"], true);
    assert_eq!(added["instance"], "i1");
    let (ok, out, err) = agent_cli(&[os("index"), os("inspect"), index.as_os_str(), os("--json")]).expect("runs");
    assert!(ok, "{err}");
    let inspected: serde_json::Value = serde_json::from_str(&out).expect("JSON");
    assert_eq!(added["entries"], inspected["entries"]);
    assert_eq!(added["entry"].as_u64().map(|e| e + 1), inspected["entries"].as_u64(), "appended last");
    let top = query_top(&index, &instance);
    assert_eq!((top["scenario"].as_str(), top["entry"].as_u64()), (Some("box_dropped"), added["entry"].as_u64()));
    assert!(top["distance"].as_f64().expect("distance") < 1e-4, "{top}");
    // A folder of frames was taught: its frames go into the dataset as they are (a folder, not only the composite).
    let written = dataset.join("pick_place/box_dropped/2.5hz/i1");
    assert!(written.join("frame-05.png").is_file() || written.join("frame-05.jpg").is_file(), "{}", written.display());
    assert!(dataset.join("pick_place/box_dropped/ground_truth.json").is_file());

    // A full build of the dataset now holds the taught instance, embedded to the same place.
    let rebuilt = dir.path().join("rebuilt.fidx");
    build_index(&dataset, &rebuilt, &[]).expect("rebuild");
    let top = query_top(&rebuilt, &written);
    assert_eq!((top["scenario"].as_str(), top["instance"].as_str()), (Some("box_dropped"), Some("i1")));
    assert!(top["distance"].as_f64().expect("distance") < 1e-4, "{top}");

    // Twice the same name: refused. Remove it again: the index is the first one, byte for byte.
    let (ok, _, err) = add(&args);
    assert!(!ok && err.contains("already has an instance of that name"), "{err}");
    let (ok, _, err) = agent_cli(&[
        os("index"),
        os("remove"),
        index.as_os_str(),
        os("--operation"),
        os("pick_place"),
        os("--scenario"),
        os("box_dropped"),
        os("--instance"),
        os("i1"),
        os("--dataset"),
        dataset.as_os_str(),
    ])
    .expect("runs");
    assert!(ok, "{err}");
    assert_eq!(std::fs::read(&index).expect("read"), before, "add then remove gives the old file back");
    assert!(!dataset.join("pick_place/box_dropped").exists(), "the emptied scenario folder is gone too");
    build_index(&dataset, &dir.path().join("again.fidx"), &[]).expect("the dataset still builds");
}

/// The real agent keeps its windows; one it got wrong (a scenario the index lacks) is taught with `index add
/// --window`, the agent takes the new file over, and the next window of that scenario retrieves the new entry.
#[test]
fn a_captured_window_taught_with_index_add_is_retrieved_by_the_running_agent() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (dataset, index) = dataset_without(dir.path(), "box_dropped").expect("dataset and index");
    let capture = dir.path().join("capture");
    let extra = format!("dataset = {dataset:?}\n[capture]\ndir = {capture:?}\nmax_mb = 50\n");
    let d = Deployment::new(dir.path(), "teach", &index, &extra).expect("deployment");
    let mut agent = d.agent().expect("agent starts");
    let mut tail = VerdictTail::start(&d).expect("watch");
    let _bridge = d.replay_bridge().expect("bridge");

    // Window 2 shows box_dropped, which the index does not have.
    let mut wrong = None;
    for _ in 0..6 {
        let (_, v) = tail.next(Duration::from_secs(30)).expect("verdict");
        if v["window_id"] == 2 {
            wrong = Some(v);
            break;
        }
    }
    let wrong = wrong.expect("window 2");
    assert_ne!(wrong["references"][0]["scenario"], "box_dropped");
    let key = format!("{:013}-2", wrong["window"]["start_wall_ns"].as_u64().expect("start") / 1_000_000);
    let stored = capture.join(&d.camera).join(&key);
    for _ in 0..50 {
        if stored.join("verdict-1.json").is_file() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    for f in ["window.json", "composite.png", "frame-00.jpg", "frame-05.jpg", "verdict-1.json"] {
        assert!(stored.join(f).is_file(), "{f} of {}", stored.display());
    }
    let kept: serde_json::Value =
        serde_json::from_slice(&std::fs::read(stored.join("verdict-1.json")).expect("read")).expect("JSON");
    assert_eq!(kept["window_id"], 2);
    assert_eq!(kept["references"], wrong["references"], "the stored revision is the published one");

    // The live composite (tiles made frame by frame as they arrived) is the very image `index build` and `index
    // query` compose from the same frames at once.
    let first = std::fs::read_dir(capture.join(&d.camera))
        .expect("captures")
        .flatten()
        .map(|e| e.path())
        .find(|p| p.file_name().is_some_and(|n| n.to_string_lossy().ends_with("-1")))
        .expect("window 1 kept");
    let frames = dir.path().join("window-1-frames");
    std::fs::create_dir_all(&frames).expect("mkdir");
    let replay = workspace_root().join("tests/fixtures/replay/pick_place");
    let mut names: Vec<_> = std::fs::read_dir(&replay).expect("replay").flatten().map(|e| e.path()).collect();
    names.sort();
    for p in names.iter().take(6) {
        std::fs::copy(p, frames.join(p.file_name().expect("name"))).expect("copy");
    }
    let built = dir.path().join("built.png");
    let (ok, _, err) = agent_cli(&[
        os("index"),
        os("query"),
        index.as_os_str(),
        os("--model"),
        fixture_model().as_os_str(),
        frames.as_os_str(),
        os("--save-composite"),
        built.as_os_str(),
    ])
    .expect("runs");
    assert!(ok, "{err}");
    let live = image::open(first.join("composite.png")).expect("live composite").to_rgb8();
    assert!(live == image::open(&built).expect("built composite").to_rgb8(), "live and built composites differ");

    let window = format!("{}/{key}", d.camera);
    let answer = fixture("box_dropped/ground_truth.json");
    let (ok, out, err) = agent_cli(&[
        os("index"),
        os("add"),
        os("--config"),
        d.config.as_os_str(),
        os("--window"),
        os(&window),
        os("--scenario"),
        os("box_dropped"),
        os("--answer"),
        answer.as_os_str(),
        os("--json"),
    ])
    .expect("runs");
    assert!(ok, "{err}");
    let added: serde_json::Value = serde_json::from_str(out.trim()).expect("JSON");
    assert_eq!(added["instance"], format!("{}-{key}", d.camera));
    // The window goes into the dataset with its frames and its live composite, so a full build with frame vectors
    // gives the taught entry frame vectors (frames mode retrieves it) and the composite vector it was taught with.
    let taught = dataset.join(format!("pick_place/box_dropped/2.5hz/{}-{key}", d.camera));
    for f in ["composite.png", "frame-00.jpg", "frame-05.jpg"] {
        assert!(taught.join(f).is_file(), "{f} of {}", taught.display());
    }
    let rebuilt = dir.path().join("rebuilt.fidx");
    build_index(&dataset, &rebuilt, &["--frame-vectors"]).expect("rebuild with frame vectors");
    let (ok, out, err) = agent_cli(&[os("index"), os("inspect"), rebuilt.as_os_str(), os("--json")]).expect("runs");
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(&out).expect("JSON");
    assert_eq!(report["entries"], 7, "two scenarios of three and the taught window");
    assert_eq!(report["frame_vectors"], 7 * 6, "every entry has its six frame vectors, the taught one too");
    // The same window labelled as another scenario is refused: one window, one label.
    let (ok, _, err) = agent_cli(&[
        os("index"),
        os("add"),
        os("--config"),
        d.config.as_os_str(),
        os("--window"),
        os(&window),
        os("--scenario"),
        os("normal"),
    ])
    .expect("runs");
    assert!(!ok && err.contains("already taught as \"box_dropped\""), "{err}");
    assert!(!dataset.join(format!("pick_place/normal/2.5hz/{}-{key}", d.camera)).exists());
    agent.wait_for_log(log_events::INDEX_REPLACED, Duration::from_secs(10)).expect("the agent takes the new index");

    // The next box_dropped windows (every third) retrieve the taught entry, at distance ~0: the replay repeats.
    let mut checked = 0;
    while checked < 2 {
        let (_, v) = tail.next(Duration::from_secs(30)).expect("verdict");
        if v["index"]["content_id"] != added["content_id"] {
            continue;
        }
        let id = v["window_id"].as_u64().expect("id");
        let want = SCENARIOS[((id - 1) % 3) as usize];
        assert_eq!(v["references"][0]["scenario"], want, "window {id}");
        if want == "box_dropped" {
            assert_eq!(v["references"][0]["entry"], added["entry"], "window {id}");
            assert!(v["references"][0]["distance"].as_f64().expect("d") < 1e-4, "window {id}: {v}");
            assert_eq!(v["overall_status"], "anomalous");
            checked += 1;
        }
    }
    agent.terminate().expect("SIGTERM");
    assert!(agent.wait(Duration::from_secs(15)).expect("exits").success());
}

/// Unmounts a test's tmpfs however the test ends.
struct Mounted(std::path::PathBuf);

impl Drop for Mounted {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

fn du(dir: &Path) -> u64 {
    let mut total = 0;
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let Ok(meta) = e.metadata() else { continue };
        total += if meta.is_dir() { du(&e.path()) } else { meta.len() };
    }
    total
}

/// A real full disk (a 2 MB tmpfs, filled but for 150 kB): captures fail, are counted and logged once, and no
/// verdict is lost; once there is room again the store writes again, and it stays within its 0.3 MB budget
/// throughout, evicting the oldest windows.
#[test]
fn the_capture_store_stays_within_its_budget_on_a_full_disk() {
    let dir = tempfile::tempdir().expect("tempdir");
    let disk = dir.path().join("disk");
    std::fs::create_dir_all(&disk).expect("mkdir");
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=2m", "tmpfs"])
        .arg(&disk)
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        skip("mounting a tmpfs needs root (CAP_SYS_ADMIN)");
        return;
    }
    let _unmount = Mounted(disk.clone());
    let filler = disk.join("filler");
    std::fs::write(&filler, vec![0u8; 2 * 1024 * 1024 - 150_000]).expect("fill the disk");
    let index = build_fixture_index(dir.path()).expect("index");
    let capture = disk.join("capture");
    let budget = 300_000;
    let d = Deployment::new(dir.path(), "full", &index, &format!("[capture]\ndir = {capture:?}\nmax_mb = 0.3\n"))
        .expect("deployment");
    // A window every sampled frame, so the disk fills in seconds.
    let mut config = std::fs::read_to_string(&d.config).expect("config");
    config.push_str("stride = 1\n");
    std::fs::write(&d.config, config).expect("config");
    let mut agent = d.agent().expect("agent starts");
    let mut tail = VerdictTail::start(&d).expect("watch");
    let _bridge = d.replay_bridge().expect("bridge");

    let mut last_id = 0;
    let mut read = |n: usize, tail: &mut VerdictTail| {
        for _ in 0..n {
            let (_, v) = tail.next(Duration::from_secs(30)).expect("verdicts go on whatever the disk does");
            let id = v["window_id"].as_u64().expect("id");
            assert!(last_id == 0 || id == last_id + 1, "window {id} after {last_id}: a verdict was lost");
            last_id = id;
            let used = du(&capture);
            assert!(used <= budget, "the store holds {used} bytes, over its budget of {budget}");
        }
    };
    read(12, &mut tail);
    agent.wait_for_log(log_events::CAPTURE_FAILING, Duration::from_secs(10)).expect("the full disk is logged");
    assert!(agent.seen.iter().any(|l| l.contains("No space left on device")), "the log says why");

    std::fs::remove_file(&filler).expect("room again");
    agent.wait_for_log(log_events::CAPTURE_RECOVERED, Duration::from_secs(20)).expect("writes again");
    read(15, &mut tail);
    agent.terminate().expect("SIGTERM");
    assert!(agent.wait(Duration::from_secs(15)).expect("exits").success());
    agent.drain();
    assert_eq!(agent.count_logged(log_events::CAPTURE_FAILING), 1, "logged once per change of state, not per window");
    let windows: Vec<_> = std::fs::read_dir(capture.join(&d.camera)).expect("camera folder").flatten().collect();
    assert!(windows.len() >= 2, "windows kept after recovery: {}", windows.len());
    for w in &windows {
        let name = w.file_name().to_string_lossy().into_owned();
        assert!(!name.starts_with(".tmp-"), "a half-written window was left: {name}");
        assert!(
            w.path().join("verdict-1.json").is_file() && w.path().join("composite.png").is_file(),
            "{name} is whole"
        );
    }
    let counters = agent.seen.iter().rev().find(|l| l.contains("capture counters")).expect("capture counters at stop");
    assert!(!counters.contains("failed=0"), "{counters}");
}
