//! `failrag-opcua --config FILE`: the agent's verdicts as OPC UA variables for PLCs and SCADA.

use clap::Parser;
use failrag_outputs::opcua::{self, config::OpcuaConfig};
use std::process::ExitCode;

/// Serves every camera's latest final verdict (overall status, scenario, per-object statuses, window id and times,
/// an alive flag and a heartbeat) as OPC UA variables in a namespace of its own. A verdict client: it reads the
/// verdicts over iceoryx2 as `failrag-agent watch` does, so a PLC that polls hard or a client that hangs changes
/// nothing for the agent. User name and password only, over encrypted endpoints; see deploy/opcua.example.toml.
#[derive(Parser, Debug)]
#[command(version, after_long_help = failrag_process::ENVIRONMENT_HELP)]
struct Cli {
    /// The config (deploy/opcua.example.toml explains every key).
    #[arg(long, value_name = "FILE")]
    config: std::path::PathBuf,
    /// Check the config (cameras, users and their password files) and exit: 0 when it would start, 78 when not.
    #[arg(long)]
    check: bool,
}

/// EX_CONFIG: the units carry RestartPreventExitStatus=78, so a refused config stops at once with its reason.
const EX_CONFIG: u8 = failrag_process::EX_CONFIG;

fn main() -> ExitCode {
    failrag_process::cli_docs::write_if_asked(<Cli as clap::CommandFactory>::command);
    let cli = Cli::parse();
    failrag_process::init_logging();
    let resolved = match OpcuaConfig::load(&cli.config) {
        Ok(r) => r,
        Err(e) => {
            tracing::error!("{e:#}");
            return ExitCode::from(EX_CONFIG);
        }
    };
    if cli.check {
        println!(
            "{}: ok — cameras {}, {} user(s), opc.tcp://{}:{}/, namespace {}",
            cli.config.display(),
            resolved.cameras.join(", "),
            resolved.users.len(),
            resolved.config.server.host,
            resolved.config.server.port,
            resolved.config.server.namespace_uri
        );
        return ExitCode::SUCCESS;
    }
    let stop = match failrag_process::install_stop_flag() {
        Ok(s) => s,
        Err(e) => {
            tracing::error!("installing the signal handlers: {e}");
            return ExitCode::FAILURE;
        }
    };
    match opcua::run(&resolved, &stop) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
