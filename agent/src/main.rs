//! `failrag-agent`: the Fail-RAG agent and its tools. Each subcommand lives in its own file under `commands/`.

mod commands;

use clap::{Parser, Subcommand};
use commands::{
    config::ConfigCommand, dataset::DatasetCommand, eval::EvalArgs, index::IndexCommand, model::ModelCommand,
    run::RunArgs, serve::ServeArgs, vlm::VlmCommand, watch::WatchArgs,
};
use std::process::ExitCode;

/// Watches robot cells through their cameras and says, per window of frames, whether the operation looks normal or
/// anomalous, which part failed and why: frames are tiled into a time-sequence image, embedded with a CLIP image
/// encoder, and matched against an index of labelled failure scenarios.
#[derive(Parser, Debug)]
#[command(
    version = failrag_agent::build_info::VERSION,
    long_version = leak(failrag_agent::build_info::long_version()),
    propagate_version = true,
    after_long_help = after_help()
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the agent: subscribe to the cameras in the config, publish a verdict per window.
    Run(RunArgs),
    /// Build, inspect and verify .fidx embedding indexes.
    #[command(subcommand)]
    Index(IndexCommand),
    /// Print each verdict of a camera as one JSON line, as it arrives.
    Watch(WatchArgs),
    /// Inspect an ONNX CLIP image encoder and embed images with it.
    #[command(subcommand)]
    Model(ModelCommand),
    /// How well retrieval identifies the failures of a labelled dataset (the paper's protocol, with intervals).
    Eval(EvalArgs),
    /// Make datasets: `dataset synth` renders the paper's five operations as a synthetic robot-cell dataset.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// The local review page: live verdicts, recent windows, and labels that teach the agent a new failure.
    Serve(ServeArgs),
    /// Check a config file, or print a documented example.
    #[command(subcommand)]
    Config(ConfigCommand),
    /// Check the config's VLM host (Ollama or OpenAI-compatible) as the running agent would talk to it.
    #[command(subcommand)]
    Vlm(VlmCommand),
}

/// The environment (shared with the other binaries) and the agent's own kernel overrides, under `--help`.
fn after_help() -> String {
    format!(
        "{}\nKernel overrides (to compare paths; the default is the best the CPU has, `--version` names it):
  FAILRAG_DENSE_ISA   the encoder's matmul kernels: avx2, sse2 or portable
  FAILRAG_NO_AVX512   set: the index search runs its AVX2 loop
  FAILRAG_RESIZE_ISA  the compositor's and CLIP preprocessing's resize: avx2, sse4.1, neon or none",
        failrag_process::ENVIRONMENT_HELP
    )
}

/// clap keeps `&'static str`s; the long version is built once per process.
fn leak(text: String) -> &'static str {
    Box::leak(text.into_boxed_str())
}

fn main() -> ExitCode {
    failrag_process::cli_docs::write_if_asked(<Cli as clap::CommandFactory>::command);
    let cli = Cli::parse();
    failrag_process::init_logging();
    let result = match cli.command {
        Command::Run(args) => commands::run::run(args),
        Command::Index(cmd) => commands::index::run(cmd),
        Command::Watch(args) => commands::watch::run(args),
        Command::Model(cmd) => commands::model::run(cmd),
        Command::Config(cmd) => commands::config::run(cmd),
        Command::Serve(args) => commands::serve::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Dataset(cmd) => commands::dataset::run(cmd),
        Command::Vlm(cmd) => commands::vlm::run(cmd),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            failrag_process::exit_status(e.downcast_ref::<failrag_process::Refused>().is_some())
        }
    }
}
