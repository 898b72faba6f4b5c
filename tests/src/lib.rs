//! Helpers for tests that run the real `failrag-camera-bridge` and `failrag-agent` processes.

use anyhow::{bail, Context, Result};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The workspace root.
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The bundled untrained encoder.
pub fn fixture_model() -> PathBuf {
    workspace_root().join("tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx")
}

/// Builds the bundled dataset into `dir/fixture.fidx` with the real `failrag-agent index build`, and checks it
/// with `index verify`.
pub fn build_fixture_index(dir: &Path) -> Result<PathBuf> {
    let out = dir.join("fixture.fidx");
    build_fixture_index_at(&out, &[])?;
    Ok(out)
}

/// Like [`build_fixture_index`], to a given path and with extra `index build` flags (e.g. `--f16`).
pub fn build_fixture_index_at(out: &Path, extra: &[&str]) -> Result<()> {
    let agent = binary("failrag-agent")?;
    let status = Command::new(&agent)
        .args(["index", "build", "--dataset"])
        .arg(workspace_root().join("tests/fixtures/dataset"))
        .arg("--model")
        .arg(fixture_model())
        .arg("--out")
        .arg(out)
        .args(extra)
        .status()?;
    if !status.success() {
        bail!("index build failed: {status}");
    }
    if !Command::new(&agent).args(["index", "verify"]).arg(out).status()?.success() {
        bail!("a freshly built index does not verify");
    }
    Ok(())
}

/// The content id `failrag-agent index inspect --json` reports for an index.
pub fn content_id(index: &Path) -> Result<String> {
    let out = Command::new(binary("failrag-agent")?).args(["index", "inspect", "--json"]).arg(index).output()?;
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    v["content_id"].as_str().map(str::to_string).context("inspect --json has no content_id")
}

/// Sends `signal` ("TERM", "INT" or "HUP") to a process.
pub fn signal(pid: u32, signal: &str) -> Result<()> {
    let number = match signal {
        "TERM" => libc::SIGTERM,
        "INT" => libc::SIGINT,
        "HUP" => libc::SIGHUP,
        other => bail!("signal {other} is not used by these tests"),
    };
    // SAFETY: kill(2) with a pid of a child we spawned and a valid signal number.
    if unsafe { libc::kill(pid as libc::pid_t, number) } != 0 {
        bail!("kill -{signal} {pid}: {}", std::io::Error::last_os_error());
    }
    Ok(())
}

/// A workspace binary next to the test executable (`target/<profile>/NAME`). The test command builds them first:
/// `cargo build --workspace --bins && cargo test --workspace`.
pub fn binary(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let profile_dir = exe.parent().and_then(Path::parent).context("test executable has no target directory")?;
    let path = profile_dir.join(name);
    if !path.is_file() {
        bail!("{} not found: run `cargo build --workspace --bins` before the tests", path.display());
    }
    Ok(path)
}

/// A child process whose stderr lines are collected in the background (and echoed, to show in failed tests).
pub struct Process {
    pub name: String,
    pub child: Child,
    lines: mpsc::Receiver<String>,
    pub seen: Vec<String>,
}

impl Process {
    pub fn spawn(name: &str, cmd: &mut Command) -> Result<Self> {
        let mut child = cmd
            .stderr(Stdio::piped())
            .stdin(Stdio::null())
            .env("FAILRAG_LOG", "info")
            .spawn()
            .with_context(|| format!("starting {name}"))?;
        let stderr = child.stderr.take().context("no stderr")?;
        let (tx, rx) = mpsc::channel();
        let tag = name.to_string();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("[{tag}] {line}");
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Ok(Self { name: name.to_string(), child, lines: rx, seen: Vec::new() })
    }

    /// Waits until a stderr line contains `needle`.
    pub fn wait_for_log(&mut self, needle: &str, timeout: Duration) -> Result<()> {
        self.wait_for_logged(needle, 1, timeout)
    }

    /// Waits until `times` stderr lines contain `needle`.
    pub fn wait_for_logged(&mut self, needle: &str, times: usize, timeout: Duration) -> Result<()> {
        let until = Instant::now() + timeout;
        let mut count = self.count_logged(needle);
        while count < times {
            let Some(left) = until.checked_duration_since(Instant::now()) else { break };
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    count += usize::from(line.contains(needle));
                    self.seen.push(line);
                }
                Err(_) => break,
            }
        }
        if count < times {
            bail!("{} logged {needle:?} {count} times, not {times}, within {timeout:?}", self.name);
        }
        Ok(())
    }

    /// Every stderr line, after the process has exited (waits until its stderr closes).
    pub fn all_lines(&mut self) -> &[String] {
        while let Ok(line) = self.lines.recv_timeout(Duration::from_secs(5)) {
            self.seen.push(line);
        }
        &self.seen
    }

    /// Sends SIGTERM.
    pub fn terminate(&self) -> Result<()> {
        signal(self.child.id(), "TERM")
    }

    /// How many stderr lines seen so far contain `needle`.
    pub fn count_logged(&self, needle: &str) -> usize {
        self.seen.iter().filter(|l| l.contains(needle)).count()
    }

    /// Waits for the process to exit, killing it after `timeout`.
    pub fn wait(&mut self, timeout: Duration) -> Result<ExitStatus> {
        let until = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait()? {
                return Ok(status);
            }
            if Instant::now() >= until {
                let _ = self.child.kill();
                let _ = self.child.wait();
                bail!("{} did not exit within {timeout:?}", self.name);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Shared-memory objects of an iceoryx2 prefix in /dev/shm. iceoryx2 keeps one persistent `…global_mgmt` node
/// counter per prefix by design; everything else belongs to live nodes or to stale nodes not cleaned up.
pub fn shm_objects(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(prefix))
                .collect()
        })
        .unwrap_or_default()
}

/// Removes the prefix's persistent management segment once no process of the prefix runs (test hygiene).
pub fn remove_global_mgmt(prefix: &str) {
    for name in shm_objects(prefix) {
        if name.ends_with("global_mgmt") {
            let _ = std::fs::remove_file(Path::new("/dev/shm").join(name));
        }
    }
}

/// A unique iceoryx2 prefix for one test, so parallel tests and other deployments never meet.
pub fn unique_prefix(tag: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
    format!("frt{tag}{}x{nanos:x}_", std::process::id())
}

/// One test deployment: a unique iceoryx2 prefix and camera id, an agent config, and the processes of the product.
pub struct Deployment {
    pub dir: PathBuf,
    pub prefix: String,
    pub camera: String,
    pub config: PathBuf,
}

impl Deployment {
    /// Writes `dir/agent.toml` for the bundled fixture model, `index`, and one camera watching `pick_place` at
    /// 2.5 Hz; `extra` is appended to the top-level keys (e.g. `"stats_every_s = 1\n"`).
    pub fn new(dir: &Path, tag: &str, index: &Path, extra: &str) -> Result<Self> {
        let prefix = unique_prefix(tag);
        let camera = format!("{tag}{}", std::process::id());
        let config = dir.join("agent.toml");
        std::fs::write(
            &config,
            format!(
                "model = {:?}\nindex = {index:?}\nipc_prefix = {prefix:?}\n{extra}[[camera]]\nname = {camera:?}\noperation = \"pick_place\"\nrate_hz = 2.5\ntop_k = 3\n",
                fixture_model()
            ),
        )?;
        Ok(Self { dir: dir.to_path_buf(), prefix, camera, config })
    }

    /// Starts `failrag-agent run` and waits until it runs.
    pub fn agent(&self) -> Result<Process> {
        let mut agent = Process::spawn("agent", Command::new(binary("failrag-agent")?).args(["run", "--config"]).arg(&self.config))?;
        agent.wait_for_log("agent running", Duration::from_secs(30))?;
        Ok(agent)
    }

    /// Starts `failrag-agent watch --count COUNT` writing verdict lines to `out`, and waits until it listens.
    pub fn watch(&self, count: u32, timeout_s: u32, out: &Path) -> Result<Process> {
        let mut watch = Process::spawn(
            "watch",
            Command::new(binary("failrag-agent")?)
                .args(["watch", "--camera", &self.camera, "--ipc-prefix", &self.prefix])
                .args(["--count", &count.to_string(), "--timeout", &timeout_s.to_string()])
                .stdout(std::fs::File::create(out)?),
        )?;
        watch.wait_for_log("watching verdicts", Duration::from_secs(10))?;
        Ok(watch)
    }

    /// Starts the bridge replaying the bundled sequence (one window per scenario) at 2.5 fps, looping.
    pub fn replay_bridge(&self) -> Result<Process> {
        let replay = workspace_root().join("tests/fixtures/replay/pick_place");
        Process::spawn(
            "bridge",
            Command::new(binary("failrag-camera-bridge")?)
                .args(["--camera", &self.camera, "--fps", "2.5", "--loop", "--wait-for-subscriber", "10"])
                .args(["--ipc-prefix", &self.prefix])
                .arg("--source")
                .arg(format!("dir:{}", replay.display())),
        )
    }

    /// Shared-memory objects of this deployment other than iceoryx2's persistent per-prefix node counter.
    pub fn leftover_shm(&self) -> Vec<String> {
        shm_objects(&self.prefix).into_iter().filter(|n| !n.ends_with("global_mgmt")).collect()
    }
}

impl Drop for Deployment {
    fn drop(&mut self) {
        remove_global_mgmt(&self.prefix);
    }
}

/// Reads a `watch` output file: one JSON verdict per line.
pub fn read_verdicts(path: &Path) -> Result<Vec<serde_json::Value>> {
    std::fs::read_to_string(path)?.lines().map(|l| Ok(serde_json::from_str(l)?)).collect()
}
