//! `failrag-watch`: print each verdict of a camera as one JSON line, as it arrives. The same client as
//! `failrag-agent watch`, in a binary that links only the IPC contract.

use clap::Parser;
use failrag_outputs::watch::{run_args, WatchArgs};
use std::process::ExitCode;

/// Print each verdict of a camera as one JSON line, as it arrives (a verdict client of the Fail-RAG agent).
#[derive(Parser, Debug)]
#[command(version, after_long_help = failrag_process::ENVIRONMENT_HELP)]
struct Cli {
    #[command(flatten)]
    args: WatchArgs,
}

fn main() -> ExitCode {
    failrag_process::cli_docs::write_if_asked(<Cli as clap::CommandFactory>::command);
    let cli = Cli::parse();
    failrag_process::init_logging();
    match run_args(cli.args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
