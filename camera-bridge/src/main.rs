//! `failrag-camera-bridge`: one camera source in, zero-copy frames out.

use clap::Parser;
use failrag_camera_bridge::{publish, source};
use failrag_process as process;
use std::process::ExitCode;
use std::time::Duration;

/// Publishes the frames of one camera source into iceoryx2 shared memory (service `failrag/<CAMERA>/frames`),
/// where `failrag-agent` picks them up. Runs until the source ends or SIGTERM/SIGINT.
#[derive(Parser, Debug)]
#[command(
    version,
    after_help = "Examples:\n  failrag-camera-bridge --camera cell1 --source rtsp://10.0.0.21/stream1 --fps 2.5 --resize-width 960\n  failrag-camera-bridge --camera cell1 --source v4l2:/dev/video0 --fps 5\n  failrag-camera-bridge --camera cell1 --source file:commissioning/shift1.mp4 --fps 2 --loop\n  failrag-camera-bridge --camera cell1 --source dir:recordings/shift1 --fps 2 --loop\n  failrag-camera-bridge --camera cell1 --source synthetic:7 --fps 5\n\nOne process per camera; run several for several cameras (systemd: failrag-camera-bridge@<camera>)."
)]
struct Cli {
    /// Camera id to publish under: 1-32 of [A-Za-z0-9_.-]. The agent's config names the same id.
    #[arg(long)]
    camera: String,
    /// Frame source. Through ffmpeg (size read with ffprobe; reconnects with backoff when the stream drops):
    /// `rtsp://…`, `http(s)://…` (IP cameras), `v4l2:/dev/videoN` (USB cameras), `file:PATH` (a recorded video,
    /// read at its own rate). Without ffmpeg: `dir:PATH` replays the .png/.jpg files of a folder in name order;
    /// `synthetic:SEED` renders deterministic moving shapes.
    #[arg(long)]
    source: String,
    /// Frames per second to publish. A live source is dropped down to this rate (frames are never duplicated); a
    /// `dir:`/`synthetic:` replay is paced to it.
    #[arg(long, default_value_t = 5.0)]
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
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    process::init_logging();
    let result = (|| -> anyhow::Result<publish::Counters> {
        let stop = process::install_stop_flag()?;
        let ffmpeg = failrag_camera_bridge::ffmpeg::FfmpegOptions {
            resize_width: cli.resize_width,
            stall_timeout: Duration::from_secs_f64(cli.stall_timeout.max(0.5)),
            rtsp_transport: cli.rtsp_transport.clone(),
            retry_max: Duration::from_secs_f64(cli.retry_max),
            ..Default::default()
        };
        let mut src = source::open_source(&cli.source, cli.looping, &ffmpeg, std::sync::Arc::clone(&stop))?;
        let opts = publish::PublishOptions {
            camera: cli.camera.clone(),
            fps: cli.fps,
            max_frames: cli.frames,
            wait_for_subscriber: cli.wait_for_subscriber.map(Duration::from_secs_f64),
            ipc_prefix: cli.ipc_prefix.clone(),
            stats_every: Duration::from_secs_f64(cli.stats_every.max(0.1)),
        };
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
            ExitCode::FAILURE
        }
    }
}
