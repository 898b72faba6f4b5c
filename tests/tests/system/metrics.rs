//! Prometheus metrics of the real bridge and agent while the pipeline runs: scraped over HTTP, the agent's verdict
//! counts equal the verdicts a client received (by status, mode and finality), its frames and the bridge's agree,
//! the histograms count what was published, and the official Python `prometheus_client` parser reads both pages
//! with the types the names promise. A listen address off loopback is refused by `config check`.

use failrag_tests::*;
use std::collections::BTreeMap;
use std::process::Command;
use std::time::{Duration, Instant};

/// The value of the sample `name{labels}` (labels as written, in order), if the page has it.
fn sample(page: &str, series: &str) -> Option<f64> {
    page.lines()
        .find_map(|l| l.strip_prefix(series).and_then(|rest| rest.strip_prefix(' ')).and_then(|v| v.parse().ok()))
}

/// Every sample of metric `name` (any labels), summed.
fn sum_of(page: &str, name: &str) -> f64 {
    page.lines()
        .filter(|l| l.starts_with(&format!("{name}{{")) || l.starts_with(&format!("{name} ")))
        .filter_map(|l| l.rsplit(' ').next().and_then(|v| v.parse::<f64>().ok()))
        .sum()
}

fn scrape(port: u16) -> String {
    let (status, body) = http(&format!("127.0.0.1:{port}"), "GET", "/metrics", "").expect("scrape");
    assert_eq!(status, 200, "{body}");
    body
}

/// The page as Python's prometheus_client reads it: {family name: [type, number of samples]}.
fn parsed_by_python(page: &str) -> serde_json::Value {
    let script = "import json, sys\nfrom prometheus_client.parser import text_string_to_metric_families as parse\n\
                  print(json.dumps({f.name: [f.type, len(f.samples)] for f in parse(sys.stdin.read())}))";
    let mut child = Command::new("python3")
        .args(["-c", script])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python3 runs");
    std::io::Write::write_all(&mut child.stdin.take().expect("stdin"), page.as_bytes()).expect("page to python");
    let out = child.wait_with_output().expect("python3 ends");
    assert!(out.status.success(), "the parser refused the page: {}\n{page}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("JSON")
}

#[test]
fn the_agent_and_the_bridge_are_scraped_while_the_pipeline_runs() {
    let python_client = Command::new("python3").args(["-c", "import prometheus_client"]).output();
    if !python_client.is_ok_and(|o| o.status.success()) {
        skip("the Python package prometheus_client is not installed (pip install prometheus_client)");
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "met", &index, "").expect("deployment");
    let (agent_port, bridge_port) = (free_port().expect("port"), free_port().expect("port"));

    let base = std::fs::read_to_string(&d.config).expect("config");
    std::fs::write(&d.config, format!("{base}[metrics]\nlisten = \"0.0.0.0:{agent_port}\"\n")).expect("config");
    let check = Command::new(binary("failrag-agent").expect("agent")).args(["config", "check"]).arg(&d.config).output();
    let err = String::from_utf8_lossy(&check.as_ref().expect("config check runs").stderr).into_owned();
    assert!(!check.expect("ran").status.success() && err.contains("must be loopback"), "{err}");
    std::fs::write(&d.config, format!("{base}[metrics]\nlisten = \"127.0.0.1:{agent_port}\"\n")).expect("config");

    let mut agent = d.agent().expect("agent starts");
    assert!(agent.seen.iter().any(|l| l.contains(&format!("metrics on http://127.0.0.1:{agent_port}/metrics"))));
    let before = scrape(agent_port);
    assert_eq!(sum_of(&before, "failrag_agent_verdicts_total"), 0.0, "{before}");
    assert!(sample(&before, "failrag_agent_index_entries").is_some_and(|n| n >= 3.0), "{before}");

    let mut tail = VerdictTail::start(&d).expect("watch");
    let replay = workspace_root().join("tests/fixtures/replay/pick_place");
    let mut bridge = Process::spawn(
        "bridge",
        Command::new(binary("failrag-camera-bridge").expect("bridge"))
            .args(["--camera", &d.camera, "--fps", "2.5", "--loop", "--wait-for-subscriber", "10"])
            .args(["--ipc-prefix", &d.prefix, "--metrics", &format!("127.0.0.1:{bridge_port}")])
            .arg("--source")
            .arg(format!("dir:{}", replay.display())),
    )
    .expect("bridge");
    for _ in 0..4 {
        tail.next(Duration::from_secs(40)).expect("a verdict");
    }
    let bridge_page = scrape(bridge_port);
    let published = sample(&bridge_page, &format!("failrag_bridge_frames_published_total{{camera=\"{}\"}}", d.camera));
    let published = published.expect("published frames");
    assert!(published >= 4.0, "{bridge_page}");
    let last = sample(&bridge_page, &format!("failrag_bridge_last_frame_timestamp_seconds{{camera=\"{}\"}}", d.camera));
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).expect("clock").as_secs_f64();
    assert!(last.is_some_and(|t| (now - t).abs() < 5.0), "the last frame is recent: {last:?} against {now}");

    // Stop the frames, let the windows in flight come out, then the counts must be exactly what the client saw.
    bridge.terminate().expect("SIGTERM bridge");
    let _ = bridge.wait(Duration::from_secs(10));
    while tail.next(Duration::from_secs(4)).is_ok() {}
    let page = scrape(agent_port);
    let cam = &d.camera;
    let mut tally: BTreeMap<(String, String, bool), usize> = BTreeMap::new();
    for (_, v) in &tail.seen {
        let key = (
            v["overall_status"].as_str().unwrap_or("?").to_string(),
            v["mode"].as_str().unwrap_or("?").to_string(),
            v["final"] == true,
        );
        *tally.entry(key).or_default() += 1;
    }
    for ((status, mode, is_final), n) in &tally {
        let series = format!(
            "failrag_agent_verdicts_total{{camera=\"{cam}\",status=\"{status}\",mode=\"{mode}\",final=\"{is_final}\"}}"
        );
        assert_eq!(sample(&page, &series), Some(*n as f64), "{series} in\n{page}");
    }
    let received = tail.seen.len() as f64;
    assert_eq!(sum_of(&page, "failrag_agent_verdicts_total"), received, "no verdict the client did not see");
    let finals = tail.seen.iter().filter(|(_, v)| v["final"] == true).count() as f64;
    assert_eq!(
        sample(&page, &format!("failrag_agent_vlm_outcomes_total{{camera=\"{cam}\",state=\"disabled\"}}")),
        Some(finals)
    );
    let latency = format!("failrag_agent_verdict_latency_seconds_count{{camera=\"{cam}\",revision=\"1\"}}");
    assert_eq!(sample(&page, &latency), Some(received), "one latency per revision 1 (VLM off: the only revision)");
    let embeds = format!("failrag_agent_stage_duration_seconds_count{{camera=\"{cam}\",stage=\"embed\"}}");
    assert_eq!(sample(&page, &embeds), Some(received));
    let frames = sample(&page, &format!("failrag_agent_frames_received_total{{camera=\"{cam}\"}}")).expect("frames");
    assert!(frames >= published, "the agent received every frame the bridge had published at the first scrape");
    let windows = sample(&page, &format!("failrag_agent_windows_total{{camera=\"{cam}\"}}")).expect("windows");
    assert!(windows >= received, "{page}");
    assert!(page.contains("failrag_agent_model_info{name=\""), "{page}");

    let families = parsed_by_python(&page);
    for (name, kind) in [
        ("failrag_agent_verdicts", "counter"),
        ("failrag_agent_frames_received", "counter"),
        ("failrag_agent_dropped", "counter"),
        ("failrag_agent_stage_duration_seconds", "histogram"),
        ("failrag_agent_verdict_latency_seconds", "histogram"),
        ("failrag_agent_index_entries", "gauge"),
        ("failrag_agent_model_info", "gauge"),
    ] {
        assert_eq!(families[name][0], kind, "{name} in {families}");
        assert!(families[name][1].as_u64().is_some_and(|n| n > 0), "{name} has samples: {families}");
    }
    let families = parsed_by_python(&bridge_page);
    assert_eq!(families["failrag_bridge_frames_published"][0], "counter", "{families}");
    assert_eq!(families["failrag_bridge_frames_dropped"][1], 2, "two reasons: {families}");

    // The Grafana dashboard asks only for metrics that exist (the VLM host's state needs a [vlm] section).
    let dashboard =
        std::fs::read_to_string(workspace_root().join("deploy/grafana/failrag-dashboard.json")).expect("json");
    let dashboard: serde_json::Value = serde_json::from_str(&dashboard).expect("the dashboard is JSON");
    let panels = dashboard["panels"].as_array().expect("panels");
    assert!(panels.len() >= 8);
    for expr in
        panels.iter().flat_map(|p| p["targets"].as_array().into_iter().flatten()).filter_map(|t| t["expr"].as_str())
    {
        for name in expr.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).filter(|w| w.starts_with("failrag_"))
        {
            let base = ["_bucket", "_count", "_sum"].iter().fold(name, |n, s| n.strip_suffix(s).unwrap_or(n));
            let on_a_page = [&page, &bridge_page].iter().any(|p| p.contains(&format!("# TYPE {base} ")));
            assert!(
                on_a_page || base == "failrag_agent_vlm_host_state",
                "the dashboard's {name} is on no page ({expr})"
            );
        }
    }

    agent.terminate().expect("SIGTERM agent");
    let t = Instant::now();
    assert!(agent.wait(Duration::from_secs(20)).expect("agent exits").success());
    assert!(t.elapsed() < Duration::from_secs(20));
    assert!(std::net::TcpStream::connect(("127.0.0.1", agent_port)).is_err(), "the endpoint closed with the agent");
}
