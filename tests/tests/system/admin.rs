//! What an administrator of the industrial PC relies on (#34): one config file names each camera once (the bridge
//! reads its `[camera.source]`), a refused config exits 78 so systemd stops the unit instead of restarting it, and
//! under journald every line carries its priority and its camera as journal fields.

use failrag_tests::*;
use std::os::unix::net::UnixDatagram;
use std::process::Command;
use std::time::Duration;

fn agent() -> Command {
    Command::new(binary("failrag-agent").expect("agent"))
}

fn bridge() -> Command {
    Command::new(binary("failrag-camera-bridge").expect("bridge"))
}

/// A config, model or index the agent refuses, and a camera the bridge cannot take from the config, exit 78
/// (EX_CONFIG) with the reason on the last line; the units stop on 78 rather than restart.
#[test]
fn a_refused_config_exits_78_with_its_reason_and_the_units_stop_on_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "x78", &index, "").expect("deployment");
    let broken = dir.path().join("broken.toml");
    let good = std::fs::read_to_string(&d.config).expect("config");
    let cases = [
        ("unparsable", "model = \n".to_string(), "parsing config"),
        (
            "missing model",
            good.replace(&format!("{:?}", fixture_model()), "\"/nonexistent/model.onnx\""),
            "key `model`",
        ),
        ("corrupt index", good.replace(&format!("{index:?}"), &format!("{:?}", dir.path().join("bad.fidx"))), "index"),
        ("bad source", format!("{good}[camera.source]\nurl = \"ftp://camera\"\n"), "[camera.source] url"),
    ];
    std::fs::write(dir.path().join("bad.fidx"), b"FAILRAGX but not an index").expect("write");
    for (what, text, reason) in cases {
        std::fs::write(&broken, text).expect("write");
        let out = agent().args(["run", "--config"]).arg(&broken).output().expect("runs");
        let log = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(78), "{what}: {log}");
        assert!(log.contains("refused at start-up") && log.contains(reason), "{what}: {log}");
    }
    // The bridge: a camera the config does not name, one without a source section, a source it cannot open.
    let out = bridge().args(["--config"]).arg(&d.config).args(["--camera", "nocamera"]).output().expect("runs");
    assert_eq!(out.status.code(), Some(78), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no [[camera]] is named \"nocamera\""));
    let out = bridge().args(["--config"]).arg(&d.config).args(["--camera", &d.camera]).output().expect("runs");
    assert_eq!(out.status.code(), Some(78));
    assert!(String::from_utf8_lossy(&out.stderr).contains("has no [camera.source] section"));
    let out = bridge().args(["--camera", "c1", "--source", "dir:/nonexistent/frames"]).output().expect("runs");
    assert_eq!(out.status.code(), Some(78), "{}", String::from_utf8_lossy(&out.stderr));
    // A bad command line stays clap's 2, and a unit restarts on anything but 78.
    let out = bridge().args(["--camera", "c1", "--fps"]).output().expect("runs");
    assert_eq!(out.status.code(), Some(2));
    for unit in
        ["failrag-agent.service", "failrag-camera-bridge@.service", "failrag-mqtt.service", "failrag-opcua.service"]
    {
        let text = std::fs::read_to_string(workspace_root().join("deploy/systemd").join(unit)).expect("unit");
        assert!(text.lines().any(|l| l == "RestartPreventExitStatus=78"), "{unit}");
        assert!(text.lines().any(|l| l == "Restart=always"), "{unit}");
    }
}

/// One file for agent and cameras: the bridge started with `--config agent.toml --camera NAME` publishes from the
/// camera's `[camera.source]` (and the config's `ipc_prefix`), and the agent's verdicts come; `config check`
/// refuses a section the bridge would refuse, and one whose fps is below the camera's rate.
#[test]
fn the_bridge_takes_its_camera_from_the_agents_config() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "one", &index, "").expect("deployment");
    let replay = workspace_root().join("tests/fixtures/replay/pick_place");
    let mut text = std::fs::read_to_string(&d.config).expect("config");
    text.push_str(&format!("[camera.source]\nurl = \"dir:{}\"\nfps = 2.5\nloop = true\n", replay.display()));
    std::fs::write(&d.config, &text).expect("write");
    let check = agent().args(["config", "check"]).arg(&d.config).output().expect("runs");
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));

    let _agent = d.agent().expect("agent");
    let out = dir.path().join("verdicts.jsonl");
    let mut watch = d.watch(1, 60, &out).expect("watch");
    let mut cmd = bridge();
    cmd.args(["--config"]).arg(&d.config).args(["--camera", &d.camera, "--wait-for-subscriber", "10"]);
    let mut bridge = Process::spawn("bridge", &mut cmd).expect("bridge");
    bridge.wait_for_log("publishing frames", Duration::from_secs(10)).expect("publishes");
    assert!(bridge.count_logged("fps=2.5") > 0, "the section's rate: {:#?}", bridge.all_lines());
    let status = watch.wait(Duration::from_secs(90)).expect("watch ends");
    assert!(status.success(), "a verdict came from the frames the config's source published");
    let line = std::fs::read_to_string(&out).expect("verdicts");
    assert!(line.contains(&d.camera), "{line}");

    let cases = [
        ("fps = 2.5", "fps = 1.0", "below the camera's rate_hz"),
        ("loop = true", "loop = true\nrtsp_transport = \"quic\"", "rtsp_transport"),
    ];
    for (from, to, reason) in cases {
        let broken = dir.path().join("broken.toml");
        std::fs::write(&broken, text.replace(from, to)).expect("write");
        let out = agent().args(["config", "check"]).arg(&broken).output().expect("runs");
        let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert!(!out.status.success(), "{to}: {said}");
        assert!(said.contains("[camera.source]") && said.contains(reason), "{said}");
    }
}

/// One datagram of journald's native protocol as `KEY=value` pairs (the layer sends small events as text fields;
/// a value with a newline in the binary form `KEY\n<u64 le length><bytes>\n`).
fn journal_fields(datagram: &[u8]) -> Vec<(String, String)> {
    let mut fields = Vec::new();
    let mut rest = datagram;
    while !rest.is_empty() {
        let line_end = rest.iter().position(|b| *b == b'\n').unwrap_or(rest.len());
        let line = &rest[..line_end];
        if let Some(eq) = line.iter().position(|b| *b == b'=') {
            fields.push((
                String::from_utf8_lossy(&line[..eq]).to_string(),
                String::from_utf8_lossy(&line[eq + 1..]).to_string(),
            ));
            rest = rest.get(line_end + 1..).unwrap_or(&[]);
        } else {
            let key = String::from_utf8_lossy(line).to_string();
            let len_bytes: [u8; 8] = rest[line_end + 1..line_end + 9].try_into().expect("length");
            let len = u64::from_le_bytes(len_bytes) as usize;
            let value = &rest[line_end + 9..line_end + 9 + len];
            fields.push((key, String::from_utf8_lossy(value).to_string()));
            rest = rest.get(line_end + 10 + len..).unwrap_or(&[]);
        }
    }
    fields
}

/// Under journald (`JOURNAL_STREAM` names stderr) the binaries speak journald's native protocol: each event with
/// its PRIORITY (error 3, warning 4, info 5) and its fields as journal fields, so `journalctl -p warning` and
/// `journalctl CAMERA=cell1` select them. The test plays journald: a socket of its own, mounted over
/// /run/systemd in a private mount namespace (root and util-linux's unshare; no journald runs here).
/// `FAILRAG_LOG_FORMAT=json` gives one JSON object per line instead.
#[test]
fn under_journald_each_line_carries_its_priority_and_camera() {
    let unshare_works = Command::new("unshare").args(["--mount", "true"]).output().is_ok_and(|o| o.status.success());
    if !unshare_works {
        skip("unshare --mount needs root (util-linux); the journald test plays journald in a mount namespace");
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::create_dir(dir.path().join("journal")).expect("dir");
    let socket = UnixDatagram::bind(dir.path().join("journal/socket")).expect("bind");
    socket.set_read_timeout(Some(Duration::from_secs(10))).expect("timeout");
    let stderr_path = dir.path().join("stderr");
    let stderr = std::fs::File::create(&stderr_path).expect("stderr");
    let meta = std::os::unix::fs::MetadataExt::dev(&stderr.metadata().expect("meta"));
    let ino = std::os::unix::fs::MetadataExt::ino(&stderr.metadata().expect("meta"));
    let camera = format!("jr{}", std::process::id());
    let prefix = ShmPrefix::new("jr");
    // Three frames from a synthetic source: info lines naming the camera.
    let script = r#"mkdir -p /run/systemd && mount --bind "$1" /run/systemd && shift && exec "$@""#;
    let status = Command::new("unshare")
        .args(["--mount", "sh", "-c", script, "sh"])
        .arg(dir.path())
        .arg(binary("failrag-camera-bridge").expect("bridge"))
        .args(["--camera", &camera, "--source", "synthetic:3", "--fps", "20", "--frames", "3"])
        .args(["--ipc-prefix", &prefix.0])
        .env("JOURNAL_STREAM", format!("{meta}:{ino}"))
        .env_remove("FAILRAG_LOG_FORMAT")
        .stderr(stderr.try_clone().expect("clone"))
        .status()
        .expect("runs");
    assert!(status.success(), "{}", std::fs::read_to_string(&stderr_path).unwrap_or_default());
    let mut events = Vec::new();
    let mut buf = vec![0u8; 65536];
    socket.set_read_timeout(Some(Duration::from_millis(500))).expect("timeout");
    while let Ok(n) = socket.recv(&mut buf) {
        events.push(journal_fields(&buf[..n]));
    }
    let value = |e: &[(String, String)], k: &str| e.iter().find(|(key, _)| key == k).map(|(_, v)| v.clone());
    let publishing = events
        .iter()
        .find(|e| value(e, "MESSAGE").is_some_and(|m| m.contains("publishing frames")))
        .unwrap_or_else(|| panic!("no 'publishing frames' event among {events:#?}"));
    assert_eq!(value(publishing, "PRIORITY").as_deref(), Some("5"), "info is notice (5): {publishing:?}");
    assert_eq!(value(publishing, "CAMERA").as_deref(), Some(camera.as_str()), "{publishing:?}");
    assert!(value(publishing, "SYSLOG_IDENTIFIER").is_some_and(|s| s.contains("failrag-camera-bridge")));
    assert!(std::fs::read_to_string(&stderr_path).unwrap_or_default().is_empty(), "nothing on stderr as text");

    // An error line: priority 3, and still exit 78.
    let out = Command::new("unshare")
        .args(["--mount", "sh", "-c", script, "sh"])
        .arg(dir.path())
        .arg(binary("failrag-camera-bridge").expect("bridge"))
        .args(["--camera", &camera, "--source", "ftp://nowhere"])
        .env("JOURNAL_STREAM", format!("{meta}:{ino}"))
        .stderr(stderr.try_clone().expect("clone"))
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(78));
    // The layer first sends an empty datagram (its probe of the socket), then the events.
    let error = std::iter::from_fn(|| socket.recv(&mut buf).ok().map(|n| journal_fields(&buf[..n])))
        .find(|e| !e.is_empty())
        .expect("the error event");
    assert_eq!(value(&error, "PRIORITY").as_deref(), Some("3"), "{error:?}");
    assert!(value(&error, "MESSAGE").is_some_and(|m| m.contains("refused at start-up")), "{error:?}");

    // JSON lines for other collectors.
    let out = bridge()
        .args(["--camera", &camera, "--source", "synthetic:3", "--fps", "20", "--frames", "2"])
        .args(["--ipc-prefix", &prefix.0])
        .env("FAILRAG_LOG_FORMAT", "json")
        .output()
        .expect("runs");
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stderr)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l:?} is not JSON: {e}")))
        .collect();
    let line = lines.iter().find(|l| l["message"] == "publishing frames").expect("the publishing line");
    assert_eq!(line["level"], "INFO");
    assert_eq!(line["camera"], camera.as_str());
}

/// `--json` on `config check`, `index verify` and `model quantize` (and `model fetch`, in model_fetch.rs): one JSON
/// object on stdout, the same exit status as the text form, the problem named on failure.
#[test]
fn the_checks_speak_json_when_asked() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "json", &index, "").expect("deployment");
    let json = |out: &std::process::Output| -> serde_json::Value {
        serde_json::from_slice(&out.stdout)
            .unwrap_or_else(|e| panic!("{e}: {:?} {}", out.stdout, String::from_utf8_lossy(&out.stderr)))
    };
    let out = agent().args(["config", "check", "--json"]).arg(&d.config).output().expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let said = json(&out);
    assert_eq!(said["ok"], true);
    assert_eq!(said["cameras"][0]["name"], d.camera.as_str(), "{said}");
    assert_eq!(said["cameras"][0]["operation"], "pick_place", "{said}");
    assert!(said["index"]["entries"].as_u64().is_some_and(|n| n > 0), "{said}");
    let broken = dir.path().join("broken.toml");
    std::fs::write(
        &broken,
        std::fs::read_to_string(&d.config).expect("config").replace("rate_hz = 2.5", "rate_hz = 0"),
    )
    .expect("write");
    let out = agent().args(["config", "check", "--json"]).arg(&broken).output().expect("runs");
    assert!(!out.status.success());
    let said = json(&out);
    assert_eq!(said["ok"], false);
    assert!(said["problem"].as_str().is_some_and(|p| p.contains("rate_hz")), "{said}");

    let out = agent().args(["index", "verify", "--json"]).arg(&index).output().expect("runs");
    assert!(out.status.success());
    let said = json(&out);
    assert_eq!((said["ok"].as_bool(), said["entries"].as_u64().is_some()), (Some(true), true), "{said}");
    let mut bytes = std::fs::read(&index).expect("index");
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0xff;
    let damaged = dir.path().join("damaged.fidx");
    std::fs::write(&damaged, bytes).expect("write");
    let out = agent().args(["index", "verify", "--json"]).arg(&damaged).output().expect("runs");
    assert!(!out.status.success());
    let said = json(&out);
    assert_eq!(said["ok"], false, "{said}");
    assert!(said["problem"].as_str().is_some_and(|p| p.contains("not sound")), "{said}");

    let int8 = dir.path().join("int8.onnx");
    let out =
        agent().args(["model", "quantize"]).arg(fixture_model()).arg("--output").arg(&int8).arg("--json").output();
    let out = out.expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let said = json(&out);
    assert!(said["quantized"].as_u64().is_some_and(|n| n > 0) && said["matmuls"].as_u64().is_some(), "{said}");
    let out = agent().args(["model", "quantize"]).arg(fixture_model()).arg("--output").arg(&int8).output();
    let text = String::from_utf8_lossy(&out.expect("runs").stdout).to_string();
    assert!(text.contains("MatMuls int8") && text.contains("MB ->"), "{text}");
}

/// `watch` under another IPC prefix than the agent's sees nothing, and says why after a few seconds instead of
/// waiting silently; under the agent's own prefix it does not say so.
#[test]
fn watch_says_when_no_agent_publishes_under_its_ipc_config() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "wn", &index, "").expect("deployment");
    let _agent = d.agent().expect("agent");
    let other = ShmPrefix::new("wo");
    let watch = |prefix: &str| {
        agent().args(["watch", "--camera", &d.camera, "--ipc-prefix", prefix, "--timeout", "5"]).output().expect("runs")
    };
    let out = watch(&other.0);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains(failrag_process::log_events::WATCH_NO_PUBLISHER), "{log}");
    assert!(log.contains(&other.0), "the prefix it looked under is named: {log}");
    let out = watch(&d.prefix);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(!log.contains(failrag_process::log_events::WATCH_NO_PUBLISHER), "{log}");
}

/// `--version` identifies the build: the release of CHANGELOG.md, the git revision, the profile, the kernels this
/// CPU runs and the format versions; every binary's long help lists the environment variables and exit statuses.
#[test]
fn version_and_help_say_what_an_administrator_needs() {
    let out = agent().arg("--version").output().expect("runs");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let release = env!("CARGO_PKG_VERSION");
    assert!(text.starts_with(&format!("failrag-agent {release}\n")), "{text}");
    let changelog = std::fs::read_to_string(workspace_root().join("CHANGELOG.md")).expect("CHANGELOG.md");
    assert!(changelog.contains(&format!("## {release} ")), "CHANGELOG.md has no section for {release}");
    let rev = Command::new("git").args(["rev-parse", "--short=12", "HEAD"]).current_dir(workspace_root()).output();
    if let Some(rev) = rev.ok().filter(|o| o.status.success()) {
        let rev = String::from_utf8_lossy(&rev.stdout).trim().to_string();
        // The build may be older than HEAD by uncommitted work, never by another revision's name.
        assert!(text.contains(&format!("git revision   {rev}")), "{text}");
    }
    for line in ["build profile  ", "kernels        f32 ", "index format   1.", "verdict        layout 1, schema 1"] {
        assert!(text.contains(line), "{line:?} missing: {text}");
    }
    for bin in ["failrag-agent", "failrag-camera-bridge", "failrag-watch", "failrag-mqtt", "failrag-opcua"] {
        let out = Command::new(binary(bin).expect("bin")).arg("--help").output().expect("runs");
        let help = String::from_utf8_lossy(&out.stdout).to_string();
        for var in ["FAILRAG_LOG ", "FAILRAG_LOG_FORMAT", "FAILRAG_IPC_CONFIG", "JOURNAL_STREAM", "78"] {
            assert!(help.contains(var), "{bin} --help does not name {var}");
        }
    }
}
