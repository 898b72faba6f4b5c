//! A camera's source, as its `[camera.source]` section in the agent's config says it: the one config file both
//! processes read. `failrag-camera-bridge --config agent.toml --camera NAME` publishes from it, and
//! `failrag-agent config check` checks it with the rest of the camera, through this one definition.

use serde::Deserialize;
use std::path::PathBuf;

/// `[camera.source]`: where the bridge reads the camera's frames and how. Every key but `url` is optional and
/// defaults as the bridge's flag of the same name does.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSource {
    /// The bridge's `--source`: `rtsp://…`, `http(s)://…`, `v4l2:/dev/videoN`, `file:PATH`, `dir:PATH`,
    /// `synthetic:SEED`.
    pub url: String,
    /// Frames per second the bridge publishes (`--fps`); at least the camera's `rate_hz`.
    #[serde(default = "default_fps")]
    pub fps: f64,
    /// Replay a `dir:` or `file:` source endlessly (`--loop`).
    #[serde(default, rename = "loop")]
    pub looping: bool,
    /// `--resize-width`: scale ffmpeg sources to this width.
    #[serde(default)]
    pub resize_width: Option<u32>,
    /// `--rtsp-transport`: `tcp` or `udp`.
    #[serde(default)]
    pub rtsp_transport: Option<String>,
    /// `--stall-timeout`, seconds.
    #[serde(default = "default_stall_timeout")]
    pub stall_timeout: f64,
    /// `--retry-max`, seconds.
    #[serde(default = "default_retry_max")]
    pub retry_max: f64,
    /// `--source-password-file`: the network camera's password on the file's first line.
    #[serde(default)]
    pub password_file: Option<PathBuf>,
    /// `--metrics`: the bridge's Prometheus endpoint, loopback only.
    #[serde(default)]
    pub metrics: Option<std::net::SocketAddr>,
}

/// The bridge's `--fps` default.
pub const DEFAULT_FPS: f64 = 5.0;
/// The bridge's `--stall-timeout` default, seconds.
pub const DEFAULT_STALL_TIMEOUT: f64 = 5.0;
/// The bridge's `--retry-max` default, seconds.
pub const DEFAULT_RETRY_MAX: f64 = 10.0;
/// Highest publishing rate a source may ask for (the sampler takes at most 2.5 Hz; a live camera seldom sends more).
pub const MAX_FPS: f64 = 120.0;

fn default_fps() -> f64 {
    DEFAULT_FPS
}
fn default_stall_timeout() -> f64 {
    DEFAULT_STALL_TIMEOUT
}
fn default_retry_max() -> f64 {
    DEFAULT_RETRY_MAX
}

/// The source kinds the bridge opens, by the start of `url`.
pub const SOURCE_KINDS: [&str; 7] = ["rtsp://", "http://", "https://", "v4l2:", "file:", "dir:", "synthetic:"];

impl CameraSource {
    /// What is wrong with the section on its own (the bridge and `config check` both refuse it), one sentence per
    /// problem, each naming its key. Whether the source answers is not checked here: a live camera may be down.
    pub fn problems(&self) -> Vec<String> {
        let mut problems = Vec::new();
        if !SOURCE_KINDS.iter().any(|kind| self.url.starts_with(kind)) {
            problems.push(format!("url = {:?}: start it with one of {}", self.url, SOURCE_KINDS.join(", ")));
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= MAX_FPS) {
            problems.push(format!("fps = {}: use a rate above 0 and at most {MAX_FPS}", self.fps));
        }
        for (key, value) in [("stall_timeout", self.stall_timeout), ("retry_max", self.retry_max)] {
            if !(value.is_finite() && value > 0.0 && value <= 3600.0) {
                problems.push(format!("{key} = {value}: use seconds above 0 and at most 3600"));
            }
        }
        if let Some(t) = &self.rtsp_transport {
            if t != "tcp" && t != "udp" {
                problems.push(format!("rtsp_transport = {t:?}: use \"tcp\" or \"udp\""));
            }
        }
        if self.resize_width == Some(0) {
            problems.push("resize_width = 0: give a width in pixels, or leave the key out".into());
        }
        if let Some(m) = self.metrics {
            if !m.ip().is_loopback() {
                problems.push(format!("metrics = \"{m}\": the endpoint is loopback only (127.0.0.1 or ::1)"));
            }
        }
        problems
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn source(url: &str) -> CameraSource {
        CameraSource {
            url: url.into(),
            fps: DEFAULT_FPS,
            looping: false,
            resize_width: None,
            rtsp_transport: None,
            stall_timeout: DEFAULT_STALL_TIMEOUT,
            retry_max: DEFAULT_RETRY_MAX,
            password_file: None,
            metrics: None,
        }
    }

    #[test]
    fn every_source_kind_is_accepted_and_others_are_named() {
        for kind in SOURCE_KINDS {
            assert!(source(&format!("{kind}x")).problems().is_empty(), "{kind}");
        }
        let problems = source("ftp://camera").problems();
        assert_eq!(problems.len(), 1);
        assert!(problems[0].contains("url") && problems[0].contains("rtsp://"), "{problems:?}");
    }

    #[test]
    fn each_bad_key_is_one_problem_naming_it() {
        let mut s = source("rtsp://cam/stream");
        s.fps = 0.0;
        s.stall_timeout = f64::INFINITY;
        s.rtsp_transport = Some("quic".into());
        s.metrics = Some("0.0.0.0:9465".parse().expect("address"));
        let problems = s.problems();
        for key in ["fps", "stall_timeout", "rtsp_transport", "metrics"] {
            assert!(problems.iter().any(|p| p.starts_with(key)), "{key} in {problems:?}");
        }
        assert_eq!(problems.len(), 4);
    }
}
