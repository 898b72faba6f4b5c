//! Process conventions shared by the bridge and the agent: how they log and how they stop.

use anyhow::{Context, Result};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use tracing_subscriber::EnvFilter;

/// Logs to stderr at `FAILRAG_LOG` (default `info`). Under systemd (`JOURNAL_STREAM` set) journald adds its own
/// timestamps, so none are printed, and no colours.
pub fn init_logging() {
    let under_journald = std::env::var_os("JOURNAL_STREAM").is_some();
    let builder = tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_env("FAILRAG_LOG").unwrap_or_else(|_| EnvFilter::new("info")))
        .with_writer(std::io::stderr)
        .with_ansi(!under_journald && std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false);
    let _ = if under_journald { builder.without_time().try_init() } else { builder.try_init() };
}

/// A flag set by SIGTERM or SIGINT; a second signal exits at once (for an operator whose process hangs).
pub fn install_stop_flag() -> Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register_conditional_shutdown(sig, 1, Arc::clone(&flag)).context("signal handler")?;
        signal_hook::flag::register(sig, Arc::clone(&flag)).context("signal handler")?;
    }
    Ok(flag)
}

/// A flag set by SIGHUP (the agent reloads its index on it); the caller clears it after acting.
pub fn install_reload_flag() -> Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGHUP, Arc::clone(&flag)).context("SIGHUP handler")?;
    Ok(flag)
}
