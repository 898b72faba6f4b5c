//! The agent's one TOML config file (`failrag-agent run --config FILE`). See `deploy/agent.example.toml`.

use anyhow::{bail, Context, Result};
use failrag_index::Metric;
use serde::Deserialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// ONNX CLIP image encoder. Relative paths are relative to the config file.
    pub model: PathBuf,
    /// `.fidx` index built with the same model.
    pub index: PathBuf,
    /// Threads for the CLIP forward pass.
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// iceoryx2 prefix isolating this deployment's shared memory (same value for the bridge).
    #[serde(default)]
    pub ipc_prefix: Option<String>,
    /// Seconds between counter log lines.
    #[serde(default = "default_stats_every")]
    pub stats_every_s: f64,
    #[serde(rename = "camera")]
    pub cameras: Vec<CameraConfig>,
}

/// One camera and the operation it watches.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// The id the bridge publishes under.
    pub name: String,
    /// Operation name as in the index.
    pub operation: String,
    /// Frames are sampled at this rate (Hz) into windows; must be a rate the index holds for the operation.
    pub rate_hz: f32,
    /// References retrieved per window.
    #[serde(default = "default_top_k")]
    pub top_k: usize,
    #[serde(default = "default_metric")]
    pub metric: Metric,
}

fn default_threads() -> usize {
    2
}
fn default_stats_every() -> f64 {
    60.0
}
fn default_top_k() -> usize {
    3
}
fn default_metric() -> Metric {
    Metric::Cosine
}

impl AgentConfig {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
        let mut cfg: AgentConfig = toml::from_str(&text).with_context(|| format!("parsing config {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        cfg.model = base.join(&cfg.model);
        cfg.index = base.join(&cfg.index);
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        if self.cameras.is_empty() {
            bail!("config has no [[camera]]");
        }
        if !(1..=64).contains(&self.threads) {
            bail!("threads must be 1..=64, got {}", self.threads);
        }
        for (i, c) in self.cameras.iter().enumerate() {
            failrag_ipc::names::validate_camera_id(&c.name).map_err(|e| anyhow::anyhow!("camera {i}: {e}"))?;
            if self.cameras[..i].iter().any(|o| o.name == c.name) {
                bail!("camera {:?} is listed twice", c.name);
            }
            if !(c.rate_hz.is_finite() && c.rate_hz > 0.0 && c.rate_hz <= 60.0) {
                bail!("camera {:?}: rate_hz must be in (0, 60], got {}", c.name, c.rate_hz);
            }
            if !(1..=50).contains(&c.top_k) {
                bail!("camera {:?}: top_k must be 1..=50, got {}", c.name, c.top_k);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_resolves_paths() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("agent.toml");
        std::fs::write(
            &p,
            "model = \"m.onnx\"\nindex = \"i.fidx\"\n[[camera]]\nname = \"cell1\"\noperation = \"pick_place\"\nrate_hz = 2.0\nmetric = \"l2\"\n",
        )
        .expect("write");
        let cfg = AgentConfig::load(&p).expect("valid");
        assert_eq!(cfg.model, dir.path().join("m.onnx"));
        assert_eq!(cfg.cameras[0].metric, Metric::L2);
        assert_eq!(cfg.cameras[0].top_k, 3);
        assert_eq!(cfg.threads, 2);
    }

    #[test]
    fn rejects_bad_values_with_a_reason() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("agent.toml");
        std::fs::write(&p, "model = \"m\"\nindex = \"i\"\n[[camera]]\nname = \"a/b\"\noperation = \"x\"\nrate_hz = 2.0\n")
            .expect("write");
        let err = format!("{:#}", AgentConfig::load(&p).expect_err("bad camera id"));
        assert!(err.contains("a/b"), "{err}");
        std::fs::write(&p, "model = \"m\"\nindex = \"i\"\nbogus = 1\n[[camera]]\nname = \"a\"\noperation = \"x\"\nrate_hz = 2.0\n")
            .expect("write");
        assert!(format!("{:#}", AgentConfig::load(&p).expect_err("unknown key")).contains("bogus"));
    }
}
