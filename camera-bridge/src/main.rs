//! `failrag-camera-bridge`: one camera source in, zero-copy frames out.

use anyhow::Context;
use clap::Parser;
use failrag_camera_bridge::publish;
use failrag_ipc::camera_source::CameraSource;
use failrag_process as process;
use std::process::ExitCode;
use std::time::Duration;

/// Publishes the frames of one camera source into iceoryx2 shared memory (service `failrag/<CAMERA>/frames`),
/// where `failrag-agent` picks them up. Runs until the source ends or SIGTERM/SIGINT.
#[derive(Parser, Debug)]
#[command(
    version,
    after_help = "Examples:\n  failrag-camera-bridge --config /etc/failrag/agent.toml --camera cell1   (its [camera.source] section)\n  failrag-camera-bridge --camera cell1 --source rtsp://10.0.0.21/stream1 --fps 2.5 --resize-width 960\n  failrag-camera-bridge --camera cell1 --source v4l2:/dev/video0 --fps 5\n  failrag-camera-bridge --camera cell1 --source file:commissioning/shift1.mp4 --fps 2 --loop\n  failrag-camera-bridge --camera cell1 --source dir:recordings/shift1 --fps 2 --loop\n  failrag-camera-bridge --camera cell1 --source synthetic:7 --fps 5\n\nOne process per camera; run several for several cameras (systemd: failrag-camera-bridge@<camera>).",
    after_long_help = failrag_process::ENVIRONMENT_HELP
)]
struct Cli {
    /// Camera id to publish under: 1-32 of [A-Za-z0-9_.-]. The agent's config names the same id.
    #[arg(long)]
    camera: String,
    /// The agent's config: the camera's source and options are read from its `[camera.source]` section (url, fps,
    /// loop, resize_width, rtsp_transport, stall_timeout, retry_max, password_file, metrics) and the IPC prefix from
    /// its `ipc_prefix`, so each camera is named once. A `--source` (or `FAILRAG_SOURCE`, the env-file form) takes
    /// the flags instead.
    #[arg(long, value_name = "FILE")]
    config: Option<std::path::PathBuf>,
    /// Frame source. Through ffmpeg (size read with ffprobe; reconnects with backoff when the stream drops):
    /// `rtsp://…`, `http(s)://…` (IP cameras), `v4l2:/dev/videoN` (USB cameras), `file:PATH` (a recorded video,
    /// read at its own rate). Without ffmpeg: `dir:PATH` replays the .png/.jpg files of a folder in name order;
    /// `synthetic:SEED` renders deterministic moving shapes.
    #[arg(long, env = "FAILRAG_SOURCE", required_unless_present = "config")]
    source: Option<String>,
    /// Frames per second to publish. A live source is dropped down to this rate (frames are never duplicated); a
    /// `dir:`/`synthetic:` replay is paced to it.
    #[arg(long, env = "FAILRAG_FPS", default_value_t = 5.0)]
    fps: f64,
    /// Replay a `dir:` or `file:` source endlessly.
    #[arg(long = "loop")]
    looping: bool,
    /// Scale ffmpeg sources to this width, keeping the aspect (height rounded to even). Default: native size.
    #[arg(long, value_name = "PIXELS")]
    resize_width: Option<u32>,
    /// RTSP transport: `tcp` (crosses NAT and firewalls) or `udp`. Default: ffmpeg's (UDP, then TCP when no packet
    /// arrives).
    #[arg(long, value_parser = ["tcp", "udp"])]
    rtsp_transport: Option<String>,
    /// Restart an ffmpeg source that delivers no frame for this long.
    #[arg(long, value_name = "SECONDS", default_value_t = 5.0, value_parser = process::parse_seconds)]
    stall_timeout: f64,
    /// File whose first line is the network camera's password, put into the `--source` URL (which names the user:
    /// `rtsp://viewer@10.0.0.21/stream1`). Under systemd, the credential `source-password` (`LoadCredential=`) is used
    /// when this is not given. The password never appears on a command line (ffmpeg reads the URL from a file of mode
    /// 0600) nor in a log line.
    #[arg(long, value_name = "FILE")]
    source_password_file: Option<std::path::PathBuf>,
    /// Longest wait between two attempts to reach a live source that is not there (yet): the wait doubles from
    /// 0.5 s up to this. The bridge keeps trying for as long as it takes; it does not exit.
    #[arg(long, value_name = "SECONDS", default_value_t = 10.0, value_parser = process::parse_seconds)]
    retry_max: f64,
    /// Stop after this many frames.
    #[arg(long)]
    frames: Option<u64>,
    /// Wait up to this many seconds for a subscriber before the first frame (useful for replays).
    #[arg(long, value_name = "SECONDS", value_parser = process::parse_seconds)]
    wait_for_subscriber: Option<f64>,
    /// iceoryx2 prefix isolating this deployment's shared memory; must match the agent's `ipc_prefix`.
    #[arg(long, env = "FAILRAG_IPC_PREFIX")]
    ipc_prefix: Option<String>,
    /// Seconds between counter log lines.
    #[arg(long, default_value_t = 30.0, value_parser = process::parse_seconds)]
    stats_every: f64,
    /// Serve Prometheus metrics (frames received, published and dropped, reconnects, the last frame's time) on
    /// `http://ADDR/metrics`; loopback only, e.g. `127.0.0.1:9465`. Off by default.
    #[arg(long, value_name = "ADDR")]
    metrics: Option<std::net::SocketAddr>,
}

/// The camera's password: the first line of `file`, or of the systemd credential `source-password`.
fn source_password(file: Option<&std::path::Path>) -> anyhow::Result<Option<String>> {
    let path = match file {
        Some(f) => f.to_path_buf(),
        None => match std::env::var_os("CREDENTIALS_DIRECTORY") {
            Some(dir) if std::path::Path::new(&dir).join("source-password").is_file() => {
                std::path::Path::new(&dir).join("source-password")
            }
            _ => return Ok(None),
        },
    };
    let text = std::fs::read_to_string(&path)
        .map_err(|e| anyhow::anyhow!("reading the camera password from {}: {e}", path.display()))?;
    let line = text.lines().next().unwrap_or("").trim_end_matches('\r').to_string();
    if line.is_empty() {
        anyhow::bail!("{} holds no password on its first line", path.display());
    }
    Ok(Some(line))
}

/// The source's settings, from the command line (and env file) or from the agent's config, with the metrics
/// counters when an endpoint serves them.
struct Settings {
    source: CameraSource,
    ipc_prefix: Option<String>,
    counters: Option<std::sync::Arc<std::sync::Mutex<publish::Counters>>>,
}

fn settings(cli: &Cli) -> anyhow::Result<(CameraSource, Option<String>)> {
    match (&cli.source, &cli.config) {
        (Some(url), _) => Ok((
            CameraSource {
                url: url.clone(),
                fps: cli.fps,
                looping: cli.looping,
                resize_width: cli.resize_width,
                rtsp_transport: cli.rtsp_transport.clone(),
                stall_timeout: cli.stall_timeout,
                retry_max: cli.retry_max,
                password_file: cli.source_password_file.clone(),
                metrics: cli.metrics,
            },
            cli.ipc_prefix.clone(),
        )),
        (None, Some(config)) => {
            let from_file = failrag_camera_bridge::config::bridge_settings(config, &cli.camera)?;
            // The command line's prefix (or FAILRAG_IPC_PREFIX) still wins, as for every flag given.
            Ok((from_file.source, cli.ipc_prefix.clone().or(from_file.ipc_prefix)))
        }
        (None, None) => anyhow::bail!("give --config FILE (the agent's config) or --source"),
    }
}

/// The settings and the opened source: everything a refused config stops.
fn prepare(
    cli: &Cli,
    stop: &std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> anyhow::Result<(Settings, Box<dyn failrag_camera_bridge::source::FrameSource>)> {
    let (source, ipc_prefix) = settings(cli)?;
    let password = source_password(source.password_file.as_deref())?;
    if failrag_camera_bridge::url::redact_url(&source.url) != source.url {
        tracing::warn!(
            "the source URL carries a password, which every user of this machine can read in /proc/PID/cmdline \
             or the config; give it with a password file or the systemd credential source-password instead"
        );
    }
    let ffmpeg = failrag_camera_bridge::ffmpeg::FfmpegOptions {
        password,
        resize_width: source.resize_width,
        stall_timeout: Duration::from_secs_f64(source.stall_timeout.max(0.5)),
        rtsp_transport: source.rtsp_transport.clone(),
        retry_max: Duration::from_secs_f64(source.retry_max),
        ..Default::default()
    };
    // The endpoint first: a refused address is a config error, before any camera is touched.
    let counters = match source.metrics {
        Some(listen) => {
            let counters = std::sync::Arc::new(std::sync::Mutex::new(publish::Counters::default()));
            let registry =
                failrag_camera_bridge::metrics::registry(&cli.camera, source.fps, std::sync::Arc::clone(&counters));
            let render = move || failrag_camera_bridge::metrics::render(&registry);
            process::metrics_http::serve(listen, render, std::sync::Arc::clone(stop))
                .map_err(|e| anyhow::anyhow!("metrics {listen}: {e}"))?;
            Some(counters)
        }
        None => None,
    };
    let src =
        failrag_camera_bridge::open::open_source(&source.url, source.looping, &ffmpeg, std::sync::Arc::clone(stop))?;
    Ok((Settings { source, ipc_prefix, counters }, src))
}

fn main() -> ExitCode {
    failrag_process::cli_docs::write_if_asked(<Cli as clap::CommandFactory>::command);
    let cli = Cli::parse();
    process::init_logging();
    let result = (|| -> anyhow::Result<publish::Counters> {
        let stop = process::install_stop_flag()?;
        // Everything up to the first frame is the config's: refused, it exits 78 and systemd does not restart it.
        let (settings, src) = prepare(&cli, &stop).context(process::Refused)?;
        let opts = publish::PublishOptions {
            camera: cli.camera.clone(),
            fps: settings.source.fps,
            max_frames: cli.frames,
            wait_for_subscriber: cli.wait_for_subscriber.map(Duration::from_secs_f64),
            ipc_prefix: settings.ipc_prefix.clone(),
            stats_every: Duration::from_secs_f64(cli.stats_every.max(0.1)),
            shared_counters: settings.counters,
        };
        let mut src = src;
        publish::run(src.as_mut(), &opts, &stop)
    })();
    match result {
        Ok(c) => {
            tracing::info!(
                received = c.received,
                published = c.published,
                dropped_rate = c.dropped_rate,
                dropped_backlog = c.dropped_backlog,
                reconnects = c.reconnects,
                unheard = c.unheard,
                skipped = c.skipped_by_source,
                send_errors = c.send_errors,
                "bridge stopped"
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!("{e:#}");
            process::exit_status(e.downcast_ref::<process::Refused>().is_some())
        }
    }
}
