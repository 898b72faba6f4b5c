//! The HTTP a VLM protocol runs on, shared by every [`crate::backend::VlmBackend`]: one ureq agent per host (rustls,
//! an optional plant CA, the connect timeout), the bearer token, the mapping of transport and status errors to
//! [`VlmError`], bounded reads, and the URL and plain-HTTP token rules of the config.

use crate::backend::{Timeouts, VlmError};
use crate::secret::Secret;
use serde_json::Value;
use std::io::BufRead;

/// Why a VLM client cannot be set up from its config.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SetupError {
    #[error("the VLM url is empty")]
    EmptyUrl,
    #[error("VLM url {0:?}: scheme must be http or https")]
    Scheme(String),
    #[error("VLM url {0:?} has no host")]
    NoHost(String),
    #[error("CA file: {0}")]
    CaFile(String),
    #[error("the CA file holds no PEM certificate")]
    NoCertificate,
}

/// Largest non-streamed response read (Ollama's `/api/show` carries the model's template and parameters).
const MAX_METADATA_BYTES: u64 = 8 << 20;

/// One host's HTTP client.
#[derive(Clone)]
pub(crate) struct HttpClient {
    pub base: String,
    pub agent: ureq::Agent,
    token: Option<Secret>,
    pub timeouts: Timeouts,
}

impl HttpClient {
    /// `url` is `http(s)://host[:port][/path]`, or `host[:port]` (then http, port `default_port`).
    /// `ca_pem`: extra trusted certificates (PEM) for an HTTPS proxy with a plant-internal CA; without it the
    /// Mozilla roots (webpki-roots) are trusted.
    pub fn new(
        url: &str,
        default_port: u16,
        token: Option<Secret>,
        timeouts: Timeouts,
        ca_pem: Option<&[u8]>,
    ) -> Result<Self, SetupError> {
        let base = normalise_url_with_port(url, default_port)?;
        let mut tls = ureq::tls::TlsConfig::builder().provider(ureq::tls::TlsProvider::Rustls);
        if let Some(pem) = ca_pem {
            let mut certs = Vec::new();
            for item in ureq::tls::parse_pem(pem) {
                if let ureq::tls::PemItem::Certificate(c) = item.map_err(|e| SetupError::CaFile(e.to_string()))? {
                    certs.push(c);
                }
            }
            if certs.is_empty() {
                return Err(SetupError::NoCertificate);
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

    pub fn has_token(&self) -> bool {
        self.token.is_some()
    }

    pub fn authorised<B>(&self, req: ureq::RequestBuilder<B>) -> ureq::RequestBuilder<B> {
        match &self.token {
            Some(t) => req.header("Authorization", format!("Bearer {}", t.expose())),
            None => req,
        }
    }

    /// `GET {base}{path}` within the metadata timeout.
    pub fn get_metadata(&self, path: &str) -> Result<ureq::http::Response<ureq::Body>, VlmError> {
        let req = self.authorised(self.agent.get(format!("{}{path}", self.base)));
        req.config().timeout_global(Some(self.timeouts.metadata)).build().call().map_err(transport_error)
    }

    /// `POST {base}{path}` of a JSON body that is answered whole (a warm-up): the first-byte allowance, then the
    /// metadata timeout to read it.
    pub fn post_json(&self, path: &str, body: &[u8]) -> Result<ureq::http::Response<ureq::Body>, VlmError> {
        let req = self.authorised(self.agent.post(format!("{}{path}", self.base)));
        req.config()
            .timeout_recv_response(Some(self.timeouts.first_byte))
            .timeout_global(Some(self.timeouts.first_byte + self.timeouts.metadata))
            .build()
            .content_type("application/json")
            .send(body)
            .map_err(transport_error)
    }

    /// `POST {base}{path}` of a chat that streams its answer (`accept`: its media type), until `deadline`: the
    /// first-byte allowance bounded by the deadline, the whole exchange by the deadline. The idle limit between
    /// chunks, which ureq's timeouts cannot express, is the caller's.
    pub fn post_streamed(
        &self,
        path: &str,
        body: &[u8],
        accept: &str,
        deadline: std::time::Instant,
    ) -> Result<ureq::http::Response<ureq::Body>, VlmError> {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        if left.is_zero() {
            return Err(VlmError::Timeout("the window's deadline passed before the request".into()));
        }
        let req = self.authorised(self.agent.post(format!("{}{path}", self.base)));
        req.config()
            .timeout_recv_response(Some(self.timeouts.first_byte.min(left)))
            .timeout_global(Some(left))
            .build()
            .content_type("application/json")
            .header("Accept", accept)
            .send(body)
            .map_err(transport_error)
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
             proxy in front of the VLM server and use an https:// url"
        )
    })
}

/// The base URL of an Ollama host as the config gives it, under Ollama's own `OLLAMA_HOST` rules (port 11434 when
/// neither a scheme nor a port is given).
pub fn normalise_url(url: &str) -> Result<String, SetupError> {
    normalise_url_with_port(url, 11434)
}

fn normalise_url_with_port(url: &str, default_port: u16) -> Result<String, SetupError> {
    let url = url.trim().trim_end_matches('/');
    if url.is_empty() {
        return Err(SetupError::EmptyUrl);
    }
    let with_scheme = if url.contains("://") { url.to_string() } else { format!("http://{url}") };
    let (scheme, rest) = with_scheme.split_once("://").unwrap_or(("http", url));
    if scheme != "http" && scheme != "https" {
        return Err(SetupError::Scheme(url.to_string()));
    }
    let host = rest.split('/').next().unwrap_or("");
    if host.is_empty() {
        return Err(SetupError::NoHost(url.to_string()));
    }
    if !url.contains("://") && !host.contains(':') {
        return Ok(format!("http://{host}:{default_port}{}", &rest[host.len()..]));
    }
    Ok(with_scheme)
}

/// Reads one `\n`-terminated line into `line` (without the `\n`), holding at most `max + 1` bytes of it: a longer
/// line stops the read there (the caller sees `line.len() > max`), so a host that never sends a newline cannot grow
/// the buffer. `false` at the end of the stream with nothing read.
pub(crate) fn read_line_bounded(reader: &mut impl BufRead, line: &mut Vec<u8>, max: usize) -> std::io::Result<bool> {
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

pub(crate) fn transport_error(e: ureq::Error) -> VlmError {
    match e {
        ureq::Error::Timeout(t) => VlmError::Timeout(format!("{t:?} timeout")),
        ureq::Error::Io(io) => io_error(&io),
        ureq::Error::HostNotFound | ureq::Error::ConnectionFailed => VlmError::Unreachable(e.to_string()),
        ureq::Error::Tls(_) | ureq::Error::Rustls(_) => VlmError::Unreachable(format!("TLS: {e}")),
        ureq::Error::StatusCode(s) => status_error(s, ""),
        other => VlmError::Unreachable(other.to_string()),
    }
}

pub(crate) fn io_error(e: &std::io::Error) -> VlmError {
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

pub(crate) fn status_error(status: u16, message: &str) -> VlmError {
    let message = if message.is_empty() { "(no message)".to_string() } else { message.to_string() };
    if (400..500).contains(&status) {
        VlmError::Refused { status, message }
    } else {
        VlmError::Server { status, message }
    }
}

/// The error of a response that is not 200: [`status_error`] with the body's message, and for 429 and 503
/// [`VlmError::Busy`] with the `Retry-After` the server asks for (seconds; an HTTP date is read as unknown).
pub(crate) fn response_error(resp: ureq::http::Response<ureq::Body>) -> VlmError {
    let status = resp.status().as_u16();
    let retry_after = resp
        .headers()
        .get("retry-after")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .map(|s| std::time::Duration::from_secs_f64(s.min(3600.0)));
    let message = error_message(resp);
    match status {
        429 | 503 => VlmError::Busy {
            status,
            message: if message.is_empty() { "(no message)".into() } else { message },
            retry_after,
        },
        _ => status_error(status, &message),
    }
}

/// The `error` of an error body (a string, or an object with a `message`), or the body's text.
pub(crate) fn error_message(resp: ureq::http::Response<ureq::Body>) -> String {
    let mut body = resp.into_body();
    let text = body.with_config().limit(64 * 1024).read_to_string().unwrap_or_default();
    match serde_json::from_str::<Value>(&text) {
        // Ollama: {"error": "text"}; OpenAI, vLLM, llama.cpp: {"error": {"message"}}; llama-cpp-python: {"detail"}.
        Ok(v) => v["error"]
            .as_str()
            .or_else(|| v["error"]["message"].as_str())
            .or_else(|| v["detail"].as_str())
            .map(str::to_string)
            .unwrap_or(text),
        Err(_) => text.trim().chars().take(300).collect(),
    }
}

pub(crate) fn read_json(resp: ureq::http::Response<ureq::Body>) -> Result<Value, VlmError> {
    if resp.status().as_u16() != 200 {
        return Err(response_error(resp));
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
}
