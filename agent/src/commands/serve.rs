//! `failrag-agent serve`: the local review page (see `failrag_agent::operator::serve`).

use anyhow::Result;
use failrag_agent::operator::serve::{self, ServeOptions};
use failrag_vlm::secret::Secret;
use std::net::SocketAddr;
use std::path::PathBuf;

/// The review page beside the agent: each camera's verdict live, recent windows with their references, and labels
/// that teach the agent a window it got wrong. A verdict client: the agent runs the same with or without it.
#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// The agent's config: its cameras, index, model, [capture] folder and dataset.
    #[arg(long)]
    config: PathBuf,
    /// Address to listen on. Loopback needs no token; any other address needs --token-file or a systemd
    /// credential named serve-token.
    #[arg(long, default_value = "127.0.0.1:8080")]
    listen: SocketAddr,
    /// File holding the page's token (first line, 32 bytes or more: `openssl rand -hex 32`), for a non-loopback --listen.
    #[arg(long)]
    token_file: Option<PathBuf>,
}

pub fn run(args: ServeArgs) -> Result<()> {
    let stop = failrag_process::install_stop_flag()?;
    let token = match &args.token_file {
        Some(p) => Some(Secret::from_file(p)?),
        None => Secret::from_credential("serve-token").transpose()?,
    };
    serve::run(ServeOptions { config_path: args.config, listen: args.listen, token }, stop)
}
