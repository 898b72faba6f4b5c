//! A client for Ollama's native API (`/api/version`, `/api/show`, `/api/chat`), over ureq, with the timeouts the
//! protocol calls for: a short connect timeout, a long first-byte allowance (Ollama sends no byte until queueing,
//! model load and image prefill are done), and an idle limit between streamed chunks.

use crate::secret::Secret;
use base64::Engine;
use serde::Deserialize;
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::time::{Duration, Instant};

/// Timeouts of one host.
#[derive(Debug, Clone, Copy)]
pub struct Timeouts {
    pub connect: Duration,
    /// From sending the request to the response headers (Ollama's first chunk).
    pub first_byte: Duration,
    /// Between two streamed chunks.
    pub between_chunks: Duration,
    /// For `/api/version` and `/api/show`, which answer at once on a healthy host.
    pub metadata: Duration,
}

/// Why a request to the host failed. Each maps to the [`failrag_ipc::VlmState`] recorded in the verdict.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VlmError {
    #[error("cannot reach the VLM host: {0}")]
    Unreachable(String),
    #[error("timed out: {0}")]
    Timeout(String),
    /// 4xx: the request (or its token, or its model) is not accepted; retrying the same request will not help.
    #[error("the VLM host refused the request: HTTP {status}: {message}")]
    Refused { status: u16, message: String },
    /// 5xx, including 503 busy.
    #[error("the VLM host failed the request: HTTP {status}: {message}")]
    Server { status: u16, message: String },
    /// An `{"error": …}` line after a 200, or a stream that ended without `done`.
    #[error("the VLM stream failed: {0}")]
    Stream(String),
    /// A model that cannot see images, or not the model asked for.
    #[error("{0}")]
    Unsuitable(String),
}

impl VlmError {
    pub fn state(&self) -> failrag_ipc::VlmState {
        use failrag_ipc::VlmState as S;
        match self {
            Self::Unreachable(_) => S::Unreachable,
            Self::Timeout(_) => S::Timeout,
            Self::Refused { .. } | Self::Unsuitable(_) => S::Refused,
            Self::Server { .. } | Self::Stream(_) => S::ServerError,
        }
    }
}

/// What `/api/show` says about a model.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct ModelShow {
    /// Absent on servers older than the capabilities field.
    #[serde(default)]
    pub capabilities: Option<Vec<String>>,
    #[serde(default)]
    pub details: Value,
}

/// One message of a chat request.
#[derive(Debug, Clone)]
pub struct ChatMessage {
    pub role: &'static str,
    pub content: String,
    /// Raw image file bytes (JPEG); sent as standard base64 without a data-URI prefix.
    pub images: Vec<Vec<u8>>,
}

/// A finished chat answer.
#[derive(Debug, Clone, Default)]
pub struct ChatAnswer {
    pub content: String,
    pub done_reason: String,
    pub prompt_eval_count: Option<u64>,
    pub eval_count: Option<u64>,
    pub total_duration_ns: Option<u64>,
}

/// Events of a streamed chat call, sent from the call's thread.
#[derive(Debug)]
pub enum ChatEvent {
    /// The response headers arrived (Ollama's first chunk).
    FirstByte,
    /// Another chunk arrived.
    Chunk,
    Done(Result<ChatAnswer, VlmError>),
}

#[derive(Debug, Deserialize)]
struct ChatChunk {
    #[serde(default)]
    message: Option<ChunkMessage>,
    #[serde(default)]
    done: bool,
    #[serde(default)]
    done_reason: Option<String>,
    #[serde(default)]
    error: Option<String>,
    #[serde(default)]
    prompt_eval_count: Option<u64>,
    #[serde(default)]
    eval_count: Option<u64>,
    #[serde(default)]
    total_duration: Option<u64>,
}

#[derive(Debug, Deserialize)]
struct ChunkMessage {
    #[serde(default)]
    content: String,
}

/// A client of one Ollama host.
#[derive(Clone)]
pub struct OllamaClient {
    base: String,
    agent: ureq::Agent,
    token: Option<Secret>,
    pub timeouts: Timeouts,
}

/// Largest non-streamed response read (`/api/show` carries the model's template and parameters).
const MAX_METADATA_BYTES: u64 = 8 << 20;
/// Largest streamed line; a chat chunk is a few hundred bytes. Enforced while the line is read.
pub const MAX_LINE_BYTES: usize = 1 << 20;
/// Largest whole answer (the filled template is a few KB); a host that streams without end is cut off here, not
/// only at the deadline.
pub const MAX_ANSWER_BYTES: usize = 1 << 20;

impl OllamaClient {
    /// `url` is `http(s)://host[:port][/path]`, or `host[:port]` (then http, port 11434 as Ollama's own default).
    /// `ca_pem`: extra trusted certificates (PEM) for an HTTPS proxy with a plant-internal CA; without it the
    /// Mozilla roots (webpki-roots) are trusted.
    pub fn new(url: &str, token: Option<Secret>, timeouts: Timeouts, ca_pem: Option<&[u8]>) -> Result<Self, String> {
        let base = normalise_url(url)?;
        let mut tls = ureq::tls::TlsConfig::builder().provider(ureq::tls::TlsProvider::Rustls);
        if let Some(pem) = ca_pem {
            let mut certs = Vec::new();
            for item in ureq::tls::parse_pem(pem) {
                if let ureq::tls::PemItem::Certificate(c) = item.map_err(|e| format!("CA file: {e}"))? {
                    certs.push(c);
                }
            }
            if certs.is_empty() {
                return Err("the CA file holds no PEM certificate".into());
            }
            tls = tls.root_certs(ureq::tls::RootCerts::new_with_certs(&certs));
        }
        let config = ureq::Agent::config_builder()
            .tls_config(tls.build())
            .http_status_as_error(false)
            .timeout_connect(Some(timeouts.connect))
            .user_agent(concat!("failrag-agent/", env!("CARGO_PKG_VERSION")))
            .build();
        Ok(Self { base, agent: config.into(), token, timeouts })
    }

    pub fn base_url(&self) -> &str {
        &self.base
    }

    fn authorised<B>(&self, req: ureq::RequestBuilder<B>) -> ureq::RequestBuilder<B> {
        match &self.token {
            Some(t) => req.header("Authorization", format!("Bearer {}", t.expose())),
            None => req,
        }
    }

    /// `GET /api/version`.
    pub fn version(&self) -> Result<String, VlmError> {
        let req = self.authorised(self.agent.get(format!("{}/api/version", self.base)));
        let resp = req.config().timeout_global(Some(self.timeouts.metadata)).build().call().map_err(transport_error)?;
        let value = read_json(resp)?;
        value["version"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| VlmError::Stream("/api/version has no version".into()))
    }

    /// `POST /api/show` for `model`.
    pub fn show(&self, model: &str) -> Result<ModelShow, VlmError> {
        let body = serde_json::json!({"model": model}).to_string();
        let req = self.authorised(self.agent.post(format!("{}/api/show", self.base)));
        let resp = req
            .config()
            .timeout_global(Some(self.timeouts.metadata))
            .build()
            .content_type("application/json")
            .send(body.as_bytes())
            .map_err(transport_error)?;
        serde_json::from_value(read_json(resp)?).map_err(|e| VlmError::Stream(format!("/api/show answer: {e}")))
    }

    /// Loads `model` with `num_ctx` (a chat without messages), so that the first window does not pay the load.
    pub fn load(&self, model: &str, keep_alive: &str, num_ctx: u32) -> Result<String, VlmError> {
        let body = serde_json::json!({
            "model": model, "messages": [], "stream": false, "keep_alive": keep_alive,
            "options": {"num_ctx": num_ctx}
        })
        .to_string();
        let req = self.authorised(self.agent.post(format!("{}/api/chat", self.base)));
        let resp = req
            .config()
            .timeout_recv_response(Some(self.timeouts.first_byte))
            .timeout_global(Some(self.timeouts.first_byte + self.timeouts.metadata))
            .build()
            .content_type("application/json")
            .send(body.as_bytes())
            .map_err(transport_error)?;
        let value = read_json(resp)?;
        Ok(value["done_reason"].as_str().unwrap_or("").to_string())
    }

    /// `POST /api/chat`, streamed, until `deadline`. Calls `events` for the first byte and each chunk; returns the
    /// whole answer. Runs on a thread of its own (see the agent's VLM stage) so that the caller can enforce the idle
    /// limit between chunks, which ureq's timeouts cannot express.
    pub fn chat_stream(
        &self,
        request_body: &[u8],
        deadline: Instant,
        events: &dyn Fn(ChatEvent),
    ) -> Result<ChatAnswer, VlmError> {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(VlmError::Timeout("the window's deadline passed before the request".into()));
        }
        let req = self.authorised(self.agent.post(format!("{}/api/chat", self.base)));
        let resp = req
            .config()
            .timeout_recv_response(Some(self.timeouts.first_byte.min(left)))
            .timeout_global(Some(left))
            .build()
            .content_type("application/json")
            .header("Accept", "application/x-ndjson")
            .send(request_body)
            .map_err(transport_error)?;
        events(ChatEvent::FirstByte);
        let status = resp.status().as_u16();
        if status != 200 {
            return Err(status_error(status, &error_message(resp)));
        }
        let mut reader = BufReader::new(resp.into_body().into_reader());
        let mut answer = ChatAnswer::default();
        let mut lines = 0u64;
        let mut line = Vec::new();
        while read_line_bounded(&mut reader, &mut line, MAX_LINE_BYTES).map_err(|e| io_error(&e))? {
            if line.len() > MAX_LINE_BYTES {
                return Err(VlmError::Stream(format!("a streamed line longer than {MAX_LINE_BYTES} bytes")));
            }
            if line.iter().all(u8::is_ascii_whitespace) {
                continue;
            }
            lines += 1;
            events(ChatEvent::Chunk);
            let chunk: ChatChunk = serde_json::from_slice(&line)
                .map_err(|e| VlmError::Stream(format!("line {lines} of the stream is not JSON: {e}")))?;
            if let Some(err) = chunk.error {
                return Err(VlmError::Stream(err));
            }
            if let Some(m) = chunk.message {
                if answer.content.len() + m.content.len() > MAX_ANSWER_BYTES {
                    return Err(VlmError::Stream(format!(
                        "the answer grew past {MAX_ANSWER_BYTES} bytes in {lines} lines without done"
                    )));
                }
                answer.content.push_str(&m.content);
            }
            if chunk.done {
                answer.done_reason = chunk.done_reason.unwrap_or_default();
                answer.prompt_eval_count = chunk.prompt_eval_count;
                answer.eval_count = chunk.eval_count;
                answer.total_duration_ns = chunk.total_duration;
                return Ok(answer);
            }
        }
        Err(VlmError::Stream(format!("the stream ended after {lines} lines without done")))
    }
}

/// The warning for a bearer token sent in the clear: over `http://` to a host other than this machine, anyone on the
/// network path reads the token. `None` for https, loopback, or no token.
pub fn plain_http_token_warning(base_url: &str, has_token: bool) -> Option<String> {
    let rest = base_url.strip_prefix("http://")?;
    let host = rest.split(['/', '?']).next().unwrap_or("");
    let host = match host.strip_prefix('[') {
        Some(v6) => v6.split(']').next().unwrap_or(""),
        None => host.rsplit_once(':').map(|(h, _)| h).unwrap_or(host),
    };
    let loopback = host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback());
    (has_token && !loopback).then(|| {
        format!(
            "the VLM token goes to {base_url} over plain http: anyone on the network path can read it; put a TLS \
             proxy in front of Ollama and use an https:// url"
        )
    })
}

/// Reads one `\n`-terminated line into `line` (without the `\n`), holding at most `max + 1` bytes of it: a longer
/// line stops the read there (the caller sees `line.len() > max`), so a host that never sends a newline cannot grow
/// the buffer. `false` at the end of the stream with nothing read.
fn read_line_bounded(reader: &mut impl BufRead, line: &mut Vec<u8>, max: usize) -> std::io::Result<bool> {
    line.clear();
    loop {
        let available = match reader.fill_buf() {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        if available.is_empty() {
            return Ok(!line.is_empty());
        }
        let room = (max + 1).saturating_sub(line.len());
        let (taken, ended) = match available.iter().position(|b| *b == b'\n') {
            Some(i) if i <= room => (i + 1, true),
            _ => (available.len().min(room), false),
        };
        line.extend_from_slice(&available[..taken.min(room)]);
        reader.consume(taken);
        if ended {
            if line.last() == Some(&b'\n') {
                line.pop();
            }
            return Ok(true);
        }
        if line.len() > max {
            return Ok(true);
        }
    }
}

/// The JSON body of a chat request.
pub fn chat_body(model: &str, messages: &[ChatMessage], schema: &Value, options: &ChatOptions) -> Vec<u8> {
    let b64 = base64::engine::general_purpose::STANDARD;
    let messages: Vec<Value> = messages
        .iter()
        .map(|m| {
            let mut v = serde_json::json!({"role": m.role, "content": m.content});
            if !m.images.is_empty() {
                v["images"] = m.images.iter().map(|i| Value::String(b64.encode(i))).collect();
            }
            v
        })
        .collect();
    serde_json::json!({
        "model": model,
        "messages": messages,
        "stream": true,
        "format": schema,
        "keep_alive": options.keep_alive,
        "options": {
            "temperature": options.temperature,
            "num_ctx": options.num_ctx,
            "num_predict": options.num_predict,
            "seed": 0
        }
    })
    .to_string()
    .into_bytes()
}

/// Generation options of a chat request.
#[derive(Debug, Clone)]
pub struct ChatOptions {
    pub temperature: f32,
    pub num_ctx: u32,
    pub num_predict: u32,
    pub keep_alive: String,
}

/// The base URL of a host as the config gives it, under Ollama's own `OLLAMA_HOST` rules.
pub fn normalise_url(url: &str) -> Result<String, String> {
    let url = url.trim().trim_end_matches('/');
    if url.is_empty() {
        return Err("the VLM url is empty".into());
    }
    let with_scheme = if url.contains("://") { url.to_string() } else { format!("http://{url}") };
    let (scheme, rest) = with_scheme.split_once("://").unwrap_or(("http", url));
    if scheme != "http" && scheme != "https" {
        return Err(format!("VLM url {url:?}: scheme must be http or https"));
    }
    let host = rest.split('/').next().unwrap_or("");
    if host.is_empty() {
        return Err(format!("VLM url {url:?} has no host"));
    }
    // Ollama's own rule: without a scheme the port defaults to 11434.
    if !url.contains("://") && !host.contains(':') {
        return Ok(format!("http://{host}:11434{}", &rest[host.len()..]));
    }
    Ok(with_scheme)
}

fn transport_error(e: ureq::Error) -> VlmError {
    match e {
        ureq::Error::Timeout(t) => VlmError::Timeout(format!("{t:?} timeout")),
        ureq::Error::Io(io) => io_error(&io),
        ureq::Error::HostNotFound | ureq::Error::ConnectionFailed => VlmError::Unreachable(e.to_string()),
        ureq::Error::Tls(_) | ureq::Error::Rustls(_) => VlmError::Unreachable(format!("TLS: {e}")),
        ureq::Error::StatusCode(s) => status_error(s, ""),
        other => VlmError::Unreachable(other.to_string()),
    }
}

fn io_error(e: &std::io::Error) -> VlmError {
    use std::io::ErrorKind as K;
    match e.kind() {
        K::TimedOut | K::WouldBlock => VlmError::Timeout(e.to_string()),
        K::ConnectionRefused | K::NotFound | K::AddrNotAvailable | K::HostUnreachable | K::NetworkUnreachable => {
            VlmError::Unreachable(e.to_string())
        }
        _ => {
            // ureq wraps its own timeouts, and rustls its handshake errors, into io errors.
            let text = e.to_string();
            if text.contains("certificate") || text.contains("handshake") {
                return VlmError::Unreachable(format!(
                    "TLS: {text} (for a certificate of a private CA, name its PEM file in vlm.ca_file)"
                ));
            }
            if text.contains("timeout") || text.contains("Timeout") {
                VlmError::Timeout(text)
            } else {
                VlmError::Stream(format!("connection lost: {text}"))
            }
        }
    }
}

fn status_error(status: u16, message: &str) -> VlmError {
    let message = if message.is_empty() { "(no message)".to_string() } else { message.to_string() };
    if (400..500).contains(&status) {
        VlmError::Refused { status, message }
    } else {
        VlmError::Server { status, message }
    }
}

/// The `error` of an Ollama error body, or its text.
fn error_message(resp: ureq::http::Response<ureq::Body>) -> String {
    let mut body = resp.into_body();
    let text = body.with_config().limit(64 * 1024).read_to_string().unwrap_or_default();
    match serde_json::from_str::<Value>(&text) {
        Ok(v) => v["error"].as_str().map(str::to_string).unwrap_or(text),
        Err(_) => text.trim().chars().take(300).collect(),
    }
}

fn read_json(resp: ureq::http::Response<ureq::Body>) -> Result<Value, VlmError> {
    let status = resp.status().as_u16();
    if status != 200 {
        return Err(status_error(status, &error_message(resp)));
    }
    let mut body = resp.into_body();
    let text = body.with_config().limit(MAX_METADATA_BYTES).read_to_string().map_err(transport_error)?;
    serde_json::from_str(&text).map_err(|e| VlmError::Stream(format!("answer is not JSON: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_over_plain_http_to_another_host_is_warned_about() {
        assert!(plain_http_token_warning("http://gpu-box:11434", true).expect("warned").contains("plain http"));
        assert!(plain_http_token_warning("http://10.0.0.5:11434/ollama", true).is_some());
        assert!(plain_http_token_warning("https://gpu-box", true).is_none());
        assert!(plain_http_token_warning("http://gpu-box:11434", false).is_none(), "no token, nothing to leak");
        assert!(plain_http_token_warning("http://127.0.0.1:11434", true).is_none(), "loopback");
        assert!(plain_http_token_warning("http://localhost:11434", true).is_none());
        assert!(plain_http_token_warning("http://[::1]:11434", true).is_none());
    }

    #[test]
    fn lines_are_bounded_while_they_are_read() {
        let mut line = Vec::new();
        let mut r = std::io::BufReader::with_capacity(7, &b"ab\n\ncdef\nlast"[..]);
        let mut seen = Vec::new();
        while read_line_bounded(&mut r, &mut line, 16).expect("read") {
            seen.push(String::from_utf8(line.clone()).expect("utf8"));
        }
        assert_eq!(seen, ["ab", "", "cdef", "last"]);
        // An endless line: the reader stops after max + 1 bytes, however much more there is.
        let endless = std::io::Read::take(std::io::repeat(b'x'), 1 << 30);
        let mut r = std::io::BufReader::with_capacity(4096, endless);
        assert!(read_line_bounded(&mut r, &mut line, 10_000).expect("read"));
        assert_eq!(line.len(), 10_001);
        assert!(line.capacity() < 64 * 1024, "capacity {}", line.capacity());
        // A line of exactly max bytes is whole.
        let mut r = std::io::BufReader::with_capacity(3, &b"12345\nz"[..]);
        assert!(read_line_bounded(&mut r, &mut line, 5).expect("read"));
        assert_eq!(line, b"12345");
    }

    #[test]
    fn urls_follow_ollamas_host_rules() {
        assert_eq!(normalise_url("gpu-box").expect("ok"), "http://gpu-box:11434");
        assert_eq!(normalise_url("gpu-box:8080/").expect("ok"), "http://gpu-box:8080");
        assert_eq!(normalise_url("https://proxy.example/ollama/").expect("ok"), "https://proxy.example/ollama");
        assert!(normalise_url("ftp://x").is_err());
        assert!(normalise_url("").is_err());
    }

    #[test]
    fn images_are_plain_standard_base64() {
        let m = ChatMessage { role: "user", content: "look".into(), images: vec![vec![0xff, 0xd8, 0xff, 0x00]] };
        let opts = ChatOptions { temperature: 0.0, num_ctx: 8192, num_predict: 512, keep_alive: "30m".into() };
        let body: Value =
            serde_json::from_slice(&chat_body("qwen2.5vl:7b", &[m], &serde_json::json!({}), &opts)).expect("json");
        assert_eq!(body["messages"][0]["images"][0], "/9j/AA==");
        assert_eq!(body["stream"], true);
        assert_eq!(body["options"]["num_ctx"], 8192);
        assert_eq!(body["options"]["temperature"], 0.0);
    }
}
