//! `mqtt.toml`: where the broker is, how to log in, which cameras to forward and how. One file, checked whole before
//! anything connects; the password is read from a file or a systemd credential, never from the command line.

use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The MQTT protocol version spoken to the broker.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
pub enum Protocol {
    /// MQTT 3.1.1 (every broker speaks it). A broker's ACL denial of a publish cannot be seen in 3.1.1 (Mosquitto
    /// acknowledges and drops it).
    #[serde(rename = "3.1.1")]
    #[default]
    V311,
    /// MQTT 5: the session outlives a disconnect by `session_expiry_s`, and a denied publish comes back with its
    /// reason, which is logged.
    #[serde(rename = "5")]
    V5,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MqttConfig {
    /// The agent's config: its `ipc_prefix` and its cameras' names are taken from it (unless `cameras` is given).
    pub agent_config: Option<PathBuf>,
    /// The cameras whose verdicts are forwarded (default: every `[[camera]]` of `agent_config`).
    #[serde(default)]
    pub cameras: Vec<String>,
    /// The agent's iceoryx2 prefix (default: `agent_config`'s, else the contract's default).
    pub ipc_prefix: Option<String>,
    pub broker: BrokerConfig,
    #[serde(default)]
    pub publish: PublishConfig,
    /// Home Assistant MQTT discovery (absent: off).
    pub homeassistant: Option<HomeAssistantConfig>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BrokerConfig {
    pub host: String,
    /// Default 1883, or 8883 with TLS.
    pub port: Option<u16>,
    #[serde(default)]
    pub protocol: Protocol,
    /// The client id; one per agent (two clients with one id throw each other off the broker). Default
    /// `failrag-<hostname>`.
    pub client_id: Option<String>,
    pub username: Option<String>,
    /// A file holding the password (its first line). Default: the systemd credential `mqtt-password`
    /// (`LoadCredential=mqtt-password:/etc/failrag/mqtt-password` in the unit), if there is one.
    pub password_file: Option<PathBuf>,
    /// TLS (absent: plain TCP).
    pub tls: Option<TlsConfig>,
    #[serde(default = "default_keep_alive")]
    pub keep_alive_s: f64,
    /// MQTT 5: how long the broker keeps the session (and what is queued for it) after a disconnect.
    #[serde(default = "default_session_expiry")]
    pub session_expiry_s: u32,
    /// Reconnect backoff: the first wait, doubled up to the last, each with up to a quarter of jitter.
    #[serde(default = "default_backoff_initial")]
    pub reconnect_initial_s: f64,
    #[serde(default = "default_backoff_max")]
    pub reconnect_max_s: f64,
    /// After the broker refused the login (bad credentials, not authorised): the wait before trying again.
    #[serde(default = "default_refused_retry")]
    pub refused_retry_s: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsConfig {
    /// PEM file of the CA that signed the broker's certificate (default: the system's roots).
    pub ca_file: Option<PathBuf>,
    /// PEM client certificate and key, for brokers that ask for one.
    pub client_cert: Option<PathBuf>,
    pub client_key: Option<PathBuf>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PublishConfig {
    /// Topics are `<base>/<camera>/…` and `<base>/availability`.
    #[serde(default = "default_base")]
    pub base_topic: String,
    /// Messages held while the broker is away (verdicts, statuses, discovery), oldest dropped first and counted.
    #[serde(default = "default_queue")]
    pub queue: usize,
    /// A camera's `<base>/<camera>/availability` turns `offline` after this long without a verdict.
    #[serde(default = "default_stale_after")]
    pub stale_after_s: f64,
    /// Each final verdict's window composite (the time-sequence image the encoder saw) as a JPEG on
    /// `<base>/<camera>/composite`, retained. Read from the agent's capture store, so it needs the agent's `[capture]`
    /// (a window the store does not keep, by its `capture` policy, has none).
    #[serde(default)]
    pub composite: bool,
    /// The capture store's folder (default: `agent_config`'s `[capture] dir`).
    pub capture_dir: Option<PathBuf>,
}

impl Default for PublishConfig {
    fn default() -> Self {
        Self {
            base_topic: default_base(),
            queue: default_queue(),
            stale_after_s: default_stale_after(),
            composite: false,
            capture_dir: None,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HomeAssistantConfig {
    /// Home Assistant's discovery prefix (its MQTT integration's setting; `homeassistant` unless changed there).
    #[serde(default = "default_discovery_prefix")]
    pub discovery_prefix: String,
}

fn default_keep_alive() -> f64 {
    30.0
}
fn default_session_expiry() -> u32 {
    3600
}
fn default_backoff_initial() -> f64 {
    1.0
}
fn default_backoff_max() -> f64 {
    60.0
}
fn default_refused_retry() -> f64 {
    60.0
}
fn default_base() -> String {
    "failrag".into()
}
fn default_queue() -> usize {
    1000
}
fn default_stale_after() -> f64 {
    120.0
}
fn default_discovery_prefix() -> String {
    "homeassistant".into()
}

/// What `failrag-mqtt` takes of the agent's config (it does not link the agent).
#[derive(Debug, Deserialize)]
pub(crate) struct AgentView {
    pub(crate) ipc_prefix: Option<String>,
    #[serde(default)]
    pub(crate) camera: Vec<AgentCamera>,
    capture: Option<AgentCapture>,
}

#[derive(Debug, Deserialize)]
struct AgentCapture {
    dir: PathBuf,
}

#[derive(Debug, Deserialize)]
pub(crate) struct AgentCamera {
    pub(crate) name: String,
}

/// A config checked whole, with the agent's cameras resolved and the password read.
#[derive(Debug, Clone)]
pub struct Resolved {
    pub config: MqttConfig,
    pub cameras: Vec<String>,
    pub ipc_prefix: Option<String>,
    pub client_id: String,
    pub port: u16,
    pub password: Option<Secret>,
    /// Where the composites are read (with `publish.composite`).
    pub capture_dir: Option<PathBuf>,
}

/// The broker password: kept out of `Debug` output, so that no log line or error carries it.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    pub(crate) fn new(secret: String) -> Self {
        Self(secret)
    }

    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(…)")
    }
}

impl MqttConfig {
    pub fn load(path: &Path) -> Result<Resolved> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut cfg: MqttConfig = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        for p in [cfg.agent_config.as_mut(), cfg.broker.password_file.as_mut(), cfg.publish.capture_dir.as_mut()]
            .into_iter()
            .flatten()
        {
            *p = base.join(&*p);
        }
        if let Some(t) = cfg.broker.tls.as_mut() {
            for p in [t.ca_file.as_mut(), t.client_cert.as_mut(), t.client_key.as_mut()].into_iter().flatten() {
                *p = base.join(&*p);
            }
        }
        cfg.resolve().with_context(|| path.display().to_string())
    }

    fn resolve(self) -> Result<Resolved> {
        let agent = match &self.agent_config {
            Some(p) => {
                let text = std::fs::read_to_string(p).with_context(|| format!("agent_config {}", p.display()))?;
                let view: AgentView = toml::from_str(&text).with_context(|| format!("agent_config {}", p.display()))?;
                Some(view)
            }
            None => None,
        };
        let cameras = match (&self.cameras[..], &agent) {
            ([], Some(a)) => a.camera.iter().map(|c| c.name.clone()).collect(),
            ([], None) => bail!("no cameras: give `cameras = [...]` or `agent_config` (whose [[camera]]s are taken)"),
            (named, _) => named.to_vec(),
        };
        if cameras.is_empty() {
            bail!("no cameras to forward (the agent config has no [[camera]])");
        }
        for (i, c) in cameras.iter().enumerate() {
            failrag_ipc::names::validate_camera_id(c).map_err(|e| anyhow::anyhow!("camera {c:?}: {e}"))?;
            topic_level(c).map_err(|why| anyhow::anyhow!("camera {c:?} cannot be a topic level: {why}"))?;
            if cameras[..i].contains(c) {
                bail!("camera {c:?} is listed twice");
            }
        }
        let capture_dir = match (&self.publish.capture_dir, agent.as_ref().and_then(|a| a.capture.as_ref())) {
            (Some(d), _) => Some(d.clone()),
            (None, Some(c)) => {
                // The agent's path, relative to the agent's config.
                let base = self.agent_config.as_deref().and_then(Path::parent).unwrap_or(Path::new("."));
                Some(base.join(&c.dir))
            }
            (None, None) => None,
        };
        if self.publish.composite && capture_dir.is_none() {
            bail!("publish.composite needs the agent's capture store: a [capture] dir in agent_config, or publish.capture_dir");
        }
        let ipc_prefix = self.ipc_prefix.clone().or_else(|| agent.and_then(|a| a.ipc_prefix));
        let b = &self.broker;
        if b.host.trim().is_empty() {
            bail!("broker.host is empty");
        }
        for (key, value) in [
            ("broker.keep_alive_s", b.keep_alive_s),
            ("broker.reconnect_initial_s", b.reconnect_initial_s),
            ("broker.reconnect_max_s", b.reconnect_max_s),
            ("broker.refused_retry_s", b.refused_retry_s),
            ("publish.stale_after_s", self.publish.stale_after_s),
        ] {
            failrag_process::check_seconds(value).map_err(|e| anyhow::anyhow!("{key}: {e}"))?;
        }
        if !(5.0..=65_535.0).contains(&b.keep_alive_s) {
            bail!("broker.keep_alive_s must be 5..=65535 s, got {}", b.keep_alive_s);
        }
        if b.reconnect_initial_s <= 0.0 || b.reconnect_max_s < b.reconnect_initial_s {
            bail!("broker.reconnect_initial_s must be > 0 and at most reconnect_max_s");
        }
        if !(1..=1_000_000).contains(&self.publish.queue) {
            bail!("publish.queue must be 1..=1000000 messages, got {}", self.publish.queue);
        }
        for level in self.publish.base_topic.split('/') {
            topic_level(level)
                .map_err(|why| anyhow::anyhow!("publish.base_topic {:?}: {why}", self.publish.base_topic))?;
        }
        if let Some(ha) = &self.homeassistant {
            topic_level(&ha.discovery_prefix)
                .map_err(|why| anyhow::anyhow!("homeassistant.discovery_prefix: {why}"))?;
        }
        if let Some(t) = &b.tls {
            if t.client_cert.is_some() != t.client_key.is_some() {
                bail!("broker.tls: client_cert and client_key go together");
            }
        }
        let password = match (&b.password_file, credential_path()) {
            (Some(p), _) => Some(Secret(read_secret(p)?)),
            (None, Some(p)) if p.is_file() => Some(Secret(read_secret(&p)?)),
            _ => None,
        };
        if password.is_some() && b.username.is_none() {
            bail!("a password is configured but broker.username is not");
        }
        let client_id = match &b.client_id {
            Some(id) => id.clone(),
            None => format!("failrag-{}", hostname()),
        };
        if client_id.is_empty() || client_id.len() > 128 {
            bail!("broker.client_id must be 1..=128 bytes");
        }
        let port = b.port.unwrap_or(if b.tls.is_some() { 8883 } else { 1883 });
        Ok(Resolved { cameras, ipc_prefix, client_id, port, password, capture_dir, config: self })
    }
}

impl BrokerConfig {
    pub fn keep_alive(&self) -> Duration {
        Duration::from_secs_f64(self.keep_alive_s)
    }
}

/// The systemd credential `mqtt-password`, if the unit passes credentials.
fn credential_path() -> Option<PathBuf> {
    std::env::var_os("CREDENTIALS_DIRECTORY").map(|d| PathBuf::from(d).join("mqtt-password"))
}

/// The first line of a secret file (a trailing newline is not part of it).
pub(crate) fn read_secret(path: &Path) -> Result<String> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading the password file {}", path.display()))?;
    let line = text.lines().next().unwrap_or("").to_string();
    if line.is_empty() {
        bail!("the password file {} is empty", path.display());
    }
    Ok(line)
}

pub(crate) fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-').collect::<String>())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "host".into())
}

/// Why `level` cannot be one level of a topic the agent publishes to (and Home Assistant's ids are made of).
pub fn topic_level(level: &str) -> Result<(), &'static str> {
    if level.is_empty() {
        return Err("an empty level");
    }
    if level.contains(['+', '#', '/', '\0']) {
        return Err("'+', '#', '/' and NUL are not allowed in a level");
    }
    if level.starts_with('$') {
        return Err("levels starting with '$' are the broker's");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).expect("write");
        p
    }

    #[test]
    fn cameras_and_prefix_come_from_the_agent_config_and_bad_keys_are_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        write(
            dir.path(),
            "agent.toml",
            "ipc_prefix = \"plant_\"\n[[camera]]\nname = \"cell1\"\n[[camera]]\nname = \"cell2\"\n[capture]\ndir = \"cap\"\n",
        );
        write(dir.path(), "pw", "s3cret\n");
        let p = write(
            dir.path(),
            "mqtt.toml",
            "agent_config = \"agent.toml\"\n[broker]\nhost = \"broker\"\nusername = \"failrag\"\npassword_file = \"pw\"\n",
        );
        let r = MqttConfig::load(&p).expect("valid");
        assert_eq!(r.cameras, ["cell1", "cell2"]);
        assert_eq!(r.ipc_prefix.as_deref(), Some("plant_"));
        assert_eq!((r.port, r.password.as_ref().map(Secret::expose)), (1883, Some("s3cret")));
        assert!(!format!("{r:?}").contains("s3cret"), "the password is not in Debug output");
        assert_eq!(r.config.broker.protocol, Protocol::V311);
        assert_eq!(r.capture_dir, Some(dir.path().join("cap")), "the agent's capture store, relative to its config");

        for (text, want) in [
            ("[broker]\nhost = \"b\"\n", "no cameras"),
            ("cameras = [\"a+b\"]\n[broker]\nhost = \"b\"\n", "contains '+'"),
            ("cameras = [\"a\", \"a\"]\n[broker]\nhost = \"b\"\n", "twice"),
            ("cameras = [\"a\"]\n[broker]\nhost = \"b\"\npassword_file = \"pw\"\n", "username is not"),
            ("cameras = [\"a\"]\n[broker]\nhost = \"b\"\nprotocol = \"4\"\n", "protocol"),
            ("cameras = [\"a\"]\n[broker]\nhost = \"b\"\n[publish]\nbase_topic = \"a/#\"\n", "base_topic"),
            ("cameras = [\"a\"]\n[broker]\nhost = \"b\"\n[publish]\nqueue = 0\n", "publish.queue"),
            ("cameras = [\"a\"]\n[broker]\nhost = \"b\"\n[broker.tls]\nclient_cert = \"c.pem\"\n", "go together"),
            ("cameras = [\"a\"]\n[broker]\nhost = \"b\"\nkeep_alive_s = 1\n", "keep_alive_s"),
            ("cameras = [\"a\"]\n[broker]\nhost = \"b\"\npasword = \"x\"\n", "unknown field"),
            ("cameras = [\"a\"]\n[broker]\nhost = \"b\"\n[publish]\ncomposite = true\n", "capture store"),
        ] {
            let p = write(dir.path(), "bad.toml", text);
            let err = format!("{:#}", MqttConfig::load(&p).expect_err(text));
            assert!(err.contains(want), "{text}: {err}");
        }
        let p = write(
            dir.path(),
            "tls.toml",
            "cameras = [\"a\"]\nipc_prefix = \"x_\"\n[broker]\nhost = \"b\"\nprotocol = \"5\"\n[broker.tls]\n",
        );
        let r = MqttConfig::load(&p).expect("valid");
        assert_eq!((r.port, r.config.broker.protocol, r.ipc_prefix.as_deref()), (8883, Protocol::V5, Some("x_")));
    }
}
