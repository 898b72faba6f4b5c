//! `failrag-agent run`: the agent itself, a thin command over the library's supervisor (`supervisor::run`).

use anyhow::{Context, Result};
use failrag_agent::supervisor;
use failrag_method::config::AgentConfig;
use std::path::PathBuf;

/// Run the agent: subscribe to the cameras in the config, publish a verdict per window.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// The agent's TOML config (see deploy/agent.example.toml).
    #[arg(long)]
    config: PathBuf,
}

pub fn run(args: RunArgs) -> Result<()> {
    // A config the agent refuses exits 78: restarting would not fix it (the model and index are refused in
    // `supervisor::prepare`, the same way).
    let cfg = AgentConfig::load(&args.config).context(failrag_process::Refused)?;
    let stop = failrag_process::install_stop_flag()?;
    supervisor::run(&args.config, &cfg, stop)
}
