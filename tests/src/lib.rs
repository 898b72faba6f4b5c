//! Helpers for tests that run the real `failrag-camera-bridge` and `failrag-agent` processes.

pub mod browser;
pub mod mosquitto;

use anyhow::{bail, Context, Result};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The workspace root. Read when the test runs (cargo sets `CARGO_MANIFEST_DIR` for it), not only when it was
/// compiled: a target directory shared by two clones (CI's and a developer's) may hand one clone's test binary to
/// the other, and it must read its own checkout's fixtures.
pub fn workspace_root() -> PathBuf {
    PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
        .join("..")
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
    build_index(&workspace_root().join("tests/fixtures/dataset"), out, extra)
}

/// `failrag-agent index build` of `dataset` with the bundled fixture model and `extra` flags, checked with
/// `index verify`.
pub fn build_index(dataset: &Path, out: &Path, extra: &[&str]) -> Result<()> {
    let agent = binary("failrag-agent")?;
    let status = Command::new(&agent)
        .args(["index", "build", "--dataset"])
        .arg(dataset)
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

    /// Takes every line the process has written so far into `seen` (lines are otherwise only taken while waiting for
    /// one), so that a following wait sees only lines written after this call.
    pub fn drain(&mut self) {
        while let Ok(line) = self.lines.try_recv() {
            self.seen.push(line);
        }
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
    /// A test that ends early (a failed assertion, or simply done) stops its processes as systemd would: SIGTERM,
    /// then SIGKILL after 5 s. A SIGKILL alone would leave the process's iceoryx2 files behind in /dev/shm.
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            if self.terminate().is_ok() && self.wait(Duration::from_secs(5)).is_ok() {
                return;
            }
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

/// Owns a test's iceoryx2 prefix: when dropped (the test passed, failed or panicked) it removes whatever of the
/// prefix is left in /dev/shm — the node counter iceoryx2 keeps by design, and the files of a process that had to be
/// killed. Declare it before the processes of the test, so that it drops after them.
pub struct ShmPrefix(pub String);

impl ShmPrefix {
    pub fn new(tag: &str) -> Self {
        Self(unique_prefix(tag))
    }
}

impl Drop for ShmPrefix {
    fn drop(&mut self) {
        for name in shm_objects(&self.0) {
            let _ = std::fs::remove_file(Path::new("/dev/shm").join(name));
        }
    }
}

/// A unique iceoryx2 prefix for one test, so parallel tests and other deployments never meet.
pub fn unique_prefix(tag: &str) -> String {
    let nanos =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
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
    /// 2.5 Hz; `extra` is appended to the top-level keys (e.g. `"stats_every_s = 1\n"`) and may end with a `[vlm]`
    /// section. The camera's `unknown_margin` is 5e-5: the untrained encoder puts all fixture windows within ~1e-3
    /// cosine distance of each other (a real CLIP spreads them ~100× wider, which the default 0.01 is meant for).
    pub fn new(dir: &Path, tag: &str, index: &Path, extra: &str) -> Result<Self> {
        let prefix = unique_prefix(tag);
        let camera = format!("{tag}{}", std::process::id());
        let config = dir.join("agent.toml");
        std::fs::write(
            &config,
            format!(
                "model = {:?}\nindex = {index:?}\nipc_prefix = {prefix:?}\n{extra}[[camera]]\nname = {camera:?}\noperation = \"pick_place\"\nrate_hz = 2.5\ntop_k = 3\nunknown_margin = 0.00005\n",
                fixture_model()
            ),
        )?;
        Ok(Self { dir: dir.to_path_buf(), prefix, camera, config })
    }

    /// Starts `failrag-agent run` and waits until it runs.
    pub fn agent(&self) -> Result<Process> {
        let mut agent = Process::spawn(
            "agent",
            Command::new(binary("failrag-agent")?).args(["run", "--config"]).arg(&self.config),
        )?;
        agent.wait_for_log(failrag_process::log_events::AGENT_RUNNING, Duration::from_secs(30))?;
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
        watch.wait_for_log(failrag_process::log_events::WATCHING, Duration::from_secs(10))?;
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
    /// Removes everything of the prefix left in /dev/shm (see [`ShmPrefix`]); processes of the deployment still
    /// running are stopped by their own drop, and hold only unlinked files by then.
    fn drop(&mut self) {
        drop(ShmPrefix(std::mem::take(&mut self.prefix)));
    }
}

/// Reads a `watch` output file: one JSON verdict per line.
pub fn read_verdicts(path: &Path) -> Result<Vec<serde_json::Value>> {
    std::fs::read_to_string(path)?.lines().map(|l| Ok(serde_json::from_str(l)?)).collect()
}

/// A free TCP port on 127.0.0.1 (bound and released; good enough for a test that starts a server on it next).
pub fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// One HTTP/1.1 request with `Connection: close`; returns the status and the body (for the emulator's control
/// endpoints, which answer with Content-Length).
pub fn http(addr: &str, method: &str, path: &str, body: &str) -> Result<(u16, String)> {
    http_with_host(addr, "localhost", method, path, body)
}

/// [`http`] with a given `Host` header.
pub fn http_with_host(addr: &str, host: &str, method: &str, path: &str, body: &str) -> Result<(u16, String)> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(s, "{method} {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}", body.len())?;
    let mut text = String::new();
    s.read_to_string(&mut text)?;
    let status = text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).context("no HTTP status")?;
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    Ok((status, body))
}

/// A running `failrag-ollama-emulator`.
pub struct OllamaEmulator {
    pub addr: String,
    pub process: Process,
}

impl OllamaEmulator {
    /// Starts the emulator on `127.0.0.1:port` (0 = any) with extra flags, and waits until it listens.
    pub fn start(port: u16, args: &[&str]) -> Result<Self> {
        let mut process = Process::spawn(
            "ollama-emulator",
            Command::new(binary("failrag-ollama-emulator")?)
                .args(["--listen", &format!("127.0.0.1:{port}")])
                .args(args),
        )?;
        process.wait_for_log("listening on", Duration::from_secs(10))?;
        let line = process.seen.iter().find(|l| l.contains("listening on")).cloned().unwrap_or_default();
        let addr = line.split_whitespace().nth(2).context("no address in the emulator's first line")?.to_string();
        Ok(Self { addr, process })
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Switches the fault of every later chat request.
    pub fn set_fault(&self, fault: &str) -> Result<()> {
        let (status, body) = http(&self.addr, "POST", "/emulator/fault", &format!("{{\"fault\": {fault:?}}}"))?;
        if status != 200 {
            bail!("setting fault {fault}: {status} {body}");
        }
        Ok(())
    }

    /// What the emulator was asked so far (`GET /emulator/stats`).
    pub fn stats(&self) -> Result<serde_json::Value> {
        let (_, body) = http(&self.addr, "GET", "/emulator/stats", "")?;
        Ok(serde_json::from_str(&body)?)
    }
}

/// Verdicts as `failrag-agent watch` prints them, read while it runs, each with the time it was read.
pub struct VerdictTail {
    pub process: Process,
    lines: mpsc::Receiver<(Instant, serde_json::Value)>,
    /// Every verdict read so far.
    pub seen: Vec<(Instant, serde_json::Value)>,
}

impl VerdictTail {
    /// Starts `failrag-agent watch` for the deployment's camera and waits until it listens.
    pub fn start(d: &Deployment) -> Result<Self> {
        let mut cmd = Command::new(binary("failrag-agent")?);
        cmd.args(["watch", "--camera", &d.camera, "--ipc-prefix", &d.prefix]).stdout(Stdio::piped());
        let mut process = Process::spawn("watch", &mut cmd)?;
        let stdout = process.child.stdout.take().context("no stdout")?;
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                match serde_json::from_str(&line) {
                    Ok(v) => {
                        if tx.send((Instant::now(), v)).is_err() {
                            break;
                        }
                    }
                    Err(e) => eprintln!("[watch] not a verdict line ({e}): {line}"),
                }
            }
        });
        process.wait_for_log(failrag_process::log_events::WATCHING, Duration::from_secs(10))?;
        Ok(Self { process, lines: rx, seen: Vec::new() })
    }

    /// The next verdict, or an error after `timeout`.
    pub fn next(&mut self, timeout: Duration) -> Result<(Instant, serde_json::Value)> {
        let v = self.lines.recv_timeout(timeout).map_err(|_| anyhow::anyhow!("no verdict within {timeout:?}"))?;
        self.seen.push(v.clone());
        Ok(v)
    }

    /// The first window whose revision 1 is read after now, with its final revision: (rev 1, final, seconds between).
    /// Windows closed as superseded are skipped.
    pub fn next_window(&mut self, timeout: Duration) -> Result<(serde_json::Value, serde_json::Value, f64)> {
        let until = Instant::now() + timeout;
        // Drop what is already queued: those windows started before the caller's change.
        while let Ok(v) = self.lines.try_recv() {
            self.seen.push(v);
        }
        let mut first: Option<(Instant, serde_json::Value)> = None;
        loop {
            let left = until.checked_duration_since(Instant::now()).context("no complete window in time")?;
            let (at, v) = self.next(left)?;
            match &first {
                None if v["revision"] == 1 => {
                    if v["final"] == true {
                        return Ok((v.clone(), v, 0.0));
                    }
                    first = Some((at, v));
                }
                Some((t1, r1)) if v["window_id"] == r1["window_id"] && v["final"] == true => {
                    if v["vlm"]["state"] == "superseded" {
                        first = None;
                        continue;
                    }
                    return Ok((r1.clone(), v, at.duration_since(*t1).as_secs_f64()));
                }
                _ => {}
            }
        }
    }
}

/// A test that cannot run here says so and returns; under CI (`CI` set), where `.ci/run` installs everything the tests
/// need, a skip is a failure instead of a silent pass.
pub fn skip(reason: &str) {
    if std::env::var_os("CI").is_some() {
        panic!("{reason}; CI must provide it, so this skip fails the test");
    }
    eprintln!("SKIPPED: {reason}");
}

/// Copies a folder tree (a dataset, so that a test can edit its copy).
pub fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        let target = to.join(entry.file_name());
        if entry.file_type()?.is_dir() {
            copy_dir(&entry.path(), &target)?;
        } else {
            std::fs::copy(entry.path(), &target)?;
        }
    }
    Ok(())
}

/// The bundled dataset copied to `dir/dataset` without scenario `left_out`, and its index at `dir/taught.fidx`: the
/// start of a test that teaches the agent `left_out`.
pub fn dataset_without(dir: &Path, left_out: &str) -> Result<(PathBuf, PathBuf)> {
    let dataset = dir.join("dataset");
    copy_dir(&workspace_root().join("tests/fixtures/dataset"), &dataset)?;
    std::fs::remove_dir_all(dataset.join("pick_place").join(left_out))?;
    let index = dir.join("taught.fidx");
    build_index(&dataset, &index, &[])?;
    Ok((dataset, index))
}

/// `failrag-agent ARGS…`, its status and its stdout and stderr as text.
pub fn agent_cli(args: &[&std::ffi::OsStr]) -> Result<(bool, String, String)> {
    let out = Command::new(binary("failrag-agent")?).args(args).output()?;
    Ok((
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    ))
}

/// A throwaway CA and a server certificate it signed for `localhost` and 127.0.0.1 (P-256, two days), made with
/// openssl in a test's directory: for the TLS servers the tests start (the Ollama emulator, Mosquitto).
pub struct TestCa {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl TestCa {
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::write(
            dir.join("ext.cnf"),
            "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n",
        )?;
        let ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"];
        let steps: [Vec<&str>; 3] = [
            [
                &["req", "-x509"][..],
                &ec,
                &["-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=failrag test CA"],
            ]
            .concat(),
            [&["req"][..], &ec, &["-keyout", "key.pem", "-out", "req.csr", "-subj", "/CN=localhost"]].concat(),
            [
                "x509",
                "-req",
                "-in",
                "req.csr",
                "-CA",
                "ca.pem",
                "-CAkey",
                "ca.key",
                "-CAcreateserial",
                "-out",
                "cert.pem",
                "-days",
                "2",
                "-extfile",
                "ext.cnf",
            ]
            .to_vec(),
        ];
        for args in steps {
            let out = Command::new("openssl").args(&args).current_dir(dir).output().context("openssl")?;
            if !out.status.success() {
                bail!("openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
            }
        }
        Ok(Self { ca: dir.join("ca.pem"), cert: dir.join("cert.pem"), key: dir.join("key.pem") })
    }
}
