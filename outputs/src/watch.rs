//! `failrag-watch` (and `failrag-agent watch`): a verdict client. Subscribes to `failrag/<camera>/verdicts` and prints each verdict's
//! JSON body as one line on stdout. It links only the IPC contract, as any client would.

use anyhow::Result;
use failrag_ipc::{limits, names, services, Verdict};
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Print each verdict of a camera as one JSON line, as it arrives.
#[derive(clap::Args, Debug)]
pub struct WatchArgs {
    /// Camera id whose verdicts to print.
    #[arg(long)]
    pub camera: String,
    /// Exit after this many verdicts.
    #[arg(long)]
    pub count: Option<u64>,
    /// Exit after this many seconds; an error if --count was given and not reached.
    #[arg(long, value_name = "SECONDS")]
    pub timeout: Option<f64>,
    /// Also print up to this many verdicts published before watch started (at most 4).
    #[arg(long, default_value_t = 0)]
    pub history: usize,
    /// iceoryx2 prefix of the deployment (the agent config's ipc_prefix).
    #[arg(long, env = "FAILRAG_IPC_PREFIX")]
    pub ipc_prefix: Option<String>,
}

/// Runs watch as the command line asked, until its count, its timeout or a stop signal.
pub fn run_args(args: WatchArgs) -> Result<()> {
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
    run(&opts, &stop).map(|_| ())
}

pub struct WatchOptions {
    pub camera: String,
    pub ipc_prefix: Option<String>,
    /// Exit after this many verdicts.
    pub count: Option<u64>,
    /// Exit (with an error if `count` was not reached) after this long.
    pub timeout: Option<Duration>,
    /// Ask for up to this many verdicts published before the client connected.
    pub history: usize,
}

/// How long watch waits for an agent's publisher before it says that none is there.
pub const NO_PUBLISHER_WARNING: Duration = Duration::from_secs(3);

/// Returns the number of verdicts printed.
pub fn run(opts: &WatchOptions, stop: &AtomicBool) -> Result<u64> {
    names::validate_camera_id(&opts.camera)?;
    let config = services::ipc_config(opts.ipc_prefix.as_deref())?;
    let node = services::create_node(&config, &format!("failrag-watch-{}-{}", opts.camera, std::process::id()))?;
    let service = services::verdict_service(&node, &opts.camera)?;
    let events = services::event_service(&node, &names::verdict_service(&opts.camera), limits::VERDICT_MAX_NODES)?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(limits::VERDICT_SUBSCRIBER_BUFFER)
        .history_request(opts.history.min(limits::VERDICT_HISTORY))
        .create()
        .map_err(|e| anyhow::anyhow!("verdict subscriber: {e:?}"))?;
    let listener = events.listener_builder().create().map_err(|e| anyhow::anyhow!("verdict listener: {e:?}"))?;
    tracing::info!(service = %names::verdict_service(&opts.camera), "{}", failrag_process::log_events::WATCHING);

    let started = Instant::now();
    let mut printed = 0u64;
    let mut warned_alone = false;
    let stdout = std::io::stdout();
    loop {
        while let Some(sample) = subscriber.receive().map_err(|e| anyhow::anyhow!("verdict receive: {e:?}"))? {
            match Verdict::decode(sample.user_header(), sample.payload()) {
                Ok(v) => {
                    let mut out = stdout.lock();
                    serde_json::to_writer(&mut out, &v)?;
                    writeln!(out)?;
                    out.flush()?;
                    printed += 1;
                }
                Err(e) => tracing::warn!("unreadable verdict skipped: {e}"),
            }
            if opts.count.is_some_and(|c| printed >= c) {
                return Ok(printed);
            }
        }
        if stop.load(Ordering::Relaxed) {
            return Ok(printed);
        }
        // No publisher on the service after a few seconds: no agent serves this camera under this IPC config (its
        // own prefix or FAILRAG_IPC_CONFIG differs, or it runs as another user), and nothing would ever arrive.
        if !warned_alone && printed == 0 && started.elapsed() >= NO_PUBLISHER_WARNING {
            warned_alone = true;
            if iceoryx2::service::port_factory::PortFactory::dynamic_config(&service).number_of_publishers() == 0 {
                tracing::warn!(
                    service = %names::verdict_service(&opts.camera),
                    prefix = opts.ipc_prefix.as_deref().unwrap_or("(the config's)"),
                    ipc_config = std::env::var(services::IPC_CONFIG_ENV).as_deref().unwrap_or("(none: iceoryx2's defaults)"),
                    "{}", failrag_process::log_events::WATCH_NO_PUBLISHER
                );
            }
        }
        if let Some(t) = opts.timeout {
            if started.elapsed() >= t {
                if let Some(c) = opts.count {
                    anyhow::bail!("timed out after {:.1} s with {printed} of {c} verdicts", t.as_secs_f32());
                }
                return Ok(printed);
            }
        }
        if let Err(e) = listener.timed_wait(|_| {}, Duration::from_millis(100)) {
            tracing::warn!(error = ?e, "verdict listener wait failed");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}
