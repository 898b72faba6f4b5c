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

/// systemd's notification protocol (sd_notify(3)), spoken directly on `$NOTIFY_SOCKET`: a datagram of
/// `KEY=VALUE` lines. Does nothing (returns false) when not started by systemd with `Type=notify`.
pub mod sd_notify {
    use std::os::unix::net::UnixDatagram;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::time::{Duration, Instant};

    /// Sends `state` (e.g. `"READY=1\nSTATUS=running"`).
    pub fn notify(state: &str) -> bool {
        let Some(path) = std::env::var_os("NOTIFY_SOCKET") else { return false };
        let Ok(socket) = UnixDatagram::unbound() else { return false };
        let bytes = path.as_encoded_bytes();
        let sent = if let Some(name) = bytes.strip_prefix(b"@") {
            // Abstract socket namespace.
            use std::os::linux::net::SocketAddrExt;
            std::os::unix::net::SocketAddr::from_abstract_name(name).and_then(|addr| socket.send_to_addr(state.as_bytes(), &addr))
        } else {
            socket.send_to(state.as_bytes(), std::path::Path::new(&path))
        };
        sent.is_ok()
    }

    /// The watchdog interval systemd expects pings within (`WatchdogSec=`), if it is on for this process.
    pub fn watchdog_interval() -> Option<Duration> {
        let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
        if let Ok(pid) = std::env::var("WATCHDOG_PID") {
            if pid.parse::<u32>().ok()? != std::process::id() {
                return None;
            }
        }
        (usec > 0).then(|| Duration::from_micros(usec))
    }

    static LAST_PING_MS: AtomicU64 = AtomicU64::new(0);

    /// Pings the watchdog at most every half interval. Call it from the loop whose progress it vouches for.
    pub fn watchdog_ping() {
        static START: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
        let Some(interval) = watchdog_interval() else { return };
        let now = START.get_or_init(Instant::now).elapsed().as_millis() as u64;
        if now.saturating_sub(LAST_PING_MS.load(Ordering::Relaxed)) >= interval.as_millis() as u64 / 2 {
            LAST_PING_MS.store(now, Ordering::Relaxed);
            notify("WATCHDOG=1");
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn messages_reach_the_socket_named_by_notify_socket() {
            let dir = tempfile::tempdir().expect("tempdir");
            let path = dir.path().join("notify.sock");
            let server = UnixDatagram::bind(&path).expect("bind");
            // SAFETY (test): no other thread of this test binary reads NOTIFY_SOCKET concurrently.
            unsafe { std::env::set_var("NOTIFY_SOCKET", &path) };
            assert!(notify("READY=1\nSTATUS=testing"));
            let mut buf = [0u8; 64];
            let n = server.recv(&mut buf).expect("recv");
            assert_eq!(&buf[..n], b"READY=1\nSTATUS=testing");
            unsafe { std::env::remove_var("NOTIFY_SOCKET") };
            assert!(!notify("READY=1"));
        }
    }
}
