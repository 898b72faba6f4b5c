//! `failrag-agent watch`: print each verdict of a camera as one JSON line (the library's verdict client).

use anyhow::Result;
use failrag_agent::watch::{self, WatchOptions};
use std::time::Duration;

/// Print each verdict of a camera as one JSON line, as it arrives.
#[derive(clap::Args, Debug)]
pub struct WatchArgs {
    /// Camera id whose verdicts to print.
    #[arg(long)]
    camera: String,
    /// Exit after this many verdicts.
    #[arg(long)]
    count: Option<u64>,
    /// Exit after this many seconds; an error if --count was given and not reached.
    #[arg(long, value_name = "SECONDS")]
    timeout: Option<f64>,
    /// Also print up to this many verdicts published before watch started (at most 4).
    #[arg(long, default_value_t = 0)]
    history: usize,
    /// iceoryx2 prefix of the deployment (the agent config's ipc_prefix).
    #[arg(long, env = "FAILRAG_IPC_PREFIX")]
    ipc_prefix: Option<String>,
}

pub fn run(args: WatchArgs) -> Result<()> {
    let stop = failrag_process::install_stop_flag()?;
    let timeout = match args.timeout {
        Some(s) => Some(
            Duration::try_from_secs_f64(s).map_err(|_| anyhow::anyhow!("--timeout {s}: not a duration in seconds"))?,
        ),
        None => None,
    };
    let opts = WatchOptions {
        camera: args.camera,
        ipc_prefix: args.ipc_prefix,
        count: args.count,
        timeout,
        history: args.history,
    };
    watch::run(&opts, &stop).map(|_| ())
}
