//! Deployment on a machine without systemd as PID 1: the installer into a staging root, the units checked by
//! `systemd-analyze verify` and `security --offline`, the agent's sd_notify protocol (READY, STATUS, WATCHDOG) on a
//! socket of the test's own, and the agent's unit under a real systemd run as PID 1 of a private PID and mount
//! namespace (`NamespacedSystemd`).

use failrag_tests::*;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const UNITS: [&str; 6] = [
    "failrag-agent.service",
    "failrag-camera-bridge@.service",
    "failrag-serve.service",
    "failrag-mqtt.service",
    "failrag-alarm@.service",
    "failrag-opcua.service",
];

fn have_systemd_analyze() -> bool {
    let ok = Command::new("systemd-analyze").arg("--version").output().is_ok_and(|o| o.status.success());
    if !ok {
        skip("systemd-analyze is not installed (Debian package systemd)");
    }
    ok
}

fn install(destdir: &Path) -> std::process::Output {
    let bin_dir = binary("failrag-agent").expect("agent").parent().expect("dir").to_path_buf();
    Command::new("bash")
        .arg(workspace_root().join("deploy/install.sh"))
        .env("DESTDIR", destdir)
        .env("BIN_DIR", bin_dir)
        .output()
        .expect("install.sh runs")
}

#[test]
fn the_installer_lays_out_a_staging_root_and_keeps_operator_files() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path();
    let out = install(root);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in [
        "usr/local/bin/failrag-agent",
        "usr/local/bin/failrag-camera-bridge",
        "usr/local/bin/failrag-watch",
        "usr/local/bin/failrag-mqtt",
        "usr/local/bin/failrag-alarm",
        "usr/local/bin/failrag-opcua",
        "usr/local/libexec/failrag/failrag-state-dirs",
        "usr/local/libexec/failrag/failrag-restart-checked",
        "usr/local/libexec/failrag/uninstall.sh",
        "usr/local/share/doc/failrag/operator-manual.md",
        "usr/local/share/doc/failrag/CHANGELOG.md",
        "etc/systemd/system/failrag-opcua.service",
        "etc/failrag/opcua.toml",
        "etc/systemd/system/failrag-alarm@.service",
        "etc/systemd/system/failrag-agent.service",
        "etc/systemd/system/failrag-camera-bridge@.service",
        "etc/systemd/system/failrag-serve.service",
        "etc/systemd/system/failrag-mqtt.service",
        "etc/failrag/agent.toml",
        "etc/failrag/mqtt.toml",
        "etc/failrag/iceoryx2.toml",
        "usr/local/share/doc/failrag/README.md",
    ] {
        assert!(root.join(f).is_file(), "{f} missing");
    }
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(root.join("var/lib/failrag")).expect("state dir").permissions().mode() & 0o777;
    assert_eq!(mode, 0o750);
    // An upgrade keeps what the operator edited and puts the shipped file beside it.
    let cfg = root.join("etc/failrag/agent.toml");
    std::fs::write(&cfg, "# edited by the operator\n").expect("edit");
    assert!(install(root).status.success());
    assert_eq!(std::fs::read_to_string(&cfg).expect("read"), "# edited by the operator\n");
    assert!(root.join("etc/failrag/agent.toml.dist").is_file());
    // An upgrade with different binaries keeps the old ones for --rollback.
    let agent_bin = root.join("usr/local/bin/failrag-agent");
    std::fs::write(&agent_bin, b"#!/bin/sh\necho old\n").expect("pretend an older binary");
    assert!(install(root).status.success());
    assert_eq!(std::fs::read(root.join("usr/local/bin/failrag-agent.prev")).expect("prev"), b"#!/bin/sh\necho old\n");
    let rollback = Command::new("bash")
        .arg(workspace_root().join("deploy/install.sh"))
        .arg("--rollback")
        .env("DESTDIR", root)
        .output()
        .expect("runs");
    assert!(rollback.status.success(), "{}", String::from_utf8_lossy(&rollback.stderr));
    assert_eq!(std::fs::read(&agent_bin).expect("bin"), b"#!/bin/sh\necho old\n");
    assert!(install(root).status.success());
    // Uninstall removes binaries and units, keeps configuration and data.
    std::fs::write(root.join("var/lib/failrag/index/cell.fidx"), b"index").expect("data");
    let out = Command::new("bash")
        .arg(workspace_root().join("deploy/uninstall.sh"))
        .env("DESTDIR", root)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!root.join("usr/local/bin/failrag-agent").exists());
    assert!(!root.join("usr/local/bin/failrag-watch").exists());
    assert!(!root.join("etc/systemd/system/failrag-agent.service").exists());
    assert!(!root.join("etc/systemd/system/failrag-serve.service").exists());
    assert!(!root.join("etc/systemd/system/failrag-mqtt.service").exists());
    assert!(!root.join("usr/local/bin/failrag-mqtt").exists());
    assert!(cfg.is_file() && root.join("var/lib/failrag/index/cell.fidx").is_file());
}

/// The service account controls what is inside /var/lib/failrag: a folder there replaced by a link to somewhere
/// else makes the installer stop, and the link's target is left as it was (mode and contents).
#[test]
fn the_installer_refuses_a_symlinked_state_folder_and_leaves_its_target_alone() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path().join("root");
    assert!(install(&root).status.success());
    let victim = dir.path().join("etc-systemd-system");
    std::fs::create_dir_all(&victim).expect("mkdir");
    std::fs::write(victim.join("unit.service"), b"[Unit]\n").expect("write");
    std::fs::set_permissions(&victim, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    let models = root.join("var/lib/failrag/models");
    std::fs::remove_dir(&models).expect("rm models");
    std::os::unix::fs::symlink(&victim, &models).expect("symlink");
    let out = install(&root);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "an upgrade over a symlinked folder went on: {err}");
    assert!(err.contains("symbolic link"), "{err}");
    let mode = std::fs::metadata(&victim).expect("victim").permissions().mode() & 0o777;
    assert_eq!(mode, 0o755, "the link's target changed mode");
    assert_eq!(std::fs::read_dir(&victim).expect("dir").count(), 1, "the link's target changed");
    assert!(std::fs::symlink_metadata(&models).expect("link").file_type().is_symlink());
    // An existing folder is kept as the operator left it, not reset.
    std::fs::remove_file(&models).expect("rm link");
    std::fs::create_dir(&models).expect("mkdir");
    std::fs::set_permissions(&models, std::fs::Permissions::from_mode(0o700)).expect("chmod");
    assert!(install(&root).status.success());
    assert_eq!(std::fs::metadata(&models).expect("models").permissions().mode() & 0o777, 0o700);
}

#[test]
fn the_units_verify_and_their_exposure_is_ok() {
    if !have_systemd_analyze() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    // Point ExecStart at the built binaries and the alarm script, so verify can check they exist and are executable.
    let bin = dir.path().join("bin");
    std::fs::create_dir(&bin).expect("bin");
    for b in ["failrag-agent", "failrag-camera-bridge", "failrag-mqtt", "failrag-opcua"] {
        std::os::unix::fs::symlink(binary(b).expect("built"), bin.join(b)).expect("symlink");
    }
    std::os::unix::fs::symlink(workspace_root().join("deploy/failrag-alarm"), bin.join("failrag-alarm")).expect("link");
    let units = dir.path().join("units");
    std::fs::create_dir(&units).expect("units");
    let instance = |unit: &str| unit.replace("failrag-alarm@.", "failrag-alarm@agent.").replace("@.", "@cell1.");
    for unit in UNITS {
        let text = std::fs::read_to_string(workspace_root().join("deploy/systemd").join(unit)).expect("unit");
        // The units the others name in OnFailure= must be there when those are verified.
        let text = text.replace("/usr/local/bin", &bin.display().to_string());
        std::fs::write(units.join(unit), &text).expect("write");
        std::fs::write(units.join(instance(unit)), &text).expect("write");
    }
    for unit in UNITS {
        let name = instance(unit);
        let out = Command::new("systemd-analyze").arg("verify").arg(units.join(&name)).output().expect("runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success() && err.trim().is_empty(), "{unit}: {err}");

        let out = Command::new("systemd-analyze")
            .args(["security", "--offline=true", "--no-pager"])
            .arg(workspace_root().join("deploy/systemd").join(unit))
            .output()
            .expect("runs");
        let text = String::from_utf8_lossy(&out.stdout);
        let score: f64 = text
            .lines()
            .find_map(|l| l.split("exposure level for").nth(1))
            .and_then(|rest| rest.split(':').nth(1))
            .and_then(|s| s.split_whitespace().next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("{unit}: no exposure level in {text}"));
        eprintln!("{unit}: exposure {score}");
        assert!(score <= 2.5, "{unit}: exposure {score} > 2.5");
    }
}

#[test]
fn the_agent_reports_ready_status_and_feeds_the_watchdog() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "sdn", &index, "").expect("deployment");
    let socket_path = dir.path().join("notify.sock");
    let socket = UnixDatagram::bind(&socket_path).expect("bind");
    socket.set_read_timeout(Some(Duration::from_secs(1))).expect("timeout");
    let mut cmd = Command::new(binary("failrag-agent").expect("agent"));
    cmd.args(["run", "--config"]).arg(&d.config).env("NOTIFY_SOCKET", &socket_path).env("WATCHDOG_USEC", "1000000");
    let mut agent = Process::spawn("agent", &mut cmd).expect("agent");
    let mut got: Vec<String> = Vec::new();
    let until = Instant::now() + Duration::from_secs(30);
    let mut buf = [0u8; 4096];
    while Instant::now() < until
        && !(got.iter().any(|m| m.contains("READY=1")) && got.iter().any(|m| m.trim_end() == "WATCHDOG=1"))
    {
        if let Ok(n) = socket.recv(&mut buf) {
            got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
    }
    let ready = got.iter().find(|m| m.contains("READY=1")).unwrap_or_else(|| panic!("no READY in {got:?}"));
    assert!(ready.contains("STATUS=") && ready.contains(&d.camera), "{ready}");
    assert!(got.iter().any(|m| m.trim_end() == "WATCHDOG=1"), "{got:?}");
    agent.terminate().expect("SIGTERM");
    assert!(agent.wait(Duration::from_secs(15)).expect("exits").success());
    let mut stopping = false;
    while let Ok(n) = socket.recv(&mut buf) {
        stopping |= String::from_utf8_lossy(&buf[..n]).contains("STOPPING=1");
    }
    assert!(stopping, "STOPPING=1 on SIGTERM");
}

/// A stage that stops for good (the test hook `FAILRAG_TEST_WEDGE_STAGE` parks it on its second item) with the VLM
/// on, where each window's two revisions used to hide it: the agent logs which stage is wedged and stops feeding the
/// watchdog, while the intake still turns and the first window's verdicts were published. With the unit's
/// `WatchdogSec=` and `Restart=always`, systemd then kills and restarts it.
#[test]
fn a_wedged_stage_starves_the_watchdog_with_the_vlm_on() {
    let unit = std::fs::read_to_string(workspace_root().join("deploy/systemd/failrag-agent.service")).expect("unit");
    assert!(unit.contains("WatchdogSec=") && unit.contains("Restart=always"), "systemd restarts a starved agent");
    let emu = OllamaEmulator::start(0, &[]).expect("emulator");
    for stage in ["embedder", "retriever", "vlm"] {
        let dir = tempfile::tempdir().expect("tempdir");
        let index = build_fixture_index(dir.path()).expect("index");
        let vlm = format!("[vlm]\nurl = {:?}\nmodel = \"qwen2.5vl:7b\"\ndeadline_s = 2\n", emu.url());
        let d = Deployment::new(dir.path(), "wdg", &index, &vlm).expect("deployment");
        let socket_path = dir.path().join("notify.sock");
        let socket = UnixDatagram::bind(&socket_path).expect("bind");
        socket.set_read_timeout(Some(Duration::from_millis(200))).expect("timeout");
        let mut cmd = Command::new(binary("failrag-agent").expect("agent"));
        cmd.args(["run", "--config"]).arg(&d.config);
        cmd.env("NOTIFY_SOCKET", &socket_path).env("WATCHDOG_USEC", "1000000");
        cmd.env(failrag_agent_wedge_env(), stage);
        let mut agent = Process::spawn("agent", &mut cmd).expect("agent");
        agent.wait_for_log(failrag_process::log_events::AGENT_RUNNING, Duration::from_secs(30)).expect("runs");
        let _bridge = d.replay_bridge().expect("bridge");
        // Pings while the first window flows; then the stage wedges on the second and the agent says so.
        let starved_line = failrag_process::log_events::WATCHDOG_STARVED;
        let mut pings_before = 0;
        let until = Instant::now() + Duration::from_secs(40);
        let mut buf = [0u8; 4096];
        while Instant::now() < until {
            if let Ok(n) = socket.recv(&mut buf) {
                pings_before += usize::from(String::from_utf8_lossy(&buf[..n]).trim_end() == "WATCHDOG=1");
            }
            if agent.wait_for_log(starved_line, Duration::from_millis(1)).is_ok() {
                break;
            }
        }
        let line = agent.seen.iter().find(|l| l.contains(starved_line)).cloned();
        let line = line.unwrap_or_else(|| panic!("{stage}: no {starved_line:?} line"));
        assert!(line.contains(&format!("the {stage} stage has been on one item")), "{stage}: {line}");
        assert!(pings_before > 0, "{stage}: the watchdog was fed before the wedge");
        assert!(agent.count_logged("revision=1") >= 1, "{stage}: the first window was published");
        // From now on no ping: systemd's WatchdogSec passes and it restarts the agent.
        let quiet_until = Instant::now() + Duration::from_secs(4);
        while Instant::now() < quiet_until {
            if let Ok(n) = socket.recv(&mut buf) {
                let msg = String::from_utf8_lossy(&buf[..n]).into_owned();
                assert_ne!(msg.trim_end(), "WATCHDOG=1", "{stage}: a ping after the wedge");
            }
        }
        assert!(agent.child.try_wait().expect("status").is_none(), "{stage}: wedged, not exited");
        // The wedged thread never returns; the test stops the agent as systemd would, with SIGKILL.
        let _ = agent.child.kill();
        let _ = agent.child.wait();
    }
}

/// The test hook's variable (agent/src/pipeline/stage_clock.rs), spelled here so that the test does not link the agent.
fn failrag_agent_wedge_env() -> &'static str {
    "FAILRAG_TEST_WEDGE_STAGE"
}

/// A stage that panics (the test hook `FAILRAG_TEST_PANIC_STAGE`, on its second item: a bug, since input errors are
/// handled where they occur) ends `run` by itself, non-zero and naming the camera and the stage, so that systemd's
/// `Restart=always` starts a whole agent again rather than one that silently lacks a stage.
#[test]
fn a_panicking_stage_ends_run_non_zero_naming_it() {
    for stage in ["retriever", "publisher"] {
        let dir = tempfile::tempdir().expect("tempdir");
        let index = build_fixture_index(dir.path()).expect("index");
        let d = Deployment::new(dir.path(), "pan", &index, "").expect("deployment");
        let mut cmd = Command::new(binary("failrag-agent").expect("agent"));
        cmd.args(["run", "--config"]).arg(&d.config).env("FAILRAG_TEST_PANIC_STAGE", stage);
        let mut agent = Process::spawn("agent", &mut cmd).expect("agent");
        agent.wait_for_log(failrag_process::log_events::AGENT_RUNNING, Duration::from_secs(30)).expect("runs");
        assert!(
            agent.count_logged("test-hooks") > 0,
            "this agent was built without the tests' hooks: run the README's test command \
             (cargo test --workspace --features failrag-agent/test-hooks)"
        );
        let _bridge = d.replay_bridge().expect("bridge");
        let status = agent.wait(Duration::from_secs(60)).expect("the agent exits by itself");
        assert!(!status.success(), "{stage}: a panicked stage must not end run with 0: {status:?}");
        let lines = agent.all_lines();
        let named = format!("camera {}: the {stage} stage panicked", d.camera);
        assert!(
            lines.iter().any(|l| l.contains("a stage could not go on") && l.contains(&named)),
            "{stage}: {lines:#?}"
        );
        assert!(lines.iter().any(|l| l.contains("revision=1")), "{stage}: the first window was published before");
    }
}

/// The alarm the units raise when one has failed for good: every long-running unit names it in OnFailure=, and the
/// script logs at priority crit and runs the operator's command with the failed unit's name and the message.
#[test]
fn a_unit_that_fails_for_good_raises_the_alarm() {
    for unit in
        ["failrag-agent.service", "failrag-camera-bridge@.service", "failrag-mqtt.service", "failrag-opcua.service"]
    {
        let text = std::fs::read_to_string(workspace_root().join("deploy/systemd").join(unit)).expect("unit");
        assert!(text.lines().any(|l| l.starts_with("OnFailure=failrag-alarm@")), "{unit} raises no alarm");
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let seen = dir.path().join("alarm.txt");
    let script = workspace_root().join("deploy/failrag-alarm");
    let command = format!("printf '%s|%s' \"$FAILRAG_FAILED\" \"$FAILRAG_ALARM_MESSAGE\" > {}", seen.display());
    let out = Command::new(&script).arg("agent").env("FAILRAG_ALARM_COMMAND", &command).output().expect("runs");
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{said}{}", String::from_utf8_lossy(&out.stderr));
    assert!(said.starts_with("<2>Fail-RAG agent has failed"), "priority crit for journald: {said}");
    let got = std::fs::read_to_string(&seen).expect("the operator's command ran");
    assert!(got.starts_with("agent|Fail-RAG agent has failed"), "{got}");
    // A command that fails makes the alarm unit fail too (visible in systemctl --failed), with the reason.
    let out = Command::new(&script).arg("mqtt").env("FAILRAG_ALARM_COMMAND", "exit 3").output().expect("runs");
    assert_eq!(out.status.code(), Some(3));
    assert!(String::from_utf8_lossy(&out.stdout)
        .contains("<3>the alarm command (FAILRAG_ALARM_COMMAND) failed with exit 3"));
    // Without a command it only logs.
    let out =
        Command::new(&script).arg("camera-bridge-cell1").env_remove("FAILRAG_ALARM_COMMAND").output().expect("runs");
    assert!(out.status.success() && String::from_utf8_lossy(&out.stdout).contains("camera-bridge-cell1 has failed"));
}

/// An upgrade restarts what runs only when the new binaries accept the configs (`deploy/failrag-restart-checked`,
/// called by install.sh — which rolls back on a refusal — and by the package's postinst): with a sound agent.toml
/// every running unit, the review page included, is restarted after a daemon-reload; with one the new agent refuses,
/// nothing is. systemd cannot run as PID 1 here, so `systemctl` is a script of the test's that answers
/// `list-units` with the running units and records every other call.
#[test]
fn an_upgrade_restarts_only_what_the_new_binaries_accept() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "upg", &index, "").expect("deployment");
    let etc = dir.path().join("etc");
    std::fs::create_dir(&etc).expect("etc");
    std::fs::copy(&d.config, etc.join("agent.toml")).expect("config");
    let fake = dir.path().join("fakebin");
    std::fs::create_dir(&fake).expect("fakebin");
    let calls = dir.path().join("calls.txt");
    let running = "failrag-agent.service loaded active running\nfailrag-serve.service loaded active running\n\
                   failrag-camera-bridge@cell1.service loaded active running\n";
    std::fs::write(
        fake.join("systemctl"),
        format!(
            "#!/bin/sh\nif [ \"$1\" = list-units ]; then printf '{}'; exit 0; fi\necho \"$*\" >> {}\n",
            running.replace('\n', "\\n"),
            calls.display()
        ),
    )
    .expect("fake systemctl");
    std::fs::set_permissions(fake.join("systemctl"), std::os::unix::fs::PermissionsExt::from_mode(0o755))
        .expect("chmod");
    let bin_dir = binary("failrag-agent").expect("agent").parent().expect("dir").to_path_buf();
    let run = || {
        Command::new(workspace_root().join("deploy/failrag-restart-checked"))
            .arg(&bin_dir)
            .arg(&etc)
            .env("PATH", format!("{}:{}", fake.display(), std::env::var("PATH").unwrap_or_default()))
            .env("FAILRAG_SYSTEMD_RUNTIME_DIR", dir.path())
            .output()
            .expect("runs")
    };
    let out = run();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let said = std::fs::read_to_string(&calls).expect("systemctl was called");
    assert_eq!(
        said.lines().collect::<Vec<_>>(),
        [
            "daemon-reload",
            "try-restart failrag-agent.service failrag-serve.service failrag-camera-bridge@cell1.service"
        ],
        "{said}"
    );
    // The new release refuses the config (here: a key it does not know): nothing is restarted, the reason is said.
    std::fs::remove_file(&calls).expect("rm");
    let text = std::fs::read_to_string(etc.join("agent.toml")).expect("config");
    std::fs::write(etc.join("agent.toml"), format!("renamed_key = 1\n{text}")).expect("write");
    let out = run();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("refuses the config") && err.contains("renamed_key"), "{err}");
    assert!(err.contains("nothing restarted"), "{err}");
    assert!(!calls.exists(), "systemctl was asked to act: {:?}", std::fs::read_to_string(&calls));
}

/// systemd as PID 1 of a private PID and mount namespace (tmpfs over /run, /tmp, /var/tmp and /var/lib — where the
/// units' StateDirectory= would otherwise make a root-owned /var/lib/failrag on the host —; the test's units bound
/// over /etc/systemd/system), killed with its namespace when dropped. Root and util-linux's unshare; the host's
/// services, files and /tmp are not touched.
struct NamespacedSystemd {
    unshare: std::process::Child,
    init: u32,
}

impl NamespacedSystemd {
    fn boot(units: &Path, target: &str) -> Option<Self> {
        let systemd = Path::new("/lib/systemd/systemd");
        let can = systemd.is_file()
            && Command::new("unshare")
                .args(["--pid", "--fork", "--mount", "true"])
                .output()
                .is_ok_and(|o| o.status.success());
        if !can {
            skip("systemd in a PID namespace needs root, util-linux's unshare and /lib/systemd/systemd");
            return None;
        }
        let script = format!(
            "mount -t tmpfs tmpfs /run && mount -t tmpfs tmpfs /tmp && mount -t tmpfs tmpfs /var/tmp && \
             mount -t tmpfs tmpfs /var/lib && mount --bind {} /etc/systemd/system && \
             exec {} --system --unit={target} --log-target=console",
            units.display(),
            systemd.display()
        );
        let unshare = Command::new("unshare")
            .args(["--pid", "--fork", "--mount", "--mount-proc", "--propagation", "private", "sh", "-c", &script])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("unshare");
        // Owned at once, so that every way out of here (an assertion too) kills and reaps it.
        let mut booted = NamespacedSystemd { unshare, init: 0 };
        let until = Instant::now() + Duration::from_secs(10);
        let children = format!("/proc/{0}/task/{0}/children", booted.unshare.id());
        while booted.init == 0 {
            assert!(Instant::now() < until, "unshare started no systemd");
            std::thread::sleep(Duration::from_millis(50));
            booted.init = std::fs::read_to_string(&children)
                .ok()
                .and_then(|s| s.split_whitespace().next()?.parse().ok())
                .unwrap_or(0);
        }
        while booted.systemctl(&["is-system-running"]).is_none() {
            assert!(Instant::now() < until, "systemd in the namespace does not answer");
            std::thread::sleep(Duration::from_millis(100));
        }
        Some(booted)
    }

    /// `systemctl ARGS` inside the namespace; its stdout, or None when systemd does not answer.
    fn systemctl(&self, args: &[&str]) -> Option<String> {
        let out = Command::new("nsenter")
            .args(["-t", &self.init.to_string(), "-m", "-p", "systemctl"])
            .args(args)
            .output()
            .ok()?;
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        (!text.is_empty()).then_some(text)
    }

    fn show(&self, unit: &str) -> std::collections::BTreeMap<String, String> {
        let text =
            self.systemctl(&["show", unit, "-p", "ActiveState,Result,ExecMainStatus,NRestarts"]).unwrap_or_default();
        text.lines().filter_map(|l| l.split_once('=')).map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }
}

impl Drop for NamespacedSystemd {
    fn drop(&mut self) {
        // SIGKILL to the namespace's init ends every process in it; the mounts go with the namespace.
        if self.init != 0 {
            let _ = Command::new("kill").args(["-9", &self.init.to_string()]).status();
        } else {
            let _ = self.unshare.kill();
        }
        let _ = self.unshare.wait();
    }
}

/// The shipped agent unit under a real systemd: a config the agent refuses exits 78 and the unit stops at once,
/// failed, never restarted (`RestartPreventExitStatus=78`), with the reason in its log; a failure that is not the
/// config's (here the metrics port is taken) exits 1 and systemd restarts it. The unit runs as shipped but for a
/// drop-in: the test's binary and config, root instead of `failrag`, ProtectHome=no (the build is under /root), no
/// default dependencies (no sysinit in the namespace) and RestartSec=200ms.
#[test]
fn a_refused_config_stops_the_unit_and_other_failures_restart_it() {
    let dir = tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).expect("tempdir outside /tmp");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "sd", &index, "").expect("deployment");
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "model = \"nope.onnx\"\n").expect("bad config");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("a port");
    let port = taken.local_addr().expect("addr").port();
    let busy = dir.path().join("busy.toml");
    let text = std::fs::read_to_string(&d.config).expect("config");
    std::fs::write(&busy, format!("{text}[metrics]\nlisten = \"127.0.0.1:{port}\"\n")).expect("busy config");
    let agent = binary("failrag-agent").expect("agent");

    let units = dir.path().join("units");
    std::fs::create_dir(&units).expect("units");
    let unit = std::fs::read_to_string(workspace_root().join("deploy/systemd/failrag-agent.service")).expect("unit");
    let mut wants = Vec::new();
    for (name, config) in [("failrag-agent-refused", &bad), ("failrag-agent-busy", &busy)] {
        std::fs::write(units.join(format!("{name}.service")), &unit).expect("unit");
        let dropin = units.join(format!("{name}.service.d"));
        std::fs::create_dir(&dropin).expect("drop-in");
        let log = dir.path().join(format!("{name}.log"));
        std::fs::write(
            dropin.join("test.conf"),
            format!(
                "[Unit]\nDefaultDependencies=no\nOnFailure=\n[Service]\nExecStart=\nExecStart={} run --config {}\n\
                 User=\nGroup=\nProtectHome=no\nRestartSec=200ms\nUnsetEnvironment=FAILRAG_IPC_CONFIG\n\
                 Environment=FAILRAG_LOG_FORMAT=text\nStandardOutput=append:{log}\nStandardError=append:{log}\n",
                agent.display(),
                config.display(),
                log = log.display()
            ),
        )
        .expect("drop-in");
        wants.push(format!("{name}.service"));
    }
    std::fs::write(
        units.join("failrag-test.target"),
        format!("[Unit]\nDefaultDependencies=no\nWants={}\n", wants.join(" ")),
    )
    .expect("target");
    // Nothing of the host's early boot runs in the namespace (these write to the shared kernel).
    for masked in [
        "systemd-sysctl.service",
        "systemd-udev-trigger.service",
        "systemd-udevd.service",
        "systemd-modules-load.service",
    ] {
        std::os::unix::fs::symlink("/dev/null", units.join(masked)).expect("mask");
    }
    let Some(systemd) = NamespacedSystemd::boot(&units, "failrag-test.target") else { return };

    let until = Instant::now() + Duration::from_secs(30);
    let (refused, busy) = loop {
        let (r, b) = (systemd.show("failrag-agent-refused.service"), systemd.show("failrag-agent-busy.service"));
        let restarts = b.get("NRestarts").and_then(|n| n.parse::<u32>().ok()).unwrap_or(0);
        if r.get("ActiveState").map(String::as_str) == Some("failed") && restarts >= 3 {
            break (r, b);
        }
        assert!(Instant::now() < until, "refused: {r:?}; busy: {b:?}");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert_eq!(refused.get("ExecMainStatus").map(String::as_str), Some("78"), "{refused:?}");
    assert_eq!(refused.get("NRestarts").map(String::as_str), Some("0"), "never restarted: {refused:?}");
    assert_eq!(refused.get("Result").map(String::as_str), Some("exit-code"), "{refused:?}");
    assert_ne!(busy.get("Result").map(String::as_str), Some("start-limit-hit"), "still restarting: {busy:?}");
    let log = std::fs::read_to_string(dir.path().join("failrag-agent-refused.log")).expect("log");
    assert!(log.contains("refused at start-up") && log.contains("missing field `index`"), "{log}");
    assert_eq!(log.matches("refused at start-up").count(), 1, "started once: {log}");
    let log = std::fs::read_to_string(dir.path().join("failrag-agent-busy.log")).expect("log");
    assert!(log.matches("[metrics] listen").count() >= 3, "restarted: {log}");
    drop(taken);
}
