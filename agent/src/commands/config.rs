//! `failrag-agent config check | example`.

use anyhow::{Context, Result};
use failrag_agent::config::AgentConfig;
use failrag_agent::preflight;
use std::path::{Path, PathBuf};

#[derive(clap::Subcommand, Debug)]
pub enum ConfigCommand {
    /// Parse and validate a config: every key, the model and index files, and that the index serves every camera.
    /// Exit status 0 only when the agent would start with it.
    Check { file: PathBuf },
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

/// The same checks as `run` makes before it starts, without loading the model into tract.
fn check(path: &Path) -> Result<()> {
    let cfg = AgentConfig::load(path)?;
    let sha = failrag_clip::sha256_file(&cfg.model)
        .with_context(|| format!("{}: key `model` ({})", path.display(), cfg.model.display()))?;
    let index = preflight::open_index(path, &cfg)?;
    preflight::check(path, &cfg, &sha, &index)?;
    println!(
        "{}: ok ({} cameras, model {}, index {} with {} entries)",
        path.display(),
        cfg.cameras.len(),
        cfg.model.display(),
        cfg.index.display(),
        index.len()
    );
    Ok(())
}
