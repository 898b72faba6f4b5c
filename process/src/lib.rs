//! Process conventions shared by the bridge, the agent and the verdict clients built with them: how they log, how
//! they stop and reload, how they talk to systemd, and how they list a folder of images.

pub mod cli_docs;
pub mod metrics_http;

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use tracing_subscriber::EnvFilter;

/// How log lines leave the process, from `FAILRAG_LOG_FORMAT`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogFormat {
    /// Text on stderr, with times and colours on a terminal.
    Text,
    /// One JSON object per line on stderr (time, level, fields, message) for collectors other than journald.
    Json,
    /// journald's native protocol: each line with its priority (ERROR 3, WARN 4, INFO 5, DEBUG 6, TRACE 7) and its
    /// fields as journal fields (`CAMERA=cell1`, `WINDOW=17`), so `journalctl -p warning` and
    /// `journalctl CAMERA=cell1` select them.
    Journal,
}

/// The environment variables every Fail-RAG binary reads, for the `--help` texts.
pub const ENVIRONMENT_HELP: &str = "Environment:
  FAILRAG_LOG         log filter: error, warn, info (default), debug, trace, or per module (failrag_vlm=debug)
  FAILRAG_LOG_FORMAT  auto (default: journal when stderr is systemd's journal, else text), text, json, journal
  FAILRAG_IPC_CONFIG  iceoryx2 config file (root folder, prefix); the agent, bridges and clients must name the same
  FAILRAG_IPC_PREFIX  (bridge, watch) iceoryx2 prefix isolating a deployment; must match the agent's ipc_prefix
  JOURNAL_STREAM      set by systemd when stderr goes to the journal (then no times nor colours are printed)
  CREDENTIALS_DIRECTORY  set by systemd's LoadCredential=: secrets (VLM token, camera and broker passwords)
Exit status: 0 done, 1 failed (systemd restarts), 2 bad command line, 78 refused config, model or index (EX_CONFIG;
  the units carry RestartPreventExitStatus=78, so they stop with the reason instead of restarting).";

impl LogFormat {
    /// `FAILRAG_LOG_FORMAT`: `text`, `json` or `journal`; unset or `auto` is journal when stderr is the journal
    /// (systemd's `JOURNAL_STREAM` names stderr's device and inode), text otherwise.
    pub fn from_env() -> Result<LogFormat, String> {
        match std::env::var("FAILRAG_LOG_FORMAT").ok().as_deref().map(str::trim) {
            None | Some("" | "auto") => Ok(if stderr_is_journal() { LogFormat::Journal } else { LogFormat::Text }),
            Some("text") => Ok(LogFormat::Text),
            Some("json") => Ok(LogFormat::Json),
            Some("journal") => Ok(LogFormat::Journal),
            Some(other) => Err(format!("FAILRAG_LOG_FORMAT={other:?}: use auto, text, json or journal")),
        }
    }
}

/// Whether stderr is the stream systemd connected to journald: `JOURNAL_STREAM` is `DEVICE:INODE` of it (a child
/// that inherited the variable but writes elsewhere does not match).
fn stderr_is_journal() -> bool {
    use std::os::fd::AsFd;
    use std::os::unix::fs::MetadataExt;
    let Some(stream) = std::env::var_os("JOURNAL_STREAM") else { return false };
    let Some((dev, ino)) = stream.to_str().and_then(|s| s.split_once(':')) else { return false };
    let Ok(fd) = std::io::stderr().as_fd().try_clone_to_owned() else { return false };
    let Ok(meta) = std::fs::File::from(fd).metadata() else { return false };
    dev.parse() == Ok(meta.dev()) && ino.parse() == Ok(meta.ino())
}

/// Logs at `FAILRAG_LOG` (default `info`) in the format of `FAILRAG_LOG_FORMAT` ([`LogFormat::from_env`]). Under
/// journald no times are printed (the journal has its own); when the journal's socket cannot be opened the lines go
/// to stderr as text, and a bad `FAILRAG_LOG_FORMAT` is said on the first line rather than refusing to start.
pub fn init_logging() {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let filter = || EnvFilter::try_from_env("FAILRAG_LOG").unwrap_or_else(|_| EnvFilter::new("info"));
    let (format, format_problem) = match LogFormat::from_env() {
        Ok(f) => (f, None),
        Err(why) => (LogFormat::Text, Some(why)),
    };
    let under_journald = std::env::var_os("JOURNAL_STREAM").is_some();
    let mut journal_problem = None;
    if format == LogFormat::Journal {
        // Field names as the code writes them (`camera` → CAMERA), without tracing-journald's `F_` prefix.
        match tracing_journald::layer() {
            Ok(layer) => {
                let _ = tracing_subscriber::registry().with(filter()).with(layer.with_field_prefix(None)).try_init();
                return;
            }
            Err(e) => journal_problem = Some(format!("journald's socket cannot be opened ({e}); logging to stderr")),
        }
    }
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter())
        .with_writer(std::io::stderr)
        .with_ansi(!under_journald && std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false);
    let _ = match (format, under_journald) {
        (LogFormat::Json, _) => builder.json().flatten_event(true).try_init(),
        (_, true) => builder.without_time().try_init(),
        (_, false) => builder.try_init(),
    };
    for problem in [format_problem, journal_problem].into_iter().flatten() {
        tracing::warn!("{problem}");
    }
}

/// EX_CONFIG of sysexits.h: the exit status of a binary that refuses its config, model or index. The units carry
/// `RestartPreventExitStatus=78`: restarting would not fix it, so systemd stops the unit with the reason.
pub const EX_CONFIG: u8 = 78;

/// Marks an error as a refusal of the config, model or index (exit [`EX_CONFIG`]), as the context of the error
/// that says why: `result.context(Refused)`.
#[derive(Debug, Clone, Copy)]
pub struct Refused;

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("refused at start-up (exit 78; systemd does not restart it until this is fixed)")
    }
}

/// The exit status of a failed run: [`EX_CONFIG`] when it was `refused` (the error's [`Refused`] context), 1
/// otherwise: `exit_status(error.downcast_ref::<Refused>().is_some())`.
pub fn exit_status(refused: bool) -> std::process::ExitCode {
    if refused {
        std::process::ExitCode::from(EX_CONFIG)
    } else {
        std::process::ExitCode::FAILURE
    }
}

/// A flag set by SIGTERM or SIGINT; a second signal exits at once (for an operator whose process hangs).
pub fn install_stop_flag() -> std::io::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register_conditional_shutdown(sig, 1, Arc::clone(&flag))?;
        signal_hook::flag::register(sig, Arc::clone(&flag))?;
    }
    Ok(flag)
}

/// A flag set by SIGHUP (the agent reloads its index on it); the caller clears it after acting.
pub fn install_reload_flag() -> std::io::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGHUP, Arc::clone(&flag))?;
    Ok(flag)
}

/// Image files (`.png`, `.jpg`, `.jpeg`) of a directory, in byte order of their names: a replayed folder's frames,
/// a dataset instance's window.
pub fn list_images(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && is_image(p))
        .collect();
    files.sort();
    Ok(files)
}

/// Whether a path names an image by its extension (case-insensitive).
pub fn is_image(p: &Path) -> bool {
    matches!(
        p.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

/// Largest side of an image file read from a dataset, a replay folder or a query (8K UHD is 7680).
pub const MAX_IMAGE_SIDE: u32 = 8192;
/// Largest decoded image in bytes (8192 × 8192 RGB is 192 MiB; an RGBA 16-bit PNG of that size would be more).
pub const MAX_IMAGE_ALLOC: u64 = 256 << 20;

/// Decodes an image file as RGB, refusing one whose header declares more than [`MAX_IMAGE_SIDE`] on a side (or would
/// need more than [`MAX_IMAGE_ALLOC`]) before any pixel is allocated: a 60-byte PNG can claim 100 000 × 100 000 pixels
/// and take 30 GB to decode.
pub fn read_image(path: &Path) -> Result<image::RgbImage, ImageReadError> {
    let what = || path.display().to_string();
    let reader = image::ImageReader::open(path)
        .map_err(|source| ImageReadError::Open { what: what(), source })?
        .with_guessed_format()
        .map_err(|source| ImageReadError::Open { what: what(), source })?;
    decode_limited(reader, &what())
}

/// Why an image file (or an image in memory) cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ImageReadError {
    #[error("{what}: {source}")]
    Open { what: String, source: std::io::Error },
    #[error("{what}: {source} (at most {MAX_IMAGE_SIDE} × {MAX_IMAGE_SIDE} pixels are read)")]
    TooLarge { what: String, source: image::error::LimitError },
    #[error("decoding {what}: {source}")]
    Decode { what: String, source: image::ImageError },
}

/// [`read_image`] for an image in memory (a thumbnail from an index file), `what` naming it in errors.
pub fn decode_image(bytes: &[u8], what: &str) -> Result<image::RgbImage, ImageReadError> {
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|source| ImageReadError::Open { what: what.to_string(), source })?;
    decode_limited(reader, what)
}

fn decode_limited<R: std::io::BufRead + std::io::Seek>(
    mut reader: image::ImageReader<R>,
    what: &str,
) -> Result<image::RgbImage, ImageReadError> {
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_IMAGE_ALLOC);
    reader.limits(limits);
    match reader.decode() {
        Ok(img) => Ok(img.to_rgb8()),
        Err(image::ImageError::Limits(source)) => Err(ImageReadError::TooLarge { what: what.to_string(), source }),
        Err(source) => Err(ImageReadError::Decode { what: what.to_string(), source }),
    }
}

/// Longest duration any setting takes, in seconds (30 days): beyond it a value is a typo, and `inf` or `1e300` would
/// panic in `Duration::from_secs_f64`.
pub const MAX_SECONDS: f64 = 30.0 * 24.0 * 3600.0;

/// Checks a duration in seconds from a config file or a command line: finite, ≥ 0 and ≤ [`MAX_SECONDS`]. The error
/// names the value; callers put the key or flag in front of it.
pub fn check_seconds(value: f64) -> Result<std::time::Duration, SecondsError> {
    if value.is_finite() && (0.0..=MAX_SECONDS).contains(&value) {
        Ok(std::time::Duration::from_secs_f64(value))
    } else {
        Err(SecondsError::OutOfRange(value))
    }
}

/// Why a duration in seconds is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SecondsError {
    #[error("{0:?} is not a number of seconds")]
    NotANumber(String),
    #[error("{0} s is not a duration: it must be a number of seconds from 0 to {MAX_SECONDS}")]
    OutOfRange(f64),
}

/// A clap value parser for seconds (`--stall-timeout 5`), refusing what [`check_seconds`] refuses.
pub fn parse_seconds(text: &str) -> Result<f64, SecondsError> {
    let value: f64 = text.trim().parse().map_err(|_| SecondsError::NotANumber(text.to_string()))?;
    check_seconds(value).map(|_| value)
}

/// systemd's notification protocol (sd_notify(3)) through the `sd-notify` crate: READY, STATUS, WATCHDOG and
/// STOPPING on `$NOTIFY_SOCKET`. Each call does nothing when the process was not started by systemd with
/// `Type=notify`; a failed send is logged at debug level, never an error (the service keeps working).
pub mod sd_notify {
    use sd_notify::NotifyState;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::time::{Duration, Instant};

    fn send(states: &[NotifyState]) {
        if let Err(e) = sd_notify::notify(states) {
            tracing::debug!("sd_notify failed: {e}");
        }
    }

    /// Start-up is done; `status` is the first STATUS line (`systemctl status`).
    pub fn ready(status: &str) {
        send(&[NotifyState::Ready, NotifyState::Status(status)]);
    }

    /// The STATUS line `systemctl status` shows.
    pub fn status(status: &str) {
        send(&[NotifyState::Status(status)]);
    }

    /// The process is stopping (systemd then waits for it instead of counting it as failed).
    pub fn stopping() {
        send(&[NotifyState::Stopping]);
    }

    /// The watchdog interval systemd expects pings within (`WatchdogSec=`), if it is on for this process.
    pub fn watchdog_interval() -> Option<Duration> {
        sd_notify::watchdog_enabled().filter(|d| !d.is_zero())
    }

    static LAST_PING_MS: AtomicU64 = AtomicU64::new(0);

    /// Pings the watchdog at most every half interval. Call it from the loop whose progress it vouches for.
    pub fn watchdog_ping() {
        static START: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
        let Some(interval) = watchdog_interval() else { return };
        let now = START.get_or_init(Instant::now).elapsed().as_millis() as u64;
        if now.saturating_sub(LAST_PING_MS.load(Ordering::Relaxed)) >= interval.as_millis() as u64 / 2 {
            LAST_PING_MS.store(now, Ordering::Relaxed);
            send(&[NotifyState::Watchdog]);
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;
        use std::os::unix::net::UnixDatagram;

        #[test]
        fn messages_reach_the_socket_named_by_notify_socket() {
            let dir = tempfile::tempdir().expect("tempdir");
            let path = dir.path().join("notify.sock");
            let server = UnixDatagram::bind(&path).expect("bind");
            server.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
            // SAFETY: this is the only test of this binary that touches the environment, so no other thread reads
            // or writes it meanwhile.
            unsafe { std::env::set_var("NOTIFY_SOCKET", &path) };
            ready("testing");
            let mut buf = [0u8; 64];
            let n = server.recv(&mut buf).expect("recv");
            assert_eq!(
                std::str::from_utf8(&buf[..n]).expect("utf-8").lines().collect::<Vec<_>>(),
                ["READY=1", "STATUS=testing"]
            );
            stopping();
            let n = server.recv(&mut buf).expect("recv");
            assert_eq!(&buf[..n], b"STOPPING=1\n");
            // SAFETY: as above.
            unsafe { std::env::remove_var("NOTIFY_SOCKET") };
        }

        #[test]
        fn images_are_listed_in_name_order() {
            let dir = tempfile::tempdir().expect("tempdir");
            for name in ["b.PNG", "a.jpg", "c.txt", "d.jpeg"] {
                std::fs::write(dir.path().join(name), b"x").expect("write");
            }
            std::fs::create_dir(dir.path().join("e.png")).expect("a folder named like an image");
            let names: Vec<String> = crate::list_images(dir.path())
                .expect("lists")
                .iter()
                .map(|p| p.file_name().expect("name").to_string_lossy().into_owned())
                .collect();
            assert_eq!(names, ["a.jpg", "b.PNG", "d.jpeg"]);
            assert!(crate::list_images(&dir.path().join("missing")).is_err());
        }
    }
}

/// The log messages operators grep journald for and tests wait on, defined once so that neither copies them.
pub mod log_events {
    /// The agent started every camera's pipeline.
    pub const AGENT_RUNNING: &str = "agent running";
    /// The agent finished the windows in flight and stopped.
    pub const AGENT_STOPPED: &str = "agent stopped";
    /// One verdict published (fields: camera, window, revision, mode, status, …).
    pub const VERDICT: &str = "verdict";
    /// A new index file took over.
    pub const INDEX_REPLACED: &str = "index replaced";
    /// A new index file failed a check; the old one stays in service.
    pub const INDEX_REFUSED: &str = "new index refused, the old one stays in service";
    /// A frame failed its header check.
    pub const FRAME_REJECTED: &str = "malformed frame rejected";
    /// A gap or a restarted bridge discarded the window in progress.
    pub const STREAM_BREAK: &str = "stream break: window in progress discarded";
    /// The agent's periodic counters of one camera.
    pub const PIPELINE_COUNTERS: &str = "pipeline counters";
    /// The VLM host answered its probe and warm-up.
    pub const VLM_HOST_READY: &str = "VLM host ready";
    /// A probe of the VLM host failed.
    pub const VLM_PROBE_FAILED: &str = "VLM host probe failed";
    /// Consecutive failures or a refusal opened the VLM circuit: verdicts are retrieval-only until a probe succeeds.
    pub const VLM_CIRCUIT_OPENED: &str = "VLM circuit opened";
    /// The bridge publishes (fields: camera, geometry, fps).
    pub const PUBLISHING_FRAMES: &str = "publishing frames";
    /// The bridge's periodic counters.
    pub const BRIDGE_COUNTERS: &str = "bridge counters";
    /// ffprobe read a video source's size.
    pub const SOURCE_PROBED: &str = "video source probed";
    /// A video source dropped or stalled; the bridge restarts it with backoff.
    pub const RECONNECTING: &str = "reconnecting the video source";
    /// A live source cannot be probed yet (camera not up, or gone); the bridge keeps trying with backoff.
    pub const WAITING_FOR_SOURCE: &str = "waiting for the source";
    /// A verdict client subscribed.
    pub const WATCHING: &str = "watching verdicts";
    /// A verdict client sees no agent publishing after a few seconds: its IPC prefix or config differs.
    pub const WATCH_NO_PUBLISHER: &str = "no agent publishes this camera's verdicts here: check that the agent \
        runs as this user with the same ipc_prefix (--ipc-prefix) and iceoryx2 config (FAILRAG_IPC_CONFIG)";
    /// A stage is wedged (or the intake stopped turning): the agent stops feeding systemd's watchdog.
    pub const WATCHDOG_STARVED: &str = "watchdog starved";
    /// Captured windows cannot be written (disk full or failing): they are dropped, verdicts are not.
    pub const CAPTURE_FAILING: &str = "capture store failing, windows dropped";
    /// The capture store writes again (field: failed, the captures lost meanwhile).
    pub const CAPTURE_RECOVERED: &str = "capture store writing again";
    /// `failrag-agent serve` listens (field: address).
    pub const SERVING: &str = "review page serving";
}

#[cfg(test)]
mod tests {
    #[test]
    fn durations_must_be_finite_non_negative_and_bounded() {
        for bad in ["inf", "-1", "NaN", "1e300", "abc", "-0.5"] {
            assert!(super::parse_seconds(bad).is_err(), "{bad}");
        }
        assert_eq!(super::parse_seconds("2.5"), Ok(2.5));
        assert_eq!(super::parse_seconds("0"), Ok(0.0));
        assert!(matches!(super::parse_seconds("abc"), Err(super::SecondsError::NotANumber(_))));
        let error = super::check_seconds(f64::INFINITY).expect_err("infinite");
        assert!(matches!(error, super::SecondsError::OutOfRange(_)));
        assert!(error.to_string().contains("not a duration"), "{error}");
    }

    /// A PNG whose header claims 100 000 × 100 000 pixels: refused from the header, nothing allocated; a sound one
    /// decodes.
    #[test]
    fn image_headers_beyond_the_limits_are_refused_before_decoding() {
        let dir = std::env::temp_dir().join(format!("failrag-process-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let ok = dir.join("ok.png");
        image::RgbImage::from_pixel(4, 3, image::Rgb([1, 2, 3])).save(&ok).expect("save");
        assert_eq!(super::read_image(&ok).expect("decodes").dimensions(), (4, 3));
        let mut bomb = std::fs::read(&ok).expect("read");
        // IHDR: width and height at bytes 16..24, then its CRC at 29..33.
        bomb[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        bomb[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let crc = crc32(&bomb[12..29]);
        bomb[29..33].copy_from_slice(&crc.to_be_bytes());
        let bomb_path = dir.join("bomb.png");
        std::fs::write(&bomb_path, &bomb).expect("write");
        let err = super::read_image(&bomb_path).expect_err("a decompression bomb");
        assert!(matches!(err, super::ImageReadError::TooLarge { .. }), "{err}");
        assert!(err.to_string().contains("8192"), "{err}");
        std::fs::write(&bomb_path, b"not an image").expect("write");
        assert!(matches!(super::read_image(&bomb_path), Err(super::ImageReadError::Decode { .. })));
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut crc = 0xFFFF_FFFFu32;
        for &b in data {
            crc ^= u32::from(b);
            for _ in 0..8 {
                crc = if crc & 1 == 1 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
            }
        }
        !crc
    }
}
