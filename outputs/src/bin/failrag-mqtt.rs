//! `failrag-mqtt`: the agent's verdicts to an MQTT broker (Mosquitto, EMQX, HiveMQ, …) — every revision, the latest
//! final status and each failure object retained, availability with a last will, Home Assistant discovery. A verdict
//! client: it links only the IPC contract.

use clap::Parser;
use failrag_outputs::mqtt;
use std::path::PathBuf;
use std::process::ExitCode;

/// Forward the Fail-RAG agent's verdicts to an MQTT broker (a verdict client: it reads them over iceoryx2 like any
/// other). Topics: `BASE/CAMERA/verdict` (every revision, the contract's JSON), `BASE/CAMERA/status` (the latest
/// final status, retained), `BASE/CAMERA/object/NAME` (retained), `BASE/availability` (online, or offline as the
/// last will) and `BASE/CAMERA/availability`. The password comes from broker.password_file or the systemd
/// credential mqtt-password, never from the command line.
#[derive(Parser, Debug)]
#[command(version, after_long_help = failrag_process::ENVIRONMENT_HELP)]
struct Cli {
    /// The MQTT config (deploy/mqtt.example.toml explains every key).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Check the config (and read the password and TLS files) and exit: 0 when it would start.
    #[arg(long)]
    check: bool,
}

fn main() -> ExitCode {
    failrag_process::cli_docs::write_if_asked(<Cli as clap::CommandFactory>::command);
    let cli = Cli::parse();
    failrag_process::init_logging();
    let resolved = match mqtt::config::MqttConfig::load(&cli.config) {
        Ok(r) => r,
        Err(e) => {
            tracing::error!("{e:#}");
            return ExitCode::from(failrag_process::EX_CONFIG);
        }
    };
    if let Some(tls) = &resolved.config.broker.tls {
        if let Err(e) = mqtt::link::tls_config(tls) {
            tracing::error!("{}: {e:#}", cli.config.display());
            return ExitCode::from(failrag_process::EX_CONFIG);
        }
    }
    if cli.check {
        println!(
            "{}: ok (broker {}:{}, MQTT {}, {} cameras: {}, base topic {:?}{})",
            cli.config.display(),
            resolved.config.broker.host,
            resolved.port,
            match resolved.config.broker.protocol {
                mqtt::config::Protocol::V311 => "3.1.1",
                mqtt::config::Protocol::V5 => "5",
            },
            resolved.cameras.len(),
            resolved.cameras.join(", "),
            resolved.config.publish.base_topic,
            if resolved.config.homeassistant.is_some() { ", Home Assistant discovery" } else { "" }
        );
        return ExitCode::SUCCESS;
    }
    let stop = match failrag_process::install_stop_flag() {
        Ok(s) => s,
        Err(e) => {
            tracing::error!("signal handlers: {e}");
            return ExitCode::FAILURE;
        }
    };
    match mqtt::run(&resolved, &stop) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
