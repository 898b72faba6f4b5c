//! `failrag-agent config check | example`.

use anyhow::{Context, Result};
use failrag_method::config::AgentConfig;
use std::path::{Path, PathBuf};

#[derive(clap::Subcommand, Debug)]
pub enum ConfigCommand {
    /// Parse and validate a config: every key, the model and index files, and that the index serves every camera.
    /// Exit status 0 only when the agent would start with it.
    Check {
        /// The agent's config file (TOML).
        file: PathBuf,
    },
    /// Print the documented example config (deploy/agent.example.toml).
    Example,
}

pub fn run(cmd: ConfigCommand) -> Result<()> {
    match cmd {
        ConfigCommand::Example => {
            print!("{}", include_str!("../../../deploy/agent.example.toml"));
            Ok(())
        }
        ConfigCommand::Check { file } => check(&file),
    }
}

/// Every check `run` makes before it serves a camera (`supervisor::prepare`): the config, the model loaded into tract, the
/// index against both, the encoder's time against the cameras' budget, the VLM's token and CA files, the iceoryx2
/// settings, and the capture store's folder (readable, writable; `operator::capture::check`). It changes nothing,
/// does not open shared memory and does not call the VLM host.
fn check(path: &Path) -> Result<()> {
    let cfg = AgentConfig::load(path)?;
    let prepared = failrag_agent::supervisor::prepare(path, &cfg)?;
    let capture = match &cfg.capture {
        Some(c) => {
            let (windows, bytes) = failrag_agent::operator::capture::check(c)
                .with_context(|| format!("{}: section [capture]", path.display()))?;
            format!(", capture store {} with {windows} windows ({:.1} MB)", c.dir.display(), bytes as f64 / 1e6)
        }
        None => String::new(),
    };
    println!(
        "{}: ok ({} cameras, model {}, index {} with {} entries{}{capture})",
        path.display(),
        cfg.cameras.len(),
        cfg.model.display(),
        cfg.index.display(),
        prepared.index.len(),
        if prepared.vlm.is_some() { ", VLM configured" } else { "" }
    );
    if let Some(v) = &cfg.vlm {
        println!(
            "  VLM host {} ({}), model {}: not contacted here; `failrag-agent vlm check --config {}` probes it",
            v.url,
            v.api.name(),
            v.model,
            path.display()
        );
    }
    for plan in &prepared.plans {
        let c = &plan.camera;
        let open_set = match plan.open_set {
            Some(d) => format!("open-set threshold {d}: farther windows match nothing in memory"),
            None => "no open-set threshold: the nearest scenario is always named".to_string(),
        };
        println!(
            "  camera {}: {} at {} Hz, {} retrieval, metric {}, top {}; {open_set}",
            c.name,
            c.operation,
            c.rate_hz,
            plan.retrieval.name(),
            c.metric.name(),
            c.top_k
        );
        if let Some(r) = plan.region {
            let whose = if c.roi.is_some() { "the camera's roi" } else { "the index's" };
            println!("    frames cropped to the region {r} (x,y,width,height; {whose})");
        }
    }
    Ok(())
}
