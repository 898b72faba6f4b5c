//! `opcua.toml`: which cameras, where the server listens, its certificate store and its users. Read whole and
//! checked before the server starts; a refused file is exit 78 (EX_CONFIG).

use crate::mqtt::config::{hostname, read_secret, AgentView, Secret};
use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpcuaConfig {
    /// The agent's config: its `ipc_prefix` and its cameras are taken from it.
    pub agent_config: Option<PathBuf>,
    /// Only these cameras (default: every `[[camera]]` of `agent_config`).
    #[serde(default)]
    pub cameras: Vec<String>,
    /// iceoryx2 prefix (default: the agent config's).
    pub ipc_prefix: Option<String>,
    #[serde(default)]
    pub server: ServerSection,
    /// The users a client may log in as (anonymous access is off: at least one).
    #[serde(rename = "user", default)]
    pub users: Vec<UserSection>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerSection {
    /// The address the server binds (`0.0.0.0` for every interface, so a PLC on the plant network reaches it).
    #[serde(default = "default_host")]
    pub host: String,
    /// OPC UA's registered port is 4840.
    #[serde(default = "default_port")]
    pub port: u16,
    /// The application URI in the server's certificate (default `urn:failrag:<hostname>`).
    pub application_uri: Option<String>,
    /// The namespace the verdict variables live in; clients resolve its index by this URI.
    #[serde(default = "default_namespace")]
    pub namespace_uri: String,
    /// The certificate store: `own/` (the server's key pair, made on first start when missing), `trusted/` (client
    /// certificates an administrator accepted), `rejected/` (unknown clients' certificates, to be moved to
    /// `trusted/`).
    #[serde(default = "default_pki")]
    pub pki_dir: PathBuf,
    /// Accept any client certificate (commissioning only: a certificate then proves nothing).
    #[serde(default)]
    pub trust_client_certs: bool,
    /// A camera's `Alive` turns false after this long without a verdict.
    #[serde(default = "default_stale_after")]
    pub stale_after_s: f64,
}

impl Default for ServerSection {
    fn default() -> Self {
        Self {
            host: default_host(),
            port: default_port(),
            application_uri: None,
            namespace_uri: default_namespace(),
            pki_dir: default_pki(),
            trust_client_certs: false,
            stale_after_s: default_stale_after(),
        }
    }
}

fn default_host() -> String {
    "127.0.0.1".into()
}
fn default_port() -> u16 {
    4840
}
fn default_namespace() -> String {
    "urn:failrag:verdicts".into()
}
fn default_pki() -> PathBuf {
    PathBuf::from("/var/lib/failrag/opcua-pki")
}
fn default_stale_after() -> f64 {
    120.0
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UserSection {
    pub name: String,
    /// The password: the first line of this file (mode 0600, readable by the service's user only).
    pub password_file: PathBuf,
}

/// A config checked whole: the cameras resolved and the passwords read.
#[derive(Debug, Clone)]
pub struct Resolved {
    pub config: OpcuaConfig,
    pub cameras: Vec<String>,
    pub ipc_prefix: Option<String>,
    pub application_uri: String,
    pub users: Vec<(String, Secret)>,
}

impl OpcuaConfig {
    pub fn load(path: &Path) -> Result<Resolved> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut cfg: OpcuaConfig = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        for p in cfg
            .agent_config
            .iter_mut()
            .chain([&mut cfg.server.pki_dir])
            .chain(cfg.users.iter_mut().map(|u| &mut u.password_file))
        {
            *p = base.join(&*p);
        }
        cfg.resolve().with_context(|| path.display().to_string())
    }

    fn resolve(self) -> Result<Resolved> {
        let agent = match &self.agent_config {
            Some(p) => {
                let text = std::fs::read_to_string(p).with_context(|| format!("agent_config {}", p.display()))?;
                Some(toml::from_str::<AgentView>(&text).with_context(|| format!("agent_config {}", p.display()))?)
            }
            None => None,
        };
        let cameras: Vec<String> = match (&self.cameras[..], &agent) {
            ([], Some(a)) => a.camera.iter().map(|c| c.name.clone()).collect(),
            ([], None) => bail!("no cameras: give `cameras = [...]` or `agent_config` (whose [[camera]]s are taken)"),
            (named, _) => named.to_vec(),
        };
        if cameras.is_empty() {
            bail!("no cameras to serve (the agent config has no [[camera]])");
        }
        for (i, c) in cameras.iter().enumerate() {
            failrag_ipc::names::validate_camera_id(c).map_err(|e| anyhow::anyhow!("camera {c:?}: {e}"))?;
            if cameras[..i].contains(c) {
                bail!("camera {c:?} is listed twice");
            }
        }
        if self.users.is_empty() {
            bail!("no [[user]]: anonymous access is off, so a client needs a user name and password to log in");
        }
        let mut users = Vec::new();
        for (i, u) in self.users.iter().enumerate() {
            if u.name.trim().is_empty() {
                bail!("user {i}: the name is empty");
            }
            if self.users[..i].iter().any(|o| o.name == u.name) {
                bail!("user {:?} is listed twice", u.name);
            }
            users.push((u.name.clone(), Secret::new(read_secret(&u.password_file)?)));
        }
        if self.server.host.trim().is_empty() || self.server.port == 0 {
            bail!("server.host and server.port must name an address to listen on");
        }
        if !self.server.namespace_uri.contains(':') {
            bail!(
                "server.namespace_uri must be a URI (e.g. urn:failrag:verdicts), got {:?}",
                self.server.namespace_uri
            );
        }
        failrag_process::check_seconds(self.server.stale_after_s)
            .map_err(|e| anyhow::anyhow!("server.stale_after_s: {e}"))?;
        let application_uri =
            self.server.application_uri.clone().unwrap_or_else(|| format!("urn:failrag:{}", hostname()));
        if application_uri == self.server.namespace_uri {
            bail!("server.namespace_uri must differ from the application URI (the server's own namespace)");
        }
        let ipc_prefix = self.ipc_prefix.clone().or_else(|| agent.and_then(|a| a.ipc_prefix));
        Ok(Resolved { cameras, ipc_prefix, application_uri, users, config: self })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_come_from_the_agent_users_are_required_and_passwords_stay_out_of_debug() {
        let dir = tempfile::tempdir().expect("tempdir");
        std::fs::write(dir.path().join("agent.toml"), "ipc_prefix = \"p_\"\n[[camera]]\nname = \"cell1\"\n")
            .expect("agent");
        std::fs::write(dir.path().join("plc.pw"), "s3cret-word\n").expect("pw");
        let p = dir.path().join("opcua.toml");
        std::fs::write(
            &p,
            "agent_config = \"agent.toml\"\n[server]\nport = 4841\npki_dir = \"pki\"\n[[user]]\nname = \"plc\"\npassword_file = \"plc.pw\"\n",
        )
        .expect("write");
        let r = OpcuaConfig::load(&p).expect("valid");
        assert_eq!(r.cameras, ["cell1"]);
        assert_eq!(r.ipc_prefix.as_deref(), Some("p_"));
        assert_eq!(r.config.server.pki_dir, dir.path().join("pki"), "relative to the config");
        assert_eq!(r.users[0].1.expose(), "s3cret-word");
        assert!(!format!("{r:?}").contains("s3cret"), "the password is not in Debug output");
        for (text, needle) in [
            ("agent_config = \"agent.toml\"\n", "anonymous access is off"),
            ("cameras = [\"a/b\"]\n[[user]]\nname = \"u\"\npassword_file = \"plc.pw\"\n", "a/b"),
            ("cameras = [\"a\"]\n[[user]]\nname = \"u\"\npassword_file = \"missing\"\n", "missing"),
            ("cameras = [\"a\"]\nbogus = 1\n", "bogus"),
        ] {
            std::fs::write(&p, text).expect("write");
            let err = format!("{:#}", OpcuaConfig::load(&p).expect_err(needle));
            assert!(err.contains(needle), "{needle}: {err}");
        }
    }
}
