//! `--config agent.toml --camera NAME`: the camera's `[camera.source]` section and the `ipc_prefix` of the agent's
//! config, read through the contract's [`CameraSource`] (the agent checks the same section the same way). Only
//! those keys are read; the rest of the file is the agent's.

use failrag_ipc::camera_source::CameraSource;
use serde::Deserialize;
use std::path::Path;

/// What the bridge takes from the agent's config.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeSettings {
    pub source: CameraSource,
    pub ipc_prefix: Option<String>,
}

#[derive(Deserialize)]
struct AgentFile {
    #[serde(default)]
    ipc_prefix: Option<String>,
    #[serde(default)]
    camera: Vec<CameraEntry>,
}

#[derive(Deserialize)]
struct CameraEntry {
    name: String,
    #[serde(default)]
    source: Option<CameraSource>,
}

/// Why the agent's config gives no source for the camera.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("reading {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: no [[camera]] is named {camera:?} (the file names {named})")]
    NoCamera { path: String, camera: String, named: String },
    #[error(
        "{path}: camera {camera:?} has no [camera.source] section; add one (url = \"rtsp://…\", fps = …) or give \
         --source"
    )]
    NoSource { path: String, camera: String },
    #[error("{path}: camera {camera:?}: [camera.source] {problems}")]
    Invalid { path: String, camera: String, problems: String },
}

/// The settings of `camera` in the agent's config at `path`.
pub fn bridge_settings(path: &Path, camera: &str) -> Result<BridgeSettings, ConfigError> {
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: shown.clone(), source })?;
    parse(&text, &shown, camera)
}

fn parse(text: &str, shown: &str, camera: &str) -> Result<BridgeSettings, ConfigError> {
    let file: AgentFile =
        toml::from_str(text).map_err(|e| ConfigError::Parse { path: shown.into(), message: e.to_string() })?;
    let named: Vec<String> = file.camera.iter().map(|c| format!("{:?}", c.name)).collect();
    let Some(entry) = file.camera.into_iter().find(|c| c.name == camera) else {
        let named = if named.is_empty() { "none".into() } else { named.join(", ") };
        return Err(ConfigError::NoCamera { path: shown.into(), camera: camera.into(), named });
    };
    let source = entry.source.ok_or_else(|| ConfigError::NoSource { path: shown.into(), camera: camera.into() })?;
    let problems = source.problems();
    if !problems.is_empty() {
        return Err(ConfigError::Invalid { path: shown.into(), camera: camera.into(), problems: problems.join("; ") });
    }
    Ok(BridgeSettings { source, ipc_prefix: file.ipc_prefix })
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = r#"
model = "m.onnx"
index = "i.fidx"
ipc_prefix = "plant7"

[[camera]]
name = "cell1"
operation = "pick"
rate_hz = 1.0
[camera.source]
url = "rtsp://viewer@10.0.0.21/stream1"
fps = 2.5
rtsp_transport = "tcp"
password_file = "/etc/failrag/cell1.password"

[[camera]]
name = "cell2"
operation = "place"
rate_hz = 1.0
"#;

    #[test]
    fn a_cameras_section_and_the_prefix_are_read_and_the_agents_keys_ignored() {
        let s = parse(FILE, "agent.toml", "cell1").expect("cell1 has a source");
        assert_eq!(s.source.url, "rtsp://viewer@10.0.0.21/stream1");
        assert_eq!(s.source.fps, 2.5);
        assert_eq!(s.source.rtsp_transport.as_deref(), Some("tcp"));
        assert_eq!(s.source.stall_timeout, failrag_ipc::camera_source::DEFAULT_STALL_TIMEOUT);
        assert_eq!(s.ipc_prefix.as_deref(), Some("plant7"));
    }

    #[test]
    fn a_missing_camera_a_missing_section_and_a_bad_key_are_named() {
        let none = parse(FILE, "agent.toml", "cell9").expect_err("no such camera").to_string();
        assert!(none.contains("cell9") && none.contains("\"cell1\", \"cell2\""), "{none}");
        let bare = parse(FILE, "agent.toml", "cell2").expect_err("no section").to_string();
        assert!(bare.contains("no [camera.source]"), "{bare}");
        let typo = FILE.replace("fps = 2.5", "fsp = 2.5");
        let err = parse(&typo, "agent.toml", "cell1").expect_err("unknown key").to_string();
        assert!(err.contains("fsp"), "{err}");
        let bad = FILE.replace("fps = 2.5", "fps = -1.0");
        let err = parse(&bad, "agent.toml", "cell1").expect_err("bad rate").to_string();
        assert!(err.contains("fps = -1"), "{err}");
    }
}
