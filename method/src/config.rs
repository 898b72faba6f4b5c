//! The agent's one TOML config file (`failrag-agent run --config FILE`). See `deploy/agent.example.toml`.

use crate::retrieve::{RetrievalMode, VoteWeighting};
use anyhow::{bail, Context, Result};
use failrag_index::Metric;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// ONNX CLIP image encoder. Relative paths are relative to the config file.
    pub model: PathBuf,
    /// `.fidx` index built with the same model.
    pub index: PathBuf,
    /// Where `failrag-agent model fetch --config` downloads `model` from (http or https).
    #[serde(default)]
    pub model_url: Option<String>,
    /// SHA-256 of the model file; `model fetch` refuses a download that does not match.
    #[serde(default)]
    pub model_sha256: Option<String>,
    /// NNEF cache of the decluttered model folder; default `<model's folder>/nnef-cache`.
    #[serde(default)]
    pub model_cache_dir: Option<PathBuf>,
    /// Load the model through the NNEF cache (see `failrag_clip::ClipEncoder::load_cached`): lower peak memory, a copy
    /// of the weights on disk. Off by default.
    #[serde(default)]
    pub model_cache: bool,
    /// Threads for the CLIP forward pass.
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// Run the encoder's constant-weight matmuls (f32 and int8), attention cores and layer norms on tract's kernels
    /// instead of the agent's own. Off by default; a way back if the agent's kernels are ever in doubt.
    #[serde(default)]
    pub tract_matmul: bool,
    /// What start-up does when the cameras would need more of the encoder's time than its budget (80 %, timed on
    /// this PC): `refuse` (the default: exit 78 with each camera's share) or `warn` (log it and serve; windows
    /// will come late or be dropped). `warn` is for measuring overload (`bench/capacity.py`) or a deliberate
    /// overcommit.
    #[serde(default)]
    pub encoder_budget: EncoderBudgetPolicy,
    /// Most frames one forward pass embeds (1, 2, 4 or 8) for the cameras retrieved frame by frame: frames that
    /// queue up (several cameras, high rates) go through the encoder together. Unset: 4 where the matmuls run on
    /// tract's kernels (`tract_matmul`, or a CPU without the agent's: aarch64, x86-64 without AVX2), whose time per
    /// frame a batch cuts by a fifth to a third (at a copy of the weights per batch plan), else 1 (the agent's own
    /// kernels gain too little from a batch to raise capacity: BENCHMARKS.md "Frames embedded in batches").
    #[serde(default)]
    pub embed_batch: Option<usize>,
    /// iceoryx2 prefix isolating this deployment's shared memory (same value for the bridge).
    #[serde(default)]
    pub ipc_prefix: Option<String>,
    /// Seconds between counter log lines.
    #[serde(default = "default_stats_every")]
    pub stats_every_s: f64,
    #[serde(rename = "camera")]
    pub cameras: Vec<CameraConfig>,
    /// The VLM host; without this section every verdict is retrieval-only.
    #[serde(default)]
    pub vlm: Option<VlmConfig>,
    /// Per operation: the VLM prompt and, optionally, the answer template (else the index's).
    #[serde(default, rename = "operation")]
    pub operations: BTreeMap<String, OperationConfig>,
    /// The capture store of recent windows (for `failrag-agent serve` and `index add --window`); none without it.
    #[serde(default)]
    pub capture: Option<CaptureConfig>,
    /// The labelled dataset folder the index was built from: examples taught with `index add --config` and the
    /// review page are written into it too, so a later full `index build` contains them.
    #[serde(default)]
    pub dataset: Option<PathBuf>,
    /// Prometheus metrics on a loopback HTTP port; off without this section.
    #[serde(default)]
    pub metrics: Option<MetricsConfig>,
}

/// `encoder_budget`: whether start-up refuses cameras the encoder cannot keep up with, or only warns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderBudgetPolicy {
    #[default]
    Refuse,
    Warn,
}

/// `[metrics]`: where Prometheus scrapes the agent (`GET /metrics`, text format 0.0.4).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsConfig {
    /// A loopback address and port, e.g. `127.0.0.1:9464`.
    pub listen: std::net::SocketAddr,
}

/// The protocol a VLM host speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum VlmApi {
    /// Ollama's native API (`/api/chat`).
    #[default]
    Ollama,
    /// The OpenAI chat-completions protocol (`/v1/chat/completions`): vLLM, llama.cpp's server, SGLang, LM Studio,
    /// hosted gateways.
    Openai,
}

impl VlmApi {
    pub fn name(self) -> &'static str {
        match self {
            Self::Ollama => "ollama",
            Self::Openai => "openai",
        }
    }
}

/// `[vlm]`: the remote VLM host (Ollama, or an OpenAI-compatible server) and how the agent talks to it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlmConfig {
    /// The host's protocol: `ollama` (the default) or `openai`.
    #[serde(default)]
    pub api: VlmApi,
    /// `http(s)://host[:port][/path]`; `host[:port]` means http and port 11434 (Ollama) or 8000 (openai, vLLM's).
    /// For `openai`, the URL without `/v1`.
    pub url: String,
    /// A vision model on the host: pulled on Ollama (`qwen2.5vl:7b`), or as the OpenAI server lists it in
    /// `/v1/models` (vLLM: `Qwen/Qwen2.5-VL-7B-Instruct`, or its `--served-model-name`).
    pub model: String,
    /// File holding the bearer token for a reverse proxy in front of Ollama. Without it, a systemd credential named
    /// `ollama-token` (`LoadCredential=`) is used if the unit passes one.
    #[serde(default)]
    pub token_file: Option<PathBuf>,
    /// PEM certificates to trust for an `https://` url (a proxy with a plant-internal CA); default: the public roots.
    #[serde(default)]
    pub ca_file: Option<PathBuf>,
    /// Send the retrieved references as context (VLM-RAG, the paper's method) or not (plain VLM).
    #[serde(default = "yes")]
    pub with_context: bool,
    /// Seconds from a window's retrieval-only verdict to its final revision.
    #[serde(default = "default_deadline")]
    pub deadline_s: f64,
    #[serde(default = "default_connect")]
    pub connect_timeout_s: f64,
    /// Until Ollama's first chunk: it sends nothing while it queues, loads the model and reads the images.
    #[serde(default = "default_first_byte")]
    pub first_byte_timeout_s: f64,
    #[serde(default = "default_between_chunks")]
    pub chunk_timeout_s: f64,
    /// Ollama `keep_alive`: how long the host keeps the model loaded after a request (`"30m"`, `"-1m"` = forever).
    #[serde(default = "default_keep_alive")]
    pub keep_alive: String,
    /// Context window; 0 = sized from the images, text and answer of the largest camera's chat.
    #[serde(default)]
    pub num_ctx: u32,
    /// Cap on answer tokens.
    #[serde(default = "default_num_predict")]
    pub num_predict: u32,
    #[serde(default)]
    pub temperature: f32,
    /// Consecutive failed calls that open the circuit breaker.
    #[serde(default = "default_failures_to_open")]
    pub failures_to_open: u32,
    /// Probe backoff after the circuit opens: doubles from the first to the second.
    #[serde(default = "default_retry_initial")]
    pub retry_initial_s: f64,
    #[serde(default = "default_retry_max")]
    pub retry_max_s: f64,
    /// JPEG quality of the live window sent to the VLM.
    #[serde(default = "default_jpeg_quality")]
    pub jpeg_quality: u8,
}

/// `[operation.<name>]`: what the VLM is told about one operation.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperationConfig {
    /// What the cell does and what can go wrong, in a few sentences.
    #[serde(default)]
    pub prompt: String,
    /// The answer template as a TOML table (same shape as the dataset's `template.json`); must name the same failure
    /// objects as the index's template. Absent: the index's.
    #[serde(default)]
    pub template: Option<toml::Table>,
    /// How windows are compared with the references: `composite` (the paper's tiled image, the default), `frames`
    /// (each sampled frame embedded as it arrives and compared time-aligned; needs `index build --frame-vectors`) or
    /// `both` (the two distances mixed by `frames_weight`). `failrag-agent eval --mode` says which is best.
    #[serde(default = "default_retrieval")]
    pub retrieval: RetrievalMode,
    /// The frames' share of the distance in `both` mode, 0..=1.
    #[serde(default = "default_frames_weight")]
    pub frames_weight: f32,
    /// Open-set thresholds, one per rate, metric and mode (`[[operation.<name>.open_set]]`): a window farther than
    /// `max_distance` from every reference matches nothing in memory. `failrag-agent eval --leave-out-scenario`
    /// writes them as `open-set.toml`. Without one for a camera, the nearest scenario is always named.
    #[serde(default)]
    pub open_set: Vec<OpenSetThreshold>,
}

/// One calibrated open-set threshold.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct OpenSetThreshold {
    pub rate_hz: f32,
    pub metric: Metric,
    #[serde(default = "default_retrieval")]
    pub mode: RetrievalMode,
    /// In the metric's units, as the verdict's distances.
    pub max_distance: f32,
}

fn default_retrieval() -> RetrievalMode {
    RetrievalMode::Composite
}

fn default_frames_weight() -> f32 {
    0.5
}

impl AgentConfig {
    /// How the cameras of `operation` retrieve: its mode and the frames' weight (the defaults without a section).
    pub fn retrieval_of(&self, operation: &str) -> (RetrievalMode, f32) {
        self.operations.get(operation).map_or((RetrievalMode::Composite, 0.5), |o| (o.retrieval, o.frames_weight))
    }

    /// The open-set threshold of `camera`: its operation's entry for the camera's rate, metric and the operation's
    /// retrieval mode. `Ok(None)` when the operation has none at all; an error when it has some but none of them fits
    /// (a threshold calibrated for another metric or mode means nothing here).
    pub fn open_set_of(&self, camera: &CameraConfig) -> Result<Option<f32>> {
        let Some(op) = self.operations.get(&camera.operation) else { return Ok(None) };
        if op.open_set.is_empty() {
            return Ok(None);
        }
        let fits = op.open_set.iter().find(|t| {
            failrag_index::same_rate(t.rate_hz, camera.rate_hz) && t.metric == camera.metric && t.mode == op.retrieval
        });
        match fits {
            Some(t) => Ok(Some(t.max_distance)),
            None => {
                let have: Vec<String> = op
                    .open_set
                    .iter()
                    .map(|t| format!("{} Hz {} {}", t.rate_hz, t.metric.name(), t.mode.name()))
                    .collect();
                bail!(
                    "[operation.{}] open_set has thresholds for {} but none for camera {:?} ({} Hz, metric {}, mode {}): \
                     run `failrag-agent eval --leave-out-scenario --metric {} --mode {}` and take its open-set.toml",
                    camera.operation,
                    have.join(", "),
                    camera.name,
                    camera.rate_hz,
                    camera.metric.name(),
                    op.retrieval.name(),
                    camera.metric.name(),
                    op.retrieval.name()
                )
            }
        }
    }
}

impl OperationConfig {
    /// The template as JSON text, if given.
    pub fn template_json(&self) -> Option<String> {
        self.template.as_ref().map(|t| serde_json::to_string(t).unwrap_or_default())
    }
}

/// One camera and the operation it watches.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// The id the bridge publishes under.
    pub name: String,
    /// Operation name as in the index.
    pub operation: String,
    /// Frames are sampled at this rate (Hz) into windows; must be a rate the index holds for the operation.
    pub rate_hz: f32,
    /// References retrieved per window.
    #[serde(default = "default_top_k")]
    pub top_k: usize,
    #[serde(default = "default_metric")]
    pub metric: Metric,
    /// The retrieval vote says `unknown` for objects on which the two best scenarios disagree when their distance
    /// margin is below this (in the metric's units).
    #[serde(default = "default_unknown_margin")]
    pub unknown_margin: f32,
    /// How the top-k references' votes count: `majority` (one each, the paper's) or `dudani` (weighted by distance,
    /// 1 for the nearest to 0 for the k-th; with `top_k = 3` that is the nearest's answer, so use it with 5 or more).
    /// `failrag-agent eval --vote dudani` measures it on your data.
    #[serde(default)]
    pub vote: VoteWeighting,
    /// Ask the VLM about this camera's windows (when `[vlm]` is configured).
    #[serde(default = "yes")]
    pub vlm: bool,
    /// Sampled frames between the starts of two windows: a verdict every `stride` frames instead of every N (the
    /// index's frames per window). Default N: windows do not overlap. 1..=N; each window keeps its own frames.
    #[serde(default)]
    pub stride: Option<usize>,
    /// Which windows the capture store keeps (with a `[capture]` section): `all` (default), `not-normal`, `none`.
    #[serde(default)]
    pub capture: CapturePolicy,
    /// The region of interest in this camera's frames, `[x, y, width, height]` in fractions of the frame: every
    /// frame is cropped to it before it is tiled or embedded. Only where the index's references of the operation
    /// were cropped too (`index build --roi`); absent, the index's region is taken as it is. Set it when this camera
    /// frames the cell otherwise than the recordings the index was built from.
    #[serde(default)]
    pub roi: Option<failrag_index::Region>,
    /// `[camera.source]`: where this camera's bridge reads its frames (`failrag-camera-bridge --config FILE
    /// --camera NAME`), so one file names each camera once. Absent, the bridge takes its flags or its env file.
    #[serde(default)]
    pub source: Option<failrag_ipc::camera_source::CameraSource>,
}

fn yes() -> bool {
    true
}
fn default_unknown_margin() -> f32 {
    0.01
}
fn default_deadline() -> f64 {
    120.0
}
fn default_connect() -> f64 {
    5.0
}
fn default_first_byte() -> f64 {
    100.0
}
fn default_between_chunks() -> f64 {
    60.0
}
fn default_keep_alive() -> String {
    "30m".into()
}
fn default_num_predict() -> u32 {
    1024
}
fn default_failures_to_open() -> u32 {
    3
}
fn default_retry_initial() -> f64 {
    1.0
}
fn default_retry_max() -> f64 {
    60.0
}
fn default_jpeg_quality() -> u8 {
    90
}
fn default_threads() -> usize {
    2
}

fn default_stats_every() -> f64 {
    60.0
}
fn default_top_k() -> usize {
    3
}
fn default_metric() -> Metric {
    Metric::Cosine
}

impl AgentConfig {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
        let mut cfg: AgentConfig =
            toml::from_str(&text).with_context(|| format!("parsing config {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        cfg.model = base.join(&cfg.model);
        cfg.index = base.join(&cfg.index);
        if let Some(d) = cfg.model_cache_dir.as_mut() {
            *d = base.join(&*d);
        }
        if let Some(c) = cfg.capture.as_mut() {
            c.dir = base.join(&c.dir);
        }
        if let Some(d) = cfg.dataset.as_mut() {
            *d = base.join(&*d);
        }
        if let Some(v) = cfg.vlm.as_mut() {
            for p in [v.token_file.as_mut(), v.ca_file.as_mut()].into_iter().flatten() {
                *p = base.join(&*p);
            }
        }
        cfg.validate().with_context(|| format!("config {}", path.display()))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        if self.cameras.is_empty() {
            bail!("config has no [[camera]]");
        }
        if !(1..=64).contains(&self.threads) {
            bail!("threads must be 1..=64, got {}", self.threads);
        }
        if let Some(b) = self.embed_batch.filter(|b| ![1, 2, 4, 8].contains(b)) {
            bail!("embed_batch must be 1, 2, 4 or 8, got {b}");
        }
        for (i, c) in self.cameras.iter().enumerate() {
            failrag_ipc::names::validate_camera_id(&c.name).map_err(|e| anyhow::anyhow!("camera {i}: {e}"))?;
            if self.cameras[..i].iter().any(|o| o.name == c.name) {
                bail!("camera {:?} is listed twice", c.name);
            }
            if !(c.rate_hz.is_finite() && c.rate_hz > 0.0 && c.rate_hz <= 60.0) {
                bail!("camera {:?}: rate_hz must be in (0, 60], got {}", c.name, c.rate_hz);
            }
            if !(1..=50).contains(&c.top_k) {
                bail!("camera {:?}: top_k must be 1..=50, got {}", c.name, c.top_k);
            }
            if !(c.unknown_margin.is_finite() && c.unknown_margin >= 0.0) {
                bail!("camera {:?}: unknown_margin must be ≥ 0, got {}", c.name, c.unknown_margin);
            }
            if let Some(r) = &c.roi {
                r.check().map_err(|why| anyhow::anyhow!("camera {:?}: roi = [{r}]: {why}", c.name))?;
            }
            if let Some(source) = &c.source {
                let mut problems = source.problems();
                if source.fps < f64::from(c.rate_hz) {
                    problems.push(format!(
                        "fps = {}: below the camera's rate_hz = {} (the windows would wait for frames)",
                        source.fps, c.rate_hz
                    ));
                }
                if !problems.is_empty() {
                    bail!("camera {:?}: [camera.source] {}", c.name, problems.join("; "));
                }
            }
        }
        if let Some(sha) = &self.model_sha256 {
            normalise_sha256(sha).map_err(|e| anyhow::anyhow!("model_sha256: {e}"))?;
        }
        if let Some(url) = &self.model_url {
            if !(url.starts_with("http://") || url.starts_with("https://")) {
                bail!("model_url must be an http:// or https:// URL, got {url:?}");
            }
        }
        let seconds = |key: &str, value: f64| -> Result<()> {
            failrag_process::check_seconds(value).map(|_| ()).map_err(|e| anyhow::anyhow!("{key}: {e}"))
        };
        seconds("stats_every_s", self.stats_every_s)?;
        if let Some(c) = &self.capture {
            c.validate()?;
        }
        if let Some(m) = &self.metrics {
            failrag_process::metrics_http::check_listen(m.listen)
                .map_err(|why| anyhow::anyhow!("metrics.listen: {why}"))?;
        }
        for (name, op) in &self.operations {
            // An operation no camera watches is a typo in a name (the camera's or the section's): its prompt and
            // template would silently never be used.
            if !self.cameras.iter().any(|c| &c.operation == name) {
                let watched: Vec<&str> = self.cameras.iter().map(|c| c.operation.as_str()).collect();
                bail!("[operation.{name}] matches no camera (the cameras watch {})", watched.join(", "));
            }
            if !(0.0..=1.0).contains(&op.frames_weight) {
                bail!("operation.{name}.frames_weight must be within 0..=1, got {}", op.frames_weight);
            }
            for (i, t) in op.open_set.iter().enumerate() {
                // Finite, not ≥ 0: the dot metric's distances are negated products.
                if !t.max_distance.is_finite() {
                    bail!("operation.{name}.open_set: max_distance must be a finite number, got {}", t.max_distance);
                }
                if op.open_set[..i]
                    .iter()
                    .any(|o| failrag_index::same_rate(o.rate_hz, t.rate_hz) && o.metric == t.metric && o.mode == t.mode)
                {
                    bail!(
                        "operation.{name}.open_set: two thresholds for {} Hz, metric {}, mode {}",
                        t.rate_hz,
                        t.metric.name(),
                        t.mode.name()
                    );
                }
            }
            if let Some(json) = op.template_json() {
                failrag_vlm::AnswerTemplate::parse(&json)
                    .map_err(|e| anyhow::anyhow!("operation.{name}.template: {e}"))?;
            }
        }
        if let Some(v) = &self.vlm {
            let positive = |key: &str, value: f64| -> Result<()> {
                if !(value.is_finite() && value > 0.0) {
                    bail!("vlm.{key} must be a positive number of seconds, got {value}");
                }
                seconds(&format!("vlm.{key}"), value)
            };
            positive("deadline_s", v.deadline_s)?;
            positive("connect_timeout_s", v.connect_timeout_s)?;
            positive("first_byte_timeout_s", v.first_byte_timeout_s)?;
            positive("chunk_timeout_s", v.chunk_timeout_s)?;
            positive("retry_initial_s", v.retry_initial_s)?;
            positive("retry_max_s", v.retry_max_s)?;
            if v.model.trim().is_empty() {
                bail!("vlm.model is empty");
            }
            failrag_vlm::http::normalise_url(&v.url).map_err(|e| anyhow::anyhow!("vlm.url: {e}"))?;
            if v.api == VlmApi::Openai && v.num_ctx > 0 {
                bail!(
                    "vlm.num_ctx is Ollama's; an OpenAI-compatible server's context is set when it starts                      (vLLM --max-model-len, llama.cpp -c): remove num_ctx or set api = \"ollama\""
                );
            }
            if v.failures_to_open == 0 {
                bail!("vlm.failures_to_open must be at least 1");
            }
            if !(1..=100).contains(&v.jpeg_quality) {
                bail!("vlm.jpeg_quality must be 1..=100, got {}", v.jpeg_quality);
            }
            if v.num_predict == 0 {
                bail!(
                    "vlm.num_predict must be at least 1 (Ollama's -1, no limit, is not allowed: always cap the answer)"
                );
            }
            if v.keep_alive.trim().is_empty() {
                bail!("vlm.keep_alive is empty (use e.g. \"30m\")");
            }
        }
        Ok(())
    }
}

impl AgentConfig {
    /// Where the NNEF cache lives, if enabled.
    pub fn model_cache_dir(&self) -> Option<PathBuf> {
        if !self.model_cache {
            return None;
        }
        Some(match &self.model_cache_dir {
            Some(d) => d.clone(),
            None => self.model.parent().unwrap_or(Path::new(".")).join("nnef-cache"),
        })
    }

    /// The client of the `[vlm]` host as the running agent talks to it: its protocol, token (the file, else the
    /// systemd credential `ollama-token`), plant CA and timeouts. `None` without a `[vlm]` section. Makes no request.
    pub fn vlm_client(&self) -> Result<Option<VlmClient>> {
        use failrag_vlm::{ollama::OllamaBackend, openai::OpenAiBackend, secret::Secret};
        let (Some(v), Some(timeouts)) = (self.vlm.as_ref(), self.vlm_timeouts()) else { return Ok(None) };
        let token = match &v.token_file {
            Some(path) => Some(Secret::from_file(path)?),
            None => Secret::from_credentials().transpose()?,
        };
        let ca = match &v.ca_file {
            Some(p) => Some(std::fs::read(p).with_context(|| format!("vlm.ca_file {}", p.display()))?),
            None => None,
        };
        let has_token = token.is_some();
        let backend: std::sync::Arc<dyn failrag_vlm::backend::VlmBackend> = match v.api {
            VlmApi::Ollama => std::sync::Arc::new(
                OllamaBackend::new(&v.url, token, timeouts, ca.as_deref(), v.keep_alive.clone())
                    .map_err(|e| anyhow::anyhow!("vlm: {e}"))?,
            ),
            VlmApi::Openai => std::sync::Arc::new(
                OpenAiBackend::new(&v.url, token, timeouts, ca.as_deref()).map_err(|e| anyhow::anyhow!("vlm: {e}"))?,
            ),
        };
        Ok(Some(VlmClient { backend, has_token }))
    }

    /// The VLM host's timeouts, if a `[vlm]` section is present.
    pub fn vlm_timeouts(&self) -> Option<failrag_vlm::backend::Timeouts> {
        let v = self.vlm.as_ref()?;
        let s = |x: f64| std::time::Duration::from_secs_f64(x.clamp(0.001, 1e6));
        Some(failrag_vlm::backend::Timeouts {
            connect: s(v.connect_timeout_s),
            first_byte: s(v.first_byte_timeout_s),
            between_chunks: s(v.chunk_timeout_s),
            metadata: s(v.connect_timeout_s * 2.0 + 5.0),
        })
    }
}

/// The client of a config's VLM host ([`AgentConfig::vlm_client`]).
pub struct VlmClient {
    pub backend: std::sync::Arc<dyn failrag_vlm::backend::VlmBackend>,
    /// Whether requests carry a bearer token.
    pub has_token: bool,
}

/// `[capture]`: where and how much.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureConfig {
    /// The store's folder (created if missing). Relative paths are relative to the config file.
    pub dir: PathBuf,
    /// Most megabytes (10^6 bytes) the stored files may take; the oldest windows go first.
    #[serde(default = "default_max_mb")]
    pub max_mb: f64,
    /// Most windows kept, over all cameras.
    #[serde(default = "default_max_windows")]
    pub max_windows: usize,
}

fn default_max_mb() -> f64 {
    512.0
}
fn default_max_windows() -> usize {
    2000
}

impl CaptureConfig {
    pub fn validate(&self) -> Result<()> {
        if !(self.max_mb.is_finite() && self.max_mb > 0.0 && self.max_mb <= 1e7) {
            bail!("capture.max_mb must be a positive number of megabytes (at most 1e7), got {}", self.max_mb);
        }
        if self.max_windows == 0 {
            bail!("capture.max_windows must be at least 1");
        }
        Ok(())
    }

    pub fn max_bytes(&self) -> u64 {
        (self.max_mb * 1e6) as u64
    }
}

/// Which of a camera's windows are kept (`capture = "all" | "not-normal" | "none"` in its `[[camera]]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CapturePolicy {
    /// Every window (the default when `[capture]` is configured): a normal verdict may be the wrong one.
    #[default]
    All,
    /// Windows with a revision that is not `normal` (anomalous or unknown).
    NotNormal,
    None,
}

/// A SHA-256 as 64 lowercase hex digits (`model_sha256`, `model fetch --sha256`), whatever case and surrounding
/// space it was written with.
pub fn normalise_sha256(text: &str) -> Result<String> {
    let t = text.trim().to_ascii_lowercase();
    if t.len() != 64 || !t.bytes().all(|b| b.is_ascii_hexdigit()) {
        bail!("a SHA-256 is 64 hex digits, got {text:?}");
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_resolves_paths() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("agent.toml");
        std::fs::write(
            &p,
            "model = \"m.onnx\"\nindex = \"i.fidx\"\n[[camera]]\nname = \"cell1\"\noperation = \"pick_place\"\nrate_hz = 2.0\nmetric = \"l2\"\n",
        )
        .expect("write");
        let cfg = AgentConfig::load(&p).expect("valid");
        assert_eq!(cfg.model, dir.path().join("m.onnx"));
        assert_eq!(cfg.cameras[0].metric, Metric::L2);
        assert_eq!(cfg.cameras[0].top_k, 3);
        assert_eq!(cfg.cameras[0].vote, VoteWeighting::Majority);
        assert_eq!(cfg.threads, 2);
        std::fs::write(&p, std::fs::read_to_string(&p).expect("read") + "vote = \"dudani\"\n").expect("write");
        assert_eq!(AgentConfig::load(&p).expect("valid").cameras[0].vote, VoteWeighting::Dudani);
    }

    #[test]
    fn rejects_bad_values_with_a_reason() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("agent.toml");
        std::fs::write(
            &p,
            "model = \"m\"\nindex = \"i\"\n[[camera]]\nname = \"a/b\"\noperation = \"x\"\nrate_hz = 2.0\n",
        )
        .expect("write");
        let err = format!("{:#}", AgentConfig::load(&p).expect_err("bad camera id"));
        assert!(err.contains("a/b"), "{err}");
        std::fs::write(
            &p,
            "model = \"m\"\nindex = \"i\"\nbogus = 1\n[[camera]]\nname = \"a\"\noperation = \"x\"\nrate_hz = 2.0\n",
        )
        .expect("write");
        assert!(format!("{:#}", AgentConfig::load(&p).expect_err("unknown key")).contains("bogus"));
    }

    /// The open-set thresholds as `eval` writes them: one per rate, metric and mode; a camera takes the one of its
    /// own rate, metric and mode, and one that has none of its own is refused by name.
    #[test]
    fn a_camera_takes_the_open_set_threshold_of_its_rate_metric_and_mode() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("agent.toml");
        let base = "model = \"m\"\nindex = \"i\"\n[[camera]]\nname = \"a\"\noperation = \"x\"\nrate_hz = 2.5\n";
        let entry = |rate: f32, metric: &str, mode: &str, d: &str| {
            format!(
                "[[operation.x.open_set]]\nrate_hz = {rate}\nmetric = \"{metric}\"\nmode = \"{mode}\"\nmax_distance = {d}\n"
            )
        };
        let load = |extra: &str| {
            std::fs::write(&p, format!("{base}{extra}")).expect("write");
            AgentConfig::load(&p)
        };
        let cfg = load("").expect("no open_set");
        assert_eq!(cfg.open_set_of(&cfg.cameras[0]).expect("fine"), None);
        let both = format!("{}{}", entry(1.0, "cosine", "composite", "0.5"), entry(2.5, "cosine", "composite", "0.25"));
        let cfg = load(&both).expect("two rates");
        assert_eq!(cfg.open_set_of(&cfg.cameras[0]).expect("fits"), Some(0.25));
        let cfg = load(&entry(2.5, "l2", "composite", "0.3")).expect("valid");
        let err = format!("{:#}", cfg.open_set_of(&cfg.cameras[0]).expect_err("another metric"));
        assert!(err.contains("none for camera \"a\"") && err.contains("2.5 Hz l2 composite"), "{err}");
        let cfg = load(&entry(2.5, "dot", "composite", "-0.7")).expect("dot distances are negative");
        assert!(cfg.open_set_of(&cfg.cameras[0]).is_err(), "the camera measures cosine");
        for (bad, want) in [
            (entry(2.5, "cosine", "composite", "nan"), "max_distance must be a finite number"),
            (format!("{0}{0}", entry(2.5, "cosine", "composite", "0.1")), "two thresholds for 2.5 Hz"),
            (entry(2.5, "cosine", "diagonal", "0.1"), "diagonal"),
        ] {
            let err = format!("{:#}", load(&bad).expect_err(&bad));
            assert!(err.contains(want), "{bad}: {err}");
        }
    }
}

#[cfg(test)]
mod shipped_examples {
    use super::*;

    fn load(rel: &str) -> AgentConfig {
        let p =
            PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
                .join("..")
                .join(rel);
        AgentConfig::load(&p).unwrap_or_else(|e| panic!("{rel}: {e:#}"))
    }

    #[test]
    fn the_documented_example_is_valid_and_configures_the_vlm() {
        let cfg = load("deploy/agent.example.toml");
        let v = cfg.vlm.as_ref().expect("[vlm]");
        assert_eq!(v.model, "qwen2.5vl:7b");
        assert_eq!(v.temperature, 0.0);
        assert!(cfg.operations["pick_place"].template_json().expect("template").contains("gripper_slip"));
    }

    #[test]
    fn the_papers_five_operations_each_have_a_prompt_and_a_template() {
        let cfg = load("deploy/examples/paper-operations.toml");
        let ops = ["palletizing", "moma_transport", "depalletizing", "moma_traverse", "assembly"];
        assert_eq!(cfg.cameras.iter().map(|c| c.operation.as_str()).collect::<Vec<_>>(), ops);
        for op in ops {
            let o = &cfg.operations[op];
            assert!(!o.prompt.is_empty(), "{op}");
            let t = failrag_vlm::AnswerTemplate::parse(&o.template_json().expect("template")).expect("valid");
            assert!(t.names().contains(&"overall_operation"), "{op}");
        }
        let palletizing =
            failrag_vlm::AnswerTemplate::parse(&cfg.operations["palletizing"].template_json().expect("t")).expect("t");
        assert_eq!(palletizing.names(), ["flipping_station", "overall_operation", "pallet", "payload", "robot_arm"]);
    }

    #[test]
    fn embed_batch_is_unset_by_default_and_takes_powers_of_two_up_to_8() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("agent.toml");
        let base =
            "model = \"m.onnx\"\nindex = \"i.fidx\"\n[[camera]]\nname = \"cell1\"\noperation = \"op\"\nrate_hz = 1.0\n";
        std::fs::write(&p, base).expect("write");
        assert_eq!(AgentConfig::load(&p).expect("loads").embed_batch, None);
        std::fs::write(&p, format!("embed_batch = 8\n{base}")).expect("write");
        assert_eq!(AgentConfig::load(&p).expect("loads").embed_batch, Some(8));
        for bad in [0, 3, 16] {
            std::fs::write(&p, format!("embed_batch = {bad}\n{base}")).expect("write");
            let err = format!("{:#}", AgentConfig::load(&p).expect_err("refused"));
            assert!(err.contains("embed_batch"), "{err}");
        }
    }

    #[test]
    fn encoder_budget_is_refuse_by_default_and_takes_warn() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("agent.toml");
        let base = "model = \"m\"\nindex = \"i\"\n[[camera]]\nname = \"a\"\noperation = \"x\"\nrate_hz = 2.0\n";
        std::fs::write(&p, base).expect("write");
        assert_eq!(AgentConfig::load(&p).expect("loads").encoder_budget, EncoderBudgetPolicy::Refuse);
        std::fs::write(&p, format!("encoder_budget = \"warn\"\n{base}")).expect("write");
        assert_eq!(AgentConfig::load(&p).expect("loads").encoder_budget, EncoderBudgetPolicy::Warn);
        std::fs::write(&p, format!("encoder_budget = \"ignore\"\n{base}")).expect("write");
        let err = format!("{:#}", AgentConfig::load(&p).expect_err("unknown policy"));
        assert!(err.contains("encoder_budget") || err.contains("ignore"), "{err}");
    }

    #[test]
    fn vlm_keys_are_validated_by_name() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("agent.toml");
        let base = "model = \"m\"\nindex = \"i\"\n[[camera]]\nname = \"a\"\noperation = \"x\"\nrate_hz = 2.0\n";
        for top in ["stats_every_s = inf\n", "stats_every_s = -1\n", "stats_every_s = 1e99\n"] {
            std::fs::write(&p, format!("{top}{base}")).expect("write");
            let err = format!("{:#}", AgentConfig::load(&p).expect_err(top));
            assert!(err.contains("stats_every_s") && err.contains("not a duration"), "{top}: {err}");
        }
        for (bad, key) in [
            ("[vlm]\nurl = \"ftp://x\"\nmodel = \"m\"\n", "vlm.url"),
            ("[vlm]\nurl = \"h\"\nmodel = \"m\"\ndeadline_s = 0\n", "vlm.deadline_s"),
            ("[vlm]\nurl = \"h\"\nmodel = \"m\"\ndeadline_s = inf\n", "vlm.deadline_s"),
            ("[vlm]\nurl = \"h\"\nmodel = \"m\"\nretry_max_s = 1e300\n", "vlm.retry_max_s"),
            ("[vlm]\nurl = \"h\"\nmodel = \"m\"\nchunk_timeout_s = nan\n", "vlm.chunk_timeout_s"),
            ("[operation.y]\nprompt = \"p\"\n", "[operation.y] matches no camera (the cameras watch x)"),
            ("[vlm]\nurl = \"h\"\nmodel = \"m\"\nnum_predict = 0\n", "vlm.num_predict"),
            ("[vlm]\nurl = \"h\"\nmodel = \"m\"\nsecret = \"x\"\n", "secret"),
            ("[operation.x]\nprompt = \"p\"\n[operation.x.template]\n", "operation.x.template"),
        ] {
            std::fs::write(&p, format!("{base}{bad}")).expect("write");
            let err = format!("{:#}", AgentConfig::load(&p).expect_err(bad));
            assert!(err.contains(key) && err.contains("agent.toml"), "{bad}: {err}");
        }
    }
}
