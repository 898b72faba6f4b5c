//! Logging through `tracing`, readable on a terminal and in journald.

use tracing_subscriber::EnvFilter;

/// Logs to stderr at `FAILRAG_LOG` (default `info`). Under systemd (`JOURNAL_STREAM` set) journald adds its own
/// timestamps, so none are printed, and no colours.
pub fn init() {
    let under_journald = std::env::var_os("JOURNAL_STREAM").is_some();
    let builder = tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_env("FAILRAG_LOG").unwrap_or_else(|_| EnvFilter::new("info")))
        .with_writer(std::io::stderr)
        .with_ansi(!under_journald && std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false);
    let _ = if under_journald { builder.without_time().try_init() } else { builder.try_init() };
}
