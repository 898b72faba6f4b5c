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
#[command(version, propagate_version = true)]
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

fn main() -> ExitCode {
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
            ExitCode::FAILURE
        }
    }
}
