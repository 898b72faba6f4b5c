//! Video sources through ffmpeg: recorded files (`file:PATH`), network streams (`rtsp://…`, `http(s)://…`) and
//! V4L2 devices (`v4l2:/dev/videoN`).
//!
//! ffmpeg runs as a child process that decodes, scales and writes raw RGB24 frames to a pipe; the bridge never links
//! a codec. The stream's size comes from `ffprobe` before ffmpeg starts, and the output size is fixed then (the
//! native size, or `--resize-width` keeping the aspect): ffmpeg scales every later connection to it, so the frame
//! service's slice size never changes, even if a camera comes back at another resolution (then it is letterboxed).
//!
//! A live source that stops (the child exits, or no frame arrives for `stall_timeout`) is killed, reaped and
//! restarted with a backoff doubling from 0.5 s to 10 s; a frame that arrives resets the backoff. V4L2 goes through
//! ffmpeg's own `v4l2` input rather than a V4L2 crate: ffmpeg already negotiates the pixel format (YUYV, MJPEG, …)
//! and converts it, which a crate would leave to us.

use crate::source::{Frame, FrameSource, Next, SourceError};
use crate::url::{redact_url, HiddenUrl, UrlFileError};
use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What ffmpeg reads.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A recorded video, read at its native rate (`-re`), as a camera would deliver it.
    File { path: String, looping: bool },
    /// `rtsp://`, `http://`, `https://`.
    Network { url: String },
    /// A V4L2 capture device.
    V4l2 { device: String },
}

impl Input {
    /// Parses `file:PATH`, `rtsp://…`, `http(s)://…` or `v4l2:/dev/videoN`; `None` for other specs.
    pub fn parse(spec: &str, looping: bool) -> Option<Self> {
        if let Some(path) = spec.strip_prefix("file:") {
            return Some(Self::File { path: path.to_string(), looping });
        }
        if let Some(device) = spec.strip_prefix("v4l2:") {
            return Some(Self::V4l2 { device: device.to_string() });
        }
        if ["rtsp://", "rtsps://", "http://", "https://"].iter().any(|p| spec.starts_with(p)) {
            return Some(Self::Network { url: spec.to_string() });
        }
        None
    }

    /// The target as logs and errors show it: a URL's password replaced by `***` (`rtsp://user:***@cam/…`).
    pub fn target_for_logs(&self) -> String {
        redact_url(self.target())
    }

    fn target(&self) -> &str {
        match self {
            Self::File { path, .. } => path,
            Self::Network { url } => url,
            Self::V4l2 { device } => device,
        }
    }

    /// Options that go before `-i`.
    fn input_args(&self, opts: &FfmpegOptions) -> Vec<String> {
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        match self {
            Self::File { looping, .. } => {
                let mut a = s(&["-re"]);
                if *looping {
                    a.extend(s(&["-stream_loop", "-1"]));
                }
                a
            }
            Self::Network { url } if url.starts_with("rtsp") => {
                // 5 s socket timeout (µs).
                let mut a = s(&["-timeout", "5000000"]);
                if let Some(t) = &opts.rtsp_transport {
                    a.extend(["-rtsp_transport".to_string(), t.clone()]);
                }
                a
            }
            Self::Network { .. } => s(&["-rw_timeout", "5000000"]),
            Self::V4l2 { .. } => s(&["-f", "v4l2"]),
        }
    }

    /// Whether the end of the stream means a reconnect (a camera, a looping file) rather than the end.
    fn restarts_at_end(&self) -> bool {
        !matches!(self, Self::File { looping: false, .. })
    }
}

/// Settings of an ffmpeg source.
#[derive(Debug, Clone)]
pub struct FfmpegOptions {
    /// Output width; the height follows the aspect (rounded to even). `None`: the native size.
    pub resize_width: Option<u32>,
    /// A live source that delivers no frame for this long is restarted.
    pub stall_timeout: Duration,
    /// How long ffprobe may take to read the stream's size.
    pub probe_timeout: Duration,
    /// RTSP transport: `tcp` (interleaved; crosses NAT and firewalls) or `udp`; `None`: ffmpeg's default (UDP,
    /// falling back to TCP when no packet arrives).
    pub rtsp_transport: Option<String>,
    /// Longest wait between two attempts to reach a live source (the backoff doubles from 0.5 s up to it).
    pub retry_max: Duration,
    /// The network camera's password, kept off every command line (see [`HiddenUrl`]).
    pub password: Option<String>,
}

impl Default for FfmpegOptions {
    fn default() -> Self {
        Self {
            resize_width: None,
            stall_timeout: Duration::from_secs(5),
            probe_timeout: Duration::from_secs(15),
            rtsp_transport: None,
            retry_max: BACKOFF_MAX,
            password: None,
        }
    }
}

/// Why `ffprobe` gave no size.
#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    #[error("cannot run ffprobe (install ffmpeg): {0}")]
    Spawn(std::io::Error),
    #[error("ffprobe did not read {target} within {seconds:.0} s")]
    Timeout { target: String, seconds: f64 },
    #[error("ffprobe: {0}")]
    Wait(std::io::Error),
    #[error("ffprobe found no video stream in {target}: {detail}")]
    NoVideo { target: String, detail: String },
}

impl From<ProbeError> for SourceError {
    fn from(e: ProbeError) -> Self {
        Self::Backend(Box::new(e))
    }
}

impl From<UrlFileError> for SourceError {
    fn from(e: UrlFileError) -> Self {
        Self::Backend(Box::new(e))
    }
}

/// The stream's size as `ffprobe` reports it for the first video stream.
pub fn probe_size(input: &Input, opts: &FfmpegOptions, hidden: Option<&HiddenUrl>) -> Result<(u32, u32), ProbeError> {
    let timeout = opts.probe_timeout;
    let mut cmd = Command::new("ffprobe");
    cmd.args(["-v", "error", "-select_streams", "v:0", "-show_entries", "stream=width,height", "-of", "csv=p=0:s=x"]);
    if let Some(h) = hidden {
        cmd.args(HiddenUrl::DEMUXER_ARGS).arg(&h.path);
    } else {
        if let Input::V4l2 { .. } = input {
            cmd.args(["-f", "v4l2"]);
        }
        if let (Input::Network { url }, Some(t)) = (input, &opts.rtsp_transport) {
            if url.starts_with("rtsp") {
                cmd.args(["-rtsp_transport", t]);
            }
        }
        cmd.arg(input.target());
    }
    cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    let mut child = cmd.spawn().map_err(ProbeError::Spawn)?;
    let until = Instant::now() + timeout;
    loop {
        match child.try_wait() {
            Ok(Some(_)) => break,
            Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(20)),
            Ok(None) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(ProbeError::Timeout { target: input.target_for_logs(), seconds: timeout.as_secs_f64() });
            }
            Err(e) => return Err(ProbeError::Wait(e)),
        }
    }
    let mut out = String::new();
    let mut err = String::new();
    if let Some(mut s) = child.stdout.take() {
        let _ = s.read_to_string(&mut out);
    }
    if let Some(mut s) = child.stderr.take() {
        let _ = s.read_to_string(&mut err);
    }
    let line = out.lines().find(|l| !l.trim().is_empty()).unwrap_or("").trim().trim_end_matches('x');
    let parsed = line.split_once('x').and_then(|(w, h)| Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?)));
    match parsed {
        Some((w, h)) if w > 0 && h > 0 => Ok((w, h)),
        _ => Err(ProbeError::NoVideo {
            target: input.target_for_logs(),
            detail: redact_url(err.trim().lines().last().unwrap_or("no output")),
        }),
    }
}

/// The output size for a native size and an optional width: the aspect kept, both sides even (as RGB scaling and
/// most encoders want), at least 2.
pub fn output_size(native: (u32, u32), resize_width: Option<u32>) -> (u32, u32) {
    let Some(w) = resize_width else { return native };
    let w = (w.max(2) / 2) * 2;
    let h = ((native.1 as f64 * w as f64 / native.0.max(1) as f64 / 2.0).round() as u32 * 2).max(2);
    (w, h)
}

struct Running {
    child: Child,
    frames: crossbeam_channel::Receiver<Vec<u8>>,
    /// Whether a frame came yet: before the first, ffmpeg is still connecting, analysing the stream (up to 5 s)
    /// and waiting for a key frame, so the first frame gets `probe_timeout` instead of `stall_timeout`.
    delivered: bool,
}

/// A source fed by an ffmpeg child process.
pub struct FfmpegSource {
    input: Input,
    opts: FfmpegOptions,
    size: (u32, u32),
    running: Option<Running>,
    stop: Arc<AtomicBool>,
    backoff: Duration,
    reconnects: u64,
    /// Frames the reader thread dropped because the publish loop had not taken the previous ones.
    dropped_backlog: Arc<AtomicU64>,
    /// The URL with its password, when there is one (ffmpeg reads it from this file).
    hidden: Option<HiddenUrl>,
}

const BACKOFF_MIN: Duration = Duration::from_millis(500);
const BACKOFF_MAX: Duration = Duration::from_secs(10);

impl FfmpegSource {
    /// Probes the input and starts ffmpeg. `stop` ends a reconnect wait early.
    ///
    /// A live source (network, V4L2) that cannot be probed yet is waited for inside the process, with the backoff,
    /// for as long as it takes: after a power cut the PC boots before the camera, and a camera may be gone for an
    /// hour. Exiting instead would run into systemd's start limit (20 starts in 10 minutes) and leave the camera
    /// unwatched for good. Meanwhile systemd hears READY with a STATUS naming the wait, and the watchdog is fed.
    /// A recorded file that cannot be probed is an error at once.
    pub fn open(input: Input, opts: FfmpegOptions, stop: Arc<AtomicBool>) -> Result<Self, SourceError> {
        let hidden = match &input {
            Input::Network { url } => {
                HiddenUrl::for_network(url, opts.password.as_deref(), opts.rtsp_transport.as_deref())?
            }
            _ => None,
        };
        let native = match probe_size(&input, &opts, hidden.as_ref()) {
            Ok(size) => size,
            Err(e) if !input.restarts_at_end() || matches!(input, Input::File { .. }) => return Err(e.into()),
            Err(first) => match wait_for_source(&input, &opts, hidden.as_ref(), &stop, first)? {
                Some(size) => size,
                None => return Err(SourceError::Ffmpeg("stopped while waiting for the source".into())),
            },
        };
        let size = output_size(native, opts.resize_width);
        tracing::info!(input = %input.target_for_logs(), native_width = native.0, native_height = native.1, width = size.0,
            height = size.1, "{}", failrag_process::log_events::SOURCE_PROBED);
        let mut src = Self {
            input,
            opts,
            size,
            running: None,
            stop,
            backoff: BACKOFF_MIN,
            reconnects: 0,
            dropped_backlog: Arc::new(AtomicU64::new(0)),
            hidden,
        };
        src.start().map_err(SourceError::Ffmpeg)?;
        Ok(src)
    }

    /// The fixed output size.
    pub fn size(&self) -> (u32, u32) {
        self.size
    }

    fn start(&mut self) -> Result<(), String> {
        let (w, h) = self.size;
        // Scale into the fixed size, keeping the aspect; pad (letterbox) if a reconnected stream has another one.
        let vf =
            format!("scale={w}:{h}:force_original_aspect_ratio=decrease,pad={w}:{h}:(ow-iw)/2:(oh-ih)/2,format=rgb24");
        let mut cmd = Command::new("ffmpeg");
        cmd.args(["-hide_banner", "-nostdin", "-loglevel", "error"]);
        match &self.hidden {
            Some(h) => cmd.args(HiddenUrl::DEMUXER_ARGS).arg("-i").arg(&h.path),
            None => cmd.args(self.input.input_args(&self.opts)).arg("-i").arg(self.input.target()),
        };
        cmd.args(["-an", "-sn", "-dn", "-vf", &vf, "-pix_fmt", "rgb24", "-f", "rawvideo", "pipe:1"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = cmd.spawn().map_err(|e| format!("cannot run ffmpeg (install ffmpeg): {e}"))?;
        let stdout = child.stdout.take().ok_or("ffmpeg has no stdout")?;
        if let Some(stderr) = child.stderr.take() {
            let target = self.input.target_for_logs();
            let _ = std::thread::Builder::new().name("ffmpeg-stderr".into()).spawn(move || {
                // A broken stream can make ffmpeg print an error per frame; journald gets the first lines of each
                // child and then one count a minute, not a flood.
                const FIRST: u64 = 10;
                let (mut lines, mut hidden, mut since) = (0u64, 0u64, Instant::now());
                for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                    lines += 1;
                    if lines <= FIRST {
                        tracing::warn!(input = %target, "ffmpeg: {}", redact_url(&line));
                        continue;
                    }
                    hidden += 1;
                    if since.elapsed() >= Duration::from_secs(60) {
                        tracing::warn!(input = %target, hidden, "ffmpeg keeps reporting errors; last: {}", redact_url(&line));
                        (hidden, since) = (0, Instant::now());
                    }
                }
                if hidden > 0 {
                    tracing::warn!(input = %target, hidden, "ffmpeg error lines not shown");
                }
            });
        }
        let (tx, rx) = crossbeam_channel::bounded::<Vec<u8>>(2);
        // The reader keeps the newest frames: when the publish loop lags, the oldest queued frame is dropped.
        let evict = rx.clone();
        let frame_len = w as usize * h as usize * 3;
        let dropped = Arc::clone(&self.dropped_backlog);
        std::thread::Builder::new()
            .name("ffmpeg-frames".into())
            .spawn(move || {
                let mut pipe = stdout;
                loop {
                    let mut buf = vec![0u8; frame_len];
                    if pipe.read_exact(&mut buf).is_err() {
                        return; // EOF or a dead child: dropping `tx` tells the source.
                    }
                    let mut item = buf;
                    loop {
                        match tx.try_send(item) {
                            Ok(()) => break,
                            Err(crossbeam_channel::TrySendError::Full(back)) => {
                                item = back;
                                if evict.try_recv().is_ok() {
                                    dropped.fetch_add(1, Ordering::Relaxed);
                                }
                            }
                            Err(crossbeam_channel::TrySendError::Disconnected(_)) => return,
                        }
                    }
                }
            })
            .map_err(|e| format!("cannot start the frame reader: {e}"))?;
        tracing::info!(input = %self.input.target_for_logs(), pid = child.id(), "ffmpeg started");
        self.running = Some(Running { child, frames: rx, delivered: false });
        Ok(())
    }

    /// Kills and reaps the child (a child that already exited is only reaped).
    fn reap(&mut self, why: &str) {
        if let Some(mut r) = self.running.take() {
            let _ = r.child.kill();
            match r.child.wait() {
                Ok(status) if status.success() => {
                    tracing::info!(input = %self.input.target_for_logs(), "ffmpeg finished: {why}")
                }
                Ok(status) => tracing::warn!(input = %self.input.target_for_logs(), %status, "ffmpeg stopped: {why}"),
                Err(e) => {
                    tracing::warn!(input = %self.input.target_for_logs(), error = %e, "ffmpeg could not be reaped: {why}")
                }
            }
        }
    }

    /// Waits out the backoff (returning false if asked to stop), then restarts ffmpeg.
    fn reconnect(&mut self) -> bool {
        let until = Instant::now() + self.backoff;
        tracing::info!(input = %self.input.target_for_logs(), retry_in_s = self.backoff.as_secs_f32(), "{}", failrag_process::log_events::RECONNECTING);
        while Instant::now() < until {
            if self.stop.load(Ordering::Relaxed) {
                return false;
            }
            failrag_process::sd_notify::watchdog_ping();
            std::thread::sleep(Duration::from_millis(50));
        }
        self.backoff = (self.backoff * 2).min(self.opts.retry_max.max(BACKOFF_MIN));
        self.reconnects += 1;
        if let Err(e) = self.start() {
            tracing::warn!(input = %self.input.target_for_logs(), "restarting ffmpeg failed: {e}");
        }
        true
    }
}

/// Probes a live source until it answers (its size), with the backoff between attempts; `None` if asked to stop.
fn wait_for_source(
    input: &Input,
    opts: &FfmpegOptions,
    hidden: Option<&HiddenUrl>,
    stop: &AtomicBool,
    first_error: ProbeError,
) -> Result<Option<(u32, u32)>, SourceError> {
    if matches!(first_error, ProbeError::Spawn(_)) {
        return Err(first_error.into()); // no ffprobe: waiting will not help
    }
    let target = input.target_for_logs();
    let started = Instant::now();
    let mut backoff = BACKOFF_MIN;
    let mut error = first_error;
    for attempt in 2u64.. {
        let waited = started.elapsed().as_secs();
        failrag_process::sd_notify::ready(&format!(
            "waiting for the source {target} for {waited} s (attempt {attempt}): {error}"
        ));
        // Every attempt at first, then once a minute: a camera gone for an hour is 60 lines, not 360.
        if attempt <= 5 || waited % 60 < backoff.as_secs().max(1) {
            tracing::warn!(input = %target, attempt, waited_s = waited, retry_in_s = backoff.as_secs_f32(),
                "{}: the source cannot be read yet: {error}", failrag_process::log_events::WAITING_FOR_SOURCE);
        }
        let until = Instant::now() + backoff;
        while Instant::now() < until {
            if stop.load(Ordering::Relaxed) {
                return Ok(None);
            }
            failrag_process::sd_notify::watchdog_ping();
            std::thread::sleep(Duration::from_millis(50));
        }
        backoff = (backoff * 2).min(opts.retry_max.max(BACKOFF_MIN));
        match probe_size(input, opts, hidden) {
            Ok(size) => {
                tracing::info!(input = %target, attempt, waited_s = started.elapsed().as_secs(), "the source answers");
                return Ok(Some(size));
            }
            Err(e) => error = e,
        }
    }
    Ok(None)
}

impl FrameSource for FfmpegSource {
    fn next(&mut self) -> Result<Next, SourceError> {
        loop {
            if self.stop.load(Ordering::Relaxed) {
                self.reap("stop requested");
                return Ok(Next::End);
            }
            let Some(running) = self.running.as_mut() else {
                if !self.input.restarts_at_end() || !self.reconnect() {
                    return Ok(Next::End);
                }
                continue;
            };
            // Short waits, so that a stop request and the watchdog are served while a camera is quiet.
            let waited = Instant::now();
            let limit = if running.delivered {
                self.opts.stall_timeout
            } else {
                self.opts.probe_timeout.max(self.opts.stall_timeout)
            };
            let mut got = None;
            let mut closed = false;
            while waited.elapsed() < limit {
                match running.frames.recv_timeout(Duration::from_millis(200)) {
                    Ok(buf) => {
                        got = Some(buf);
                        break;
                    }
                    Err(crossbeam_channel::RecvTimeoutError::Timeout) => {
                        failrag_process::sd_notify::watchdog_ping();
                        if self.stop.load(Ordering::Relaxed) {
                            break;
                        }
                    }
                    Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
                        closed = true;
                        break;
                    }
                }
            }
            if let Some(buf) = got {
                running.delivered = true;
                self.backoff = BACKOFF_MIN;
                match Frame::from_raw(self.size.0, self.size.1, buf) {
                    Some(f) => return Ok(Next::Frame(f)),
                    None => continue, // cannot happen: the reader reads exactly w·h·3 bytes
                }
            }
            if self.stop.load(Ordering::Relaxed) {
                continue;
            }
            if closed {
                self.reap("the stream ended");
                if !self.input.restarts_at_end() {
                    return Ok(Next::End);
                }
            } else {
                self.reap(&format!("no frame for {:.1} s", limit.as_secs_f32()));
            }
        }
    }

    fn describe(&self) -> String {
        let kind = match &self.input {
            Input::File { looping: true, .. } => "file, looping",
            Input::File { .. } => "file",
            Input::Network { .. } => "network stream",
            Input::V4l2 { .. } => "V4L2 device",
        };
        format!("{} ({kind}, {}x{} through ffmpeg)", self.input.target_for_logs(), self.size.0, self.size.1)
    }

    fn is_live(&self) -> bool {
        true
    }

    fn reconnects(&self) -> u64 {
        self.reconnects
    }

    fn dropped(&self) -> u64 {
        self.dropped_backlog.load(Ordering::Relaxed)
    }
}

impl Drop for FfmpegSource {
    fn drop(&mut self) {
        if let Some(mut r) = self.running.take() {
            let _ = r.child.kill();
            let _ = r.child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_and_sizes() {
        assert_eq!(Input::parse("file:/x.mp4", true), Some(Input::File { path: "/x.mp4".into(), looping: true }));
        assert_eq!(Input::parse("rtsp://cam/stream", false), Some(Input::Network { url: "rtsp://cam/stream".into() }));
        assert_eq!(Input::parse("v4l2:/dev/video0", false), Some(Input::V4l2 { device: "/dev/video0".into() }));
        assert_eq!(Input::parse("dir:/x", false), None);
        let tcp = FfmpegOptions { rtsp_transport: Some("tcp".into()), ..Default::default() };
        assert!(Input::parse("rtsp://c", false).expect("rtsp").input_args(&tcp).contains(&"tcp".to_string()));
        assert!(!Input::parse("rtsp://c", false)
            .expect("rtsp")
            .input_args(&Default::default())
            .contains(&"tcp".to_string()));
        let v4l2 = Input::parse("v4l2:/dev/video0", false).expect("v4l2");
        assert_eq!(v4l2.input_args(&Default::default()), vec!["-f".to_string(), "v4l2".to_string()]);
        assert!(v4l2.restarts_at_end(), "a camera that stops is reconnected");
        let file = Input::parse("file:/x.mp4", false).expect("file");
        assert_eq!(file.input_args(&Default::default()), vec!["-re".to_string()], "a recording plays at its own rate");
        assert!(!file.restarts_at_end());
        assert!(Input::parse("file:/x.mp4", true)
            .expect("loop")
            .input_args(&Default::default())
            .contains(&"-stream_loop".to_string()));
        assert_eq!(output_size((1920, 1080), None), (1920, 1080));
        assert_eq!(output_size((1920, 1080), Some(640)), (640, 360));
        assert_eq!(output_size((640, 480), Some(321)), (320, 240));
    }
}
