//! A real Mosquitto broker for one test (Debian's `mosquitto`, installed by `.ci/run`): its own directory, a plain and
//! a TLS listener on free loopback ports, a password file, an ACL and persistence (so that a restart keeps sessions
//! and retained messages, as a plant's broker does); and `mosquitto_sub` as the plant's subscriber.

use crate::{free_port, Process};
use anyhow::{bail, Context, Result};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Whether Debian's broker and clients are installed.
pub fn installed() -> bool {
    ["mosquitto", "mosquitto_sub", "mosquitto_passwd"].iter().all(|tool| {
        Command::new("sh")
            .args(["-c", &format!("command -v {tool} || test -x /usr/sbin/{tool}")])
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

fn mosquitto_binary() -> &'static str {
    if Path::new("/usr/sbin/mosquitto").is_file() {
        "/usr/sbin/mosquitto"
    } else {
        "mosquitto"
    }
}

/// A running broker. Dropped: SIGTERM (it saves its persistence file and exits).
pub struct Mosquitto {
    pub dir: PathBuf,
    /// Plain MQTT on 127.0.0.1.
    pub port: u16,
    /// MQTT over TLS on 127.0.0.1, certificate for `localhost` signed by `ca`.
    pub tls_port: u16,
    pub ca: PathBuf,
    pub process: Option<Process>,
}

impl Mosquitto {
    /// Starts a broker in `dir` with `users` (name, password) and the ACL text `acl` (Mosquitto's `user` / `topic`
    /// lines). Anonymous clients are refused.
    pub fn start(dir: &Path, users: &[(&str, &str)], acl: &str) -> Result<Self> {
        std::fs::create_dir_all(dir.join("data"))?;
        let pw = dir.join("passwd");
        for (i, (user, password)) in users.iter().enumerate() {
            let mut cmd = Command::new("mosquitto_passwd");
            if i == 0 {
                cmd.arg("-c");
            }
            let out = cmd.arg("-b").arg(&pw).args([user, password]).output().context("mosquitto_passwd")?;
            if !out.status.success() {
                bail!("mosquitto_passwd: {}", String::from_utf8_lossy(&out.stderr));
            }
        }
        std::fs::write(dir.join("acl"), acl)?;
        let ca = crate::TestCa::create(dir)?;
        let (port, tls_port) = (free_port()?, free_port()?);
        // `user root`: started as root, Mosquitto would otherwise become `mosquitto`, who cannot write the test's
        // persistence directory (ignored when not started as root).
        let conf = format!(
            "user root\nallow_anonymous false\npassword_file {pw}\nacl_file {acl}\npersistence true\n\
             persistence_location {data}/\nlog_dest stderr\nlog_type error\nlog_type warning\nlog_type notice\n\
             log_type information\nlog_type subscribe\n\
             listener {port} 127.0.0.1\n\
             listener {tls_port} 127.0.0.1\ncertfile {cert}\nkeyfile {key}\n",
            pw = pw.display(),
            acl = dir.join("acl").display(),
            data = dir.join("data").display(),
            cert = ca.cert.display(),
            key = ca.key.display(),
        );
        std::fs::write(dir.join("mosquitto.conf"), conf)?;
        let mut broker = Self { dir: dir.to_path_buf(), port, tls_port, ca: ca.ca, process: None };
        broker.run()?;
        Ok(broker)
    }

    fn run(&mut self) -> Result<()> {
        let mut p = Process::spawn(
            "mosquitto",
            Command::new(mosquitto_binary()).arg("-c").arg(self.dir.join("mosquitto.conf")).stdout(Stdio::null()),
        )?;
        p.wait_for_log("running", Duration::from_secs(10))?;
        self.process = Some(p);
        Ok(())
    }

    /// SIGTERM and wait: the broker saves sessions, queued and retained messages to its persistence file.
    pub fn stop(&mut self) -> Result<()> {
        if let Some(mut p) = self.process.take() {
            p.terminate()?;
            p.wait(Duration::from_secs(10))?;
        }
        Ok(())
    }

    /// Starts the stopped broker again on the same ports, from its persistence file.
    pub fn start_again(&mut self) -> Result<()> {
        if self.process.is_some() {
            bail!("the broker is running");
        }
        self.run()
    }

    /// Waits until the broker logged `needle`.
    pub fn wait_for_log(&mut self, needle: &str, timeout: Duration) -> Result<()> {
        self.process.as_mut().context("the broker is stopped")?.wait_for_log(needle, timeout)
    }

    /// A `mosquitto_sub` on the plain listener: a persistent QoS 1 session named `client_id` (so that it gets what
    /// was published while the broker restarted), subscribed to `filters`, returned once the broker logged the
    /// subscription.
    pub fn subscribe(&mut self, client_id: &str, user: (&str, &str), filters: &[&str]) -> Result<Subscriber> {
        let mut cmd = Command::new("mosquitto_sub");
        cmd.args(["-h", "127.0.0.1", "-p", &self.port.to_string(), "-u", user.0, "-P", user.1, "-q", "1", "-c"])
            .args(["-i", client_id, "-F", "%r %t %x"])
            .stdout(Stdio::piped());
        for f in filters {
            cmd.args(["-t", f]);
        }
        let mut process = Process::spawn("mosquitto_sub", &mut cmd)?;
        let stdout = process.child.stdout.take().context("no stdout")?;
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let mut parts = line.splitn(3, ' ');
                let retained = parts.next() == Some("1");
                let topic = parts.next().unwrap_or_default().to_string();
                // Hex (`%x`): a binary payload (the composite JPEG) would break the lines.
                let hex = parts.next().unwrap_or_default().as_bytes();
                let bytes: Vec<u8> = hex
                    .chunks(2)
                    .filter_map(|pair| std::str::from_utf8(pair).ok().and_then(|h| u8::from_str_radix(h, 16).ok()))
                    .collect();
                let payload = String::from_utf8_lossy(&bytes).into_owned();
                if tx.send(Received { retained, topic, payload, bytes }).is_err() {
                    break;
                }
            }
        });
        let first = filters.first().context("no filter")?;
        self.wait_for_log(&format!("{client_id} 1 {first}"), Duration::from_secs(10))?;
        Ok(Subscriber { process, lines: rx, seen: Vec::new() })
    }

    /// The message retained on `topic` now (a fresh subscriber's first message), or None.
    pub fn retained(&self, user: (&str, &str), topic: &str) -> Result<Option<String>> {
        let out = Command::new("mosquitto_sub")
            .args(["-h", "127.0.0.1", "-p", &self.port.to_string(), "-u", user.0, "-P", user.1])
            .args(["-t", topic, "-C", "1", "-W", "2", "--retained-only"])
            .output()
            .context("mosquitto_sub")?;
        let text = String::from_utf8_lossy(&out.stdout).trim_end_matches('\n').to_string();
        Ok(if out.status.success() && !text.is_empty() { Some(text) } else { None })
    }
}

/// One message a [`Subscriber`] received.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub retained: bool,
    pub topic: String,
    /// The payload as text (lossy), and as it came.
    pub payload: String,
    pub bytes: Vec<u8>,
}

/// A running `mosquitto_sub`.
pub struct Subscriber {
    pub process: Process,
    lines: mpsc::Receiver<Received>,
    /// Every message received so far.
    pub seen: Vec<Received>,
}

impl Subscriber {
    /// Takes what arrived so far into `seen`.
    pub fn drain(&mut self) -> &[Received] {
        while let Ok(m) = self.lines.try_recv() {
            self.seen.push(m);
        }
        &self.seen
    }

    /// Waits until a message satisfying `want` arrived (counting those already seen), and returns it.
    pub fn wait_for(&mut self, timeout: Duration, want: impl Fn(&Received) -> bool) -> Result<Received> {
        if let Some(m) = self.seen.iter().find(|m| want(m)) {
            return Ok(m.clone());
        }
        let until = Instant::now() + timeout;
        loop {
            let left = until.checked_duration_since(Instant::now()).context("no such message in time")?;
            let m = self.lines.recv_timeout(left).map_err(|_| anyhow::anyhow!("no such message within {timeout:?}"))?;
            self.seen.push(m.clone());
            if want(&m) {
                return Ok(m);
            }
        }
    }

    /// Waits until `n` messages satisfying `want` arrived (counting those already seen).
    pub fn wait_for_count(&mut self, n: usize, timeout: Duration, want: impl Fn(&Received) -> bool) -> Result<()> {
        let until = Instant::now() + timeout;
        let mut count = self.seen.iter().filter(|m| want(m)).count();
        while count < n {
            let left = until.checked_duration_since(Instant::now()).context("too few such messages in time")?;
            let m = self.lines.recv_timeout(left).map_err(|_| anyhow::anyhow!("{count} of {n} within {timeout:?}"))?;
            count += usize::from(want(&m));
            self.seen.push(m);
        }
        Ok(())
    }
}
