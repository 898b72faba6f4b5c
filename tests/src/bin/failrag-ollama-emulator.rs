//! `failrag-ollama-emulator`: an Ollama host for tests and the demo, speaking Ollama's native API as described in
//! `../shared/reference/ollama-protocol.md` (checked against Ollama's source): `/`, `/api/version`, `/api/tags`,
//! `/api/show`, `/api/ps`, `/api/chat` streamed (NDJSON, the default) or not, with Ollama's status codes and error
//! texts, and faults on demand. It also speaks the OpenAI chat-completions protocol, as Ollama itself does
//! (`GET /v1/models`, `POST /v1/chat/completions` streamed as server-sent events or not; content parts with `data:`
//! image URLs; `response_format` `json_schema` / `json_object`; `{"error": {…}}` bodies), with the same faults:
//! so the agent's `openai` backend is tested as its `ollama` one is. Two things there follow the other servers of
//! `../shared/reference/vlm-servers-and-admin.md`: a model without vision refuses images with 400 (vLLM), and
//! `--reject-json-schema` answers `json_schema` with 500 and takes `json_object` with a `schema` (llama-cpp-python).
//!
//! It has no model. Its answers follow one deterministic rule, so that VLM-RAG can be tested end to end: given a
//! `format` schema, it answers the ground truth of the reference example whose image is closest, pixel by pixel at
//! 16×16, to the live window (the last image of the chat); a reference is a message with an image whose text holds a
//! JSON object (its answer). Without references it answers `unknown` for every failure object; a model without
//! vision ignores images and answers `normal` everywhere, as a hallucinating text model would.
//!
//! Faults, by `--fault NAME` for every chat, or by asking for the model `qwen2.5vl:NAME`: `busy` (503), `crash`
//! (500 runner stopped), `error-after-200` (an `{"error"}` line mid-stream), `slow-first-byte` (waits
//! `--delay-first-byte` s before the headers), `stall` (waits `--stall` s between chunks), `hang` (never answers),
//! `drop-before-response`, `drop-mid-stream`, `malformed-json` (the answer is not JSON), `malformed-stream` (a line
//! that is not JSON), `schema-violation` (JSON outside the schema), `invalid-once` (invalid, then valid when asked
//! again), `huge-answer` (valid, with reasons of 40 KB each), `huge-error` (a 500 whose error text is 65 KB, just
//! under what a client reads of an error body), `endless-line` (a 200 whose first line never ends, 64 KiB every
//! chunk interval), `endless-stream` (valid lines of 8 KiB, without end and never `done`), `drip` (a 200 whose bytes
//! come one every 200 ms, without end), `rate-limit` (429 with `Retry-After: 1`, as a gateway's rate limit),
//! `retry-after` (503 busy with `Retry-After: 2`). `llama3.2:3b` is a model without vision; unknown models get 404; `--require-token` puts a bearer-token
//! proxy in front (401), `--host-guard` Ollama's 403 for a foreign Host header. `POST /emulator/fault {"fault": NAME}` changes the fault while it runs, and
//! `GET /emulator/stats` reports what it was asked.

use base64::Engine;
use clap::Parser;
use serde_json::{json, Map, Value};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

#[derive(Parser, Debug, Clone)]
#[command(
    name = "failrag-ollama-emulator",
    version,
    about = "An Ollama emulator for tests and demos: Ollama's native API, deterministic answers, faults on demand."
)]
struct Cli {
    /// Address to listen on; port 0 picks a free port (printed as `listening on ADDR`).
    #[arg(long, default_value = "127.0.0.1:11434")]
    listen: String,
    /// Fault applied to every chat request (see the module docs); `none` for a healthy host.
    #[arg(long, default_value = "none")]
    fault: String,
    /// Seconds before the first byte under `slow-first-byte`.
    #[arg(long, default_value_t = 5.0)]
    delay_first_byte: f64,
    /// Seconds between chunks under `stall`.
    #[arg(long, default_value_t = 5.0)]
    stall: f64,
    /// Seconds between chunks of a healthy stream.
    #[arg(long, default_value_t = 0.005)]
    chunk_interval: f64,
    /// Answer like Ollama 0.12 (Go engine: silent truncation, 768 tokens per image when dropping messages) or like
    /// 0.33 (llama-server: at least 1024 tokens per image, media prompts never truncated).
    #[arg(long, default_value = "0.12.0", value_parser = ["0.12.0", "0.33.0"])]
    ollama_version: String,
    /// Refuse requests without `Authorization: Bearer TOKEN` with 401, as a reverse proxy in front of Ollama does.
    #[arg(long)]
    require_token: Option<String>,
    /// Ollama's DNS-rebinding guard for a server bound to loopback: a Host header that is not localhost, a
    /// `*.localhost`/`*.local`/`*.internal` name or a loopback/private IP gets 403 with an empty body (why a proxy
    /// must send `Host: localhost:11434`).
    #[arg(long)]
    host_guard: bool,
    /// Serve HTTPS with this PEM certificate chain (and --tls-key), as a TLS-terminating proxy does.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<std::path::PathBuf>,
    /// The PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<std::path::PathBuf>,
    /// On `/v1/chat/completions`, answer `response_format` `json_schema` with 500 and take `json_object` with a
    /// `schema`, as llama-cpp-python's server does.
    #[arg(long)]
    reject_json_schema: bool,
    /// The context an OpenAI request may fill (a vLLM host's `--max-model-len`, reported in `/v1/models`).
    #[arg(long, default_value_t = 32768)]
    max_model_len: u64,
}

/// Which protocol a request came in: the answer goes back in the same.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Wire {
    Ollama,
    OpenAi,
}

/// A connection, plain or TLS: what the handlers write to.
trait Conn: Read + Write {
    /// Closes the connection without a response (the drop faults).
    fn drop_now(&mut self);
}

impl Conn for TcpStream {
    fn drop_now(&mut self) {
        let _ = self.shutdown(std::net::Shutdown::Both);
    }
}

impl Conn for rustls::StreamOwned<rustls::ServerConnection, TcpStream> {
    fn drop_now(&mut self) {
        let _ = self.sock.shutdown(std::net::Shutdown::Both);
    }
}

fn tls_config(cert: &std::path::Path, key: &std::path::Path) -> Result<Arc<rustls::ServerConfig>, String> {
    use rustls_pki_types::pem::PemObject;
    use rustls_pki_types::{CertificateDer, PrivateKeyDer};
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(cert)
        .map_err(|e| format!("{}: {e}", cert.display()))?
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{}: {e}", cert.display()))?;
    let key = PrivateKeyDer::from_pem_file(key).map_err(|e| format!("{}: {e}", key.display()))?;
    let config = rustls::ServerConfig::builder_with_provider(Arc::new(rustls::crypto::aws_lc_rs::default_provider()))
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| e.to_string())?;
    Ok(Arc::new(config))
}

const VISION_MODELS: [&str; 2] = ["qwen2.5vl:7b", "qwen2.5vl:3b"];
const TEXT_MODEL: &str = "llama3.2:3b";
const FAULTS: [&str; 20] = [
    "rate-limit",
    "retry-after",
    "drip",
    "huge-answer",
    "huge-error",
    "endless-line",
    "endless-stream",
    "busy",
    "crash",
    "error-after-200",
    "slow-first-byte",
    "stall",
    "hang",
    "drop-before-response",
    "drop-mid-stream",
    "malformed-json",
    "malformed-stream",
    "schema-violation",
    "invalid-once",
    "none",
];

#[derive(Default)]
struct Stats {
    requests: u64,
    chat_requests: u64,
    load_requests: u64,
    answered: u64,
    truncated: u64,
    last_num_ctx: Option<u64>,
    last_images: usize,
    last_messages: usize,
    last_prompt_eval_count: u64,
    unauthorised: u64,
    loaded: Option<(String, u64)>,
    /// The text of the last user message of the most recent chats (the live window's request), oldest first.
    recent_requests: std::collections::VecDeque<String>,
}

/// Chats whose last user message `/emulator/stats` keeps.
const RECENT_REQUESTS: usize = 32;

struct Emulator {
    cli: Cli,
    stats: Mutex<Stats>,
    /// The fault for models named without one; `--fault`, changed by `POST /emulator/fault`.
    fault: Mutex<String>,
}

fn main() {
    let cli = Cli::parse();
    if !FAULTS.contains(&cli.fault.as_str()) {
        eprintln!("unknown fault {:?}; one of {}", cli.fault, FAULTS.join(", "));
        std::process::exit(2);
    }
    let listener = match TcpListener::bind(&cli.listen) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("cannot listen on {}: {e}", cli.listen);
            std::process::exit(1);
        }
    };
    let tls = match (&cli.tls_cert, &cli.tls_key) {
        (Some(c), Some(k)) => match tls_config(c, k) {
            Ok(t) => Some(t),
            Err(e) => {
                eprintln!("TLS: {e}");
                std::process::exit(1);
            }
        },
        _ => None,
    };
    let addr = listener.local_addr().map(|a| a.to_string()).unwrap_or_default();
    let scheme = if tls.is_some() { "https" } else { "http" };
    eprintln!("listening on {addr} ({scheme}, Ollama {}, fault {})", cli.ollama_version, cli.fault);
    let fault = Mutex::new(cli.fault.clone());
    let emu = Arc::new(Emulator { cli, stats: Mutex::new(Stats::default()), fault });
    for stream in listener.incoming() {
        let Ok(stream) = stream else { continue };
        let emu = Arc::clone(&emu);
        let tls = tls.clone();
        std::thread::spawn(move || {
            let _ = match tls {
                Some(config) => match rustls::ServerConnection::new(config) {
                    Ok(conn) => serve_connection(&emu, rustls::StreamOwned::new(conn, stream)),
                    Err(_) => Ok(()),
                },
                None => serve_connection(&emu, stream),
            };
        });
    }
}

struct Request {
    method: String,
    path: String,
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

impl Request {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.as_str())
    }
}

/// Reads one HTTP/1.1 request; `None` when the client closed the connection.
fn read_request<S: Read>(reader: &mut BufReader<S>) -> std::io::Result<Option<Request>> {
    let mut line = String::new();
    if reader.read_line(&mut line)? == 0 {
        return Ok(None);
    }
    let mut parts = line.split_whitespace();
    let (method, path) = (parts.next().unwrap_or("").to_string(), parts.next().unwrap_or("/").to_string());
    let mut headers = Vec::new();
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h)? == 0 {
            return Ok(None);
        }
        let h = h.trim_end();
        if h.is_empty() {
            break;
        }
        if let Some((k, v)) = h.split_once(':') {
            headers.push((k.trim().to_string(), v.trim().to_string()));
        }
    }
    let mut req = Request { method, path, headers, body: Vec::new() };
    let len: usize = req.header("content-length").and_then(|v| v.parse().ok()).unwrap_or(0);
    if len > 256 << 20 {
        return Err(std::io::Error::other("request body too large"));
    }
    req.body.resize(len, 0);
    reader.read_exact(&mut req.body)?;
    Ok(Some(req))
}

fn serve_connection<S: Conn>(emu: &Emulator, stream: S) -> std::io::Result<()> {
    // Requests and responses alternate, so one buffered stream serves both: reads go through the buffer, writes
    // straight to the stream.
    let mut conn = BufReader::new(stream);
    while let Some(req) = read_request(&mut conn)? {
        let close = req.header("connection").is_some_and(|v| v.eq_ignore_ascii_case("close"));
        if !handle(emu, &req, conn.get_mut())? || close {
            conn.get_mut().flush()?;
            return Ok(());
        }
    }
    Ok(())
}

fn write_response(out: &mut dyn Conn, status: u16, content_type: &str, body: &[u8]) -> std::io::Result<()> {
    write_response_with(out, status, content_type, &[], body)
}

fn write_response_with(
    out: &mut dyn Conn,
    status: u16,
    content_type: &str,
    extra_headers: &[(&str, String)],
    body: &[u8],
) -> std::io::Result<()> {
    let reason = match status {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        429 => "Too Many Requests",
        500 => "Internal Server Error",
        503 => "Service Unavailable",
        _ => "Status",
    };
    let mut head = format!("HTTP/1.1 {status} {reason}\r\nDate: {}\r\nContent-Length: {}\r\n", http_date(), body.len());
    if !content_type.is_empty() {
        head.push_str(&format!("Content-Type: {content_type}\r\n"));
    }
    for (name, value) in extra_headers {
        head.push_str(&format!("{name}: {value}\r\n"));
    }
    head.push_str("\r\n");
    out.write_all(head.as_bytes())?;
    out.write_all(body)?;
    out.flush()
}

fn json_response(out: &mut dyn Conn, status: u16, value: &Value) -> std::io::Result<()> {
    write_response(out, status, "application/json; charset=utf-8", value.to_string().as_bytes())
}

fn error(out: &mut dyn Conn, status: u16, message: &str) -> std::io::Result<()> {
    json_response(out, status, &json!({"error": message}))
}

/// An error in the protocol of `wire`: Ollama's `{"error": "text"}`, or the OpenAI layer's
/// `{"error": {"message", "type", "param", "code"}}` (types as Ollama's `middleware/openai.go` names them), with a
/// `Retry-After` header where given.
fn wire_error(
    out: &mut dyn Conn,
    wire: Wire,
    status: u16,
    message: &str,
    retry_after: Option<u32>,
) -> std::io::Result<()> {
    let body = match wire {
        Wire::Ollama => json!({"error": message}),
        Wire::OpenAi => {
            let kind = match status {
                404 => "not_found_error",
                400..=499 => "invalid_request_error",
                _ => "api_error",
            };
            json!({"error": {"message": message, "type": kind, "param": null, "code": null}})
        }
    };
    let headers: Vec<(&str, String)> = retry_after.map(|s| ("Retry-After", s.to_string())).into_iter().collect();
    write_response_with(out, status, "application/json; charset=utf-8", &headers, body.to_string().as_bytes())
}

/// Handles one request; returns whether the connection stays usable.
fn handle(emu: &Emulator, req: &Request, out: &mut dyn Conn) -> std::io::Result<bool> {
    emu.stats.lock().map(|mut s| s.requests += 1).ok();
    if let Some(token) = &emu.cli.require_token {
        let expected = format!("Bearer {token}");
        if !req.path.starts_with("/emulator/") && req.header("authorization") != Some(expected.as_str()) {
            emu.stats.lock().map(|mut s| s.unauthorised += 1).ok();
            write_response(out, 401, "", b"")?;
            return Ok(true);
        }
    }
    if emu.cli.host_guard && !req.path.starts_with("/emulator/") && !allowed_host(req.header("host").unwrap_or("")) {
        write_response(out, 403, "", b"")?;
        return Ok(true);
    }
    match (req.method.as_str(), req.path.as_str()) {
        ("GET" | "HEAD", "/") => write_response(out, 200, "text/plain; charset=utf-8", b"Ollama is running")?,
        ("GET", "/api/version") => json_response(out, 200, &json!({"version": emu.cli.ollama_version}))?,
        ("GET", "/api/tags") => {
            let models: Vec<Value> = VISION_MODELS.iter().chain([TEXT_MODEL].iter()).map(|m| model_entry(m)).collect();
            json_response(out, 200, &json!({"models": models}))?
        }
        ("GET", "/api/ps") => {
            let loaded = emu.stats.lock().ok().and_then(|s| s.loaded.clone());
            let models: Vec<Value> = loaded
                .into_iter()
                .map(|(name, ctx)| {
                    let mut m = model_entry(&name);
                    m["expires_at"] = json!(rfc3339(SystemTime::now() + Duration::from_secs(300)));
                    m["size_vram"] = json!(0);
                    m["context_length"] = json!(ctx);
                    m
                })
                .collect();
            json_response(out, 200, &json!({"models": models}))?
        }
        ("POST", "/api/show") => show(req, out)?,
        ("POST", "/api/chat") => return chat(emu, req, out, Wire::Ollama),
        ("POST", "/v1/chat/completions") => return chat(emu, req, out, Wire::OpenAi),
        ("GET", "/v1/models") => {
            let data: Vec<Value> = VISION_MODELS
                .iter()
                .chain([TEXT_MODEL].iter())
                .map(|m| {
                    json!({"id": m, "object": "model", "created": 1_767_348_000u64, "owned_by": "library",
                    "max_model_len": emu.cli.max_model_len})
                })
                .collect();
            json_response(out, 200, &json!({"object": "list", "data": data}))?
        }
        ("POST", "/emulator/fault") => {
            let v: Value = serde_json::from_slice(&req.body).unwrap_or_default();
            let f = v["fault"].as_str().unwrap_or("");
            if FAULTS.contains(&f) {
                if let Ok(mut cur) = emu.fault.lock() {
                    *cur = f.to_string();
                }
                eprintln!("fault set to {f}");
                json_response(out, 200, &json!({"fault": f}))?
            } else {
                error(out, 400, &format!("unknown fault {f:?}"))?
            }
        }
        ("GET", "/emulator/stats") => {
            let s = emu.stats.lock().map_err(|_| std::io::Error::other("poisoned"))?;
            let v = json!({
                "requests": s.requests, "chat_requests": s.chat_requests, "load_requests": s.load_requests,
                "answered": s.answered, "truncated": s.truncated, "last_num_ctx": s.last_num_ctx,
                "last_images": s.last_images, "last_messages": s.last_messages,
                "last_prompt_eval_count": s.last_prompt_eval_count, "unauthorised": s.unauthorised,
                "recent_requests": s.recent_requests,
            });
            drop(s);
            json_response(out, 200, &v)?
        }
        (
            _,
            "/"
            | "/api/version"
            | "/api/tags"
            | "/api/ps"
            | "/api/show"
            | "/api/chat"
            | "/v1/models"
            | "/v1/chat/completions",
        ) => write_response(out, 405, "text/plain", b"405 method not allowed")?,
        _ => write_response(out, 404, "text/plain", b"404 page not found")?,
    }
    Ok(true)
}

/// Ollama's `allowedHostsMiddleware` rule for a loopback-bound server.
fn allowed_host(host: &str) -> bool {
    let name = if host.starts_with('[') {
        host.split(']').next().unwrap_or("").trim_start_matches('[')
    } else {
        host.rsplit_once(':').map(|(h, _)| h).unwrap_or(host)
    };
    let name = name.to_ascii_lowercase();
    if name == "localhost" || [".localhost", ".local", ".internal"].iter().any(|s| name.ends_with(s)) {
        return true;
    }
    match name.parse::<std::net::IpAddr>() {
        Ok(std::net::IpAddr::V4(ip)) => ip.is_loopback() || ip.is_private() || ip.is_unspecified(),
        Ok(std::net::IpAddr::V6(ip)) => ip.is_loopback() || ip.is_unspecified(),
        Err(_) => false,
    }
}

/// (base model, fault) of a requested model name, or `None` for a model this host does not have.
fn resolve_model<'a>(name: &'a str, default_fault: &'a str) -> Option<(&'a str, &'a str)> {
    if VISION_MODELS.contains(&name) || name == TEXT_MODEL {
        return Some((name, default_fault));
    }
    let tag = name.strip_prefix("qwen2.5vl:")?;
    FAULTS.contains(&tag).then_some(("qwen2.5vl:7b", tag))
}

fn model_entry(name: &str) -> Value {
    let vision = name != TEXT_MODEL;
    json!({
        "name": name, "model": name, "modified_at": "2026-01-02T10:00:00.000000000Z", "size": 6_000_000_000u64,
        "digest": format!("{:064x}", name.len() * 7919),
        "details": {"parent_model": "", "format": "gguf", "family": if vision { "qwen25vl" } else { "llama" },
            "families": [if vision { "qwen25vl" } else { "llama" }], "parameter_size": if vision { "8.3B" } else { "3.2B" },
            "quantization_level": "Q4_K_M"}
    })
}

fn show(req: &Request, out: &mut dyn Conn) -> std::io::Result<()> {
    let body: Value = match serde_json::from_slice(&req.body) {
        Ok(v) => v,
        Err(e) => return error(out, 400, &e.to_string()),
    };
    let name = body["model"].as_str().or(body["name"].as_str()).unwrap_or("");
    let Some((base, _)) = resolve_model(name, "none") else {
        return error(out, 404, &format!("model '{name}' not found"));
    };
    let caps: Vec<&str> = if base == TEXT_MODEL { vec!["completion", "tools"] } else { vec!["completion", "vision"] };
    let entry = model_entry(base);
    json_response(
        out,
        200,
        &json!({
            "modelfile": format!("FROM {base}\n"), "parameters": "temperature 0.0001", "template": "{{ .Prompt }}",
            "details": entry["details"], "model_info": {"general.architecture": entry["details"]["family"]},
            "capabilities": caps, "modified_at": entry["modified_at"]
        }),
    )
}

/// Ollama's keep_alive: a duration string (`5m`, `-1m`, `30s`, `1h`) or a number of seconds.
fn parse_keep_alive(v: &Value) -> Result<f64, String> {
    match v {
        Value::Null => Ok(300.0),
        Value::Number(n) => n.as_f64().ok_or_else(|| "invalid keep_alive".to_string()),
        Value::String(s) => {
            let (num, unit) = s.split_at(s.find(|c: char| c.is_ascii_alphabetic()).unwrap_or(s.len()));
            let n: f64 = num.parse().map_err(|_| format!("time: invalid duration \"{s}\""))?;
            let mult = match unit {
                "" | "s" => 1.0,
                "ms" => 0.001,
                "m" => 60.0,
                "h" => 3600.0,
                _ => return Err(format!("time: unknown unit \"{unit}\" in duration \"{s}\"")),
            };
            Ok(n * mult)
        }
        _ => Err("invalid keep_alive".into()),
    }
}

/// Typing rules of `api.Options` (wrong types fail with 500, as `opts.FromMap` does).
fn check_options(options: &Value) -> Result<Option<u64>, String> {
    let Some(map) = options.as_object() else { return Ok(None) };
    let ints = [
        "num_ctx",
        "num_predict",
        "seed",
        "top_k",
        "num_keep",
        "num_batch",
        "num_gpu",
        "main_gpu",
        "num_thread",
        "repeat_last_n",
    ];
    let floats =
        ["temperature", "top_p", "min_p", "typical_p", "repeat_penalty", "presence_penalty", "frequency_penalty"];
    for (k, v) in map {
        if ints.contains(&k.as_str()) && !v.is_number() {
            return Err(format!("option \"{k}\" must be of type integer"));
        }
        if floats.contains(&k.as_str()) && !v.is_number() {
            return Err(format!("option \"{k}\" must be of type float"));
        }
        if k == "stop" && !v.is_array() {
            return Err("option \"stop\" must be of type array".into());
        }
    }
    Ok(map.get("num_ctx").and_then(Value::as_u64))
}

struct ChatInput {
    model: String,
    base: String,
    fault: String,
    stream: bool,
    messages: Vec<(String, String, Vec<Vec<u8>>)>,
    format: Value,
    num_ctx: u64,
    num_predict: Option<i64>,
    keep_alive: f64,
    /// OpenAI `stream_options.include_usage`: a last chunk with the usage before `[DONE]`.
    include_usage: bool,
}

fn parse_chat(emu: &Emulator, body: &[u8]) -> Result<ChatInput, (u16, String)> {
    if body.is_empty() {
        return Err((400, "missing request body".into()));
    }
    let v: Value = serde_json::from_slice(body).map_err(|e| (400, e.to_string()))?;
    let model = v["model"].as_str().unwrap_or("").to_string();
    if model.is_empty() {
        return Err((400, "model is required".into()));
    }
    let current = emu.fault.lock().map(|f| f.clone()).unwrap_or_default();
    let (base, fault) = resolve_model(&model, &current).ok_or_else(|| (404, format!("model '{model}' not found")))?;
    let (base, fault) = (base.to_string(), fault.to_string());
    match &v["think"] {
        Value::Null | Value::Bool(false) => {}
        Value::Bool(true) => return Err((400, format!("\"{model}\" does not support thinking"))),
        Value::String(s) if ["low", "medium", "high", "max"].contains(&s.as_str()) => {
            return Err((400, format!("\"{model}\" does not support thinking")))
        }
        other => return Err((400, format!("invalid think value: {other}"))),
    }
    if v["tools"].as_array().is_some_and(|t| !t.is_empty()) && base != TEXT_MODEL {
        return Err((400, format!("\"{model}\" does not support tools")));
    }
    let format = v["format"].clone();
    match &format {
        Value::Null | Value::Object(_) => {}
        Value::String(s) if s.is_empty() || s == "json" => {}
        other => {
            return Err((500, format!("invalid format: {other}; expected \"json\" or a valid JSON Schema object")))
        }
    }
    let num_ctx_opt = check_options(&v["options"]).map_err(|e| (500, e))?;
    let keep_alive = parse_keep_alive(&v["keep_alive"]).map_err(|e| (400, e))?;
    let stream = v["stream"].as_bool().unwrap_or(true);
    let b64 = base64::engine::general_purpose::STANDARD;
    let mut messages = Vec::new();
    for m in v["messages"].as_array().map(Vec::as_slice).unwrap_or(&[]) {
        let role = m["role"].as_str().unwrap_or("").to_ascii_lowercase();
        if !["system", "user", "assistant", "tool"].contains(&role.as_str()) {
            return Err((400, format!("invalid role: {role:?}")));
        }
        let content = m["content"].as_str().unwrap_or("").to_string();
        let mut images = Vec::new();
        for img in m["images"].as_array().map(Vec::as_slice).unwrap_or(&[]) {
            let text = img.as_str().ok_or((400, "json: cannot unmarshal images into []byte".to_string()))?;
            match b64.decode(text) {
                Ok(bytes) => images.push(bytes),
                Err(e) => {
                    let at = match e {
                        base64::DecodeError::InvalidByte(at, _)
                        | base64::DecodeError::InvalidLastSymbol { offset: at, .. } => at,
                        _ => text.len(),
                    };
                    return Err((400, format!("illegal base64 data at input byte {at}")));
                }
            }
        }
        messages.push((role, content, images));
    }
    // 0.12: OLLAMA_CONTEXT_LENGTH 4096; 0.16+: sized from VRAM, 4096 below 24 GiB (a CPU host).
    let default_ctx = 4096;
    Ok(ChatInput {
        model,
        base,
        fault,
        stream,
        messages,
        format,
        num_ctx: num_ctx_opt.unwrap_or(default_ctx),
        num_predict: v["options"]["num_predict"].as_i64(),
        keep_alive,
        include_usage: false,
    })
}

/// A `/v1/chat/completions` body under the rules of Ollama's OpenAI layer (`middleware/openai.go`): content as a
/// string or parts, images only as `data:` URLs, `response_format` mapped to `format`, `max_tokens` to
/// `num_predict`, `stream` false by default.
fn parse_openai_chat(emu: &Emulator, body: &[u8]) -> Result<ChatInput, (u16, String)> {
    let v: Value = serde_json::from_slice(body).map_err(|e| (400, e.to_string()))?;
    let model = v["model"].as_str().unwrap_or("").to_string();
    let current = emu.fault.lock().map(|f| f.clone()).unwrap_or_default();
    let (base, fault) = resolve_model(&model, &current)
        .ok_or_else(|| (404, format!("model \"{model}\" not found, try pulling it first")))?;
    let (base, fault) = (base.to_string(), fault.to_string());
    let msgs = v["messages"].as_array().map(Vec::as_slice).unwrap_or(&[]);
    if msgs.is_empty() {
        return Err((400, "[] is too short - 'messages'".into()));
    }
    let b64 = base64::engine::general_purpose::STANDARD;
    let mut messages = Vec::new();
    for m in msgs {
        let role = m["role"].as_str().unwrap_or("").to_string();
        if !["system", "user", "assistant", "tool", "developer"].contains(&role.as_str()) {
            return Err((400, format!("invalid role: {role:?}")));
        }
        let (mut text, mut images) = (String::new(), Vec::new());
        match &m["content"] {
            Value::String(t) => text.push_str(t),
            Value::Array(parts) => {
                for part in parts {
                    match part["type"].as_str() {
                        Some("text") => text.push_str(part["text"].as_str().unwrap_or("")),
                        Some("image_url") => {
                            let url = part["image_url"].as_str().or(part["image_url"]["url"].as_str()).unwrap_or("");
                            if url.starts_with("http://") || url.starts_with("https://") {
                                return Err((
                                    400,
                                    "image URLs are not currently supported, please use base64 encoded data instead"
                                        .into(),
                                ));
                            }
                            let data = [
                                "data:image/jpeg;base64,",
                                "data:image/jpg;base64,",
                                "data:image/png;base64,",
                                "data:image/webp;base64,",
                                "data:;base64,",
                            ]
                            .iter()
                            .find_map(|p| url.strip_prefix(p))
                            .ok_or((400, "invalid image input".to_string()))?;
                            images.push(b64.decode(data).map_err(|_| (400, "invalid image input".to_string()))?);
                        }
                        other => return Err((400, format!("invalid message content type: {other:?}"))),
                    }
                }
            }
            Value::Null => {}
            _ => return Err((400, "invalid message content".into())),
        }
        messages.push((role, text, images));
    }
    if base == TEXT_MODEL && messages.iter().any(|m| !m.2.is_empty()) {
        // What vLLM says of images sent to a text-only model (Ollama's own layer would drop them).
        return Err((400, format!("{model} is not a multimodal model")));
    }
    let format = match v["response_format"]["type"].as_str() {
        None | Some("text") => Value::Null,
        Some("json_object") => match &v["response_format"]["schema"] {
            Value::Object(o) => Value::Object(o.clone()),
            _ => json!("json"),
        },
        Some("json_schema") if emu.cli.reject_json_schema => {
            // llama-cpp-python's server: its types know only json_object.
            return Err((
                500,
                "1 validation error for response_format: type 'json_schema' is not one of ['text', 'json_object']"
                    .into(),
            ));
        }
        Some("json_schema") => match &v["response_format"]["json_schema"]["schema"] {
            Value::Object(o) => Value::Object(o.clone()),
            _ => return Err((400, "response_format json_schema has no schema".into())),
        },
        Some(other) => return Err((400, format!("invalid response_format type: {other:?}"))),
    };
    for key in ["temperature", "top_p", "max_tokens", "max_completion_tokens", "seed"] {
        if !v[key].is_null() && !v[key].is_number() {
            return Err((400, format!("invalid {key}: must be a number")));
        }
    }
    let num_predict = v["max_completion_tokens"].as_i64().or(v["max_tokens"].as_i64());
    Ok(ChatInput {
        model,
        base,
        fault,
        stream: v["stream"].as_bool().unwrap_or(false),
        messages,
        format,
        num_ctx: emu.cli.max_model_len,
        num_predict,
        keep_alive: 300.0,
        include_usage: v["stream_options"]["include_usage"].as_bool().unwrap_or(false),
    })
}

fn image_tokens(bytes: &[u8], floor: u64) -> u64 {
    let (w, h) =
        image::load_from_memory(bytes).map(|i| (i.width() as f64, i.height() as f64)).unwrap_or((448.0, 448.0));
    let scale = ((w * h) / (28.0 * 28.0 * 1280.0)).sqrt().max(1.0);
    let t = (((w / scale) / 28.0).round().max(1.0) * ((h / scale) / 28.0).round().max(1.0)) as u64;
    t.max(floor) + 8
}

fn chat(emu: &Emulator, req: &Request, out: &mut dyn Conn, wire: Wire) -> std::io::Result<bool> {
    let started = Instant::now();
    let parsed = match wire {
        Wire::Ollama => parse_chat(emu, &req.body),
        Wire::OpenAi => parse_openai_chat(emu, &req.body),
    };
    let mut input = match parsed {
        Ok(i) => i,
        Err((status, message)) => {
            wire_error(out, wire, status, &message, None)?;
            return Ok(true);
        }
    };
    let version_head = !emu.cli.ollama_version.starts_with("0.12");
    // Loading: a different model or num_ctx reloads.
    let reload =
        emu.stats.lock().map(|s| s.loaded.as_ref() != Some(&(input.base.clone(), input.num_ctx))).unwrap_or(true);
    let load_ns: u64 = if reload { 41_000_000 } else { 0 };
    if input.messages.is_empty() {
        if let Ok(mut s) = emu.stats.lock() {
            s.load_requests += 1;
            s.loaded = (input.keep_alive != 0.0).then(|| (input.base.clone(), input.num_ctx));
        }
        let reason = if input.keep_alive == 0.0 { "unload" } else { "load" };
        let mut done = json!({"model": input.model, "created_at": rfc3339(SystemTime::now()),
            "message": {"role": "assistant", "content": ""}, "done": true, "done_reason": reason});
        add_metrics(&mut done, started, load_ns, 0, 0, 0, 0);
        return send_single_or_stream(out, input.stream, &[], done);
    }
    // Context: Ollama 0.12 drops the oldest non-system messages (768 tokens per image in its count) until the prompt
    // fits, without an error; 0.30+ never truncates media prompts.
    let floor = if version_head { 1024 } else { 0 };
    let count = |msgs: &[(String, String, Vec<Vec<u8>>)], per_image: Option<u64>| -> u64 {
        msgs.iter()
            .map(|(_, c, imgs)| {
                (c.len() as u64).div_ceil(4)
                    + imgs.iter().map(|i| per_image.unwrap_or_else(|| image_tokens(i, floor))).sum::<u64>()
            })
            .sum()
    };
    let mut truncated = false;
    if !version_head && wire == Wire::Ollama {
        while count(&input.messages, Some(768)) > input.num_ctx {
            let Some(pos) = input.messages.iter().position(|m| m.0 != "system") else { break };
            if pos + 1 == input.messages.len() {
                break;
            }
            input.messages.remove(pos);
            truncated = true;
        }
    }
    let prompt_eval_count = count(&input.messages, None);
    if wire == Wire::OpenAi && prompt_eval_count > input.num_ctx {
        let message = format!(
            "This model's maximum context length is {} tokens. However, you requested {prompt_eval_count} tokens in \
             the messages. Please reduce the length of the messages.",
            input.num_ctx
        );
        wire_error(out, wire, 400, &message, None)?;
        return Ok(true);
    }
    if let Ok(mut s) = emu.stats.lock() {
        s.chat_requests += 1;
        s.truncated += u64::from(truncated);
        s.last_num_ctx = Some(input.num_ctx);
        s.last_images = input.messages.iter().map(|m| m.2.len()).sum();
        s.last_messages = input.messages.len();
        s.last_prompt_eval_count = prompt_eval_count;
        s.loaded = Some((input.base.clone(), input.num_ctx));
        if let Some(last) = input.messages.iter().rev().find(|m| m.0 == "user") {
            if s.recent_requests.len() == RECENT_REQUESTS {
                s.recent_requests.pop_front();
            }
            s.recent_requests.push_back(last.1.clone());
        }
    }
    let fault = input.fault.as_str();
    match fault {
        "busy" => {
            wire_error(out, wire, 503, "server busy, please try again.  maximum pending requests exceeded", None)?;
            return Ok(true);
        }
        "retry-after" => {
            wire_error(out, wire, 503, "server busy, please try again.  maximum pending requests exceeded", Some(2))?;
            return Ok(true);
        }
        "rate-limit" => {
            wire_error(out, wire, 429, "rate limit reached for requests; please retry after 1 s", Some(1))?;
            return Ok(true);
        }
        "crash" => {
            wire_error(out, wire, 500, "model runner has unexpectedly stopped, this may be due to resource limitations or an internal error, check ollama server logs for details", None)?;
            return Ok(true);
        }
        "huge-error" => {
            wire_error(out, wire, 500, &format!("model runner failed: {}", "ø".repeat(32_500)), None)?;
            return Ok(true);
        }
        "endless-line" | "endless-stream" | "drip" => return endless(emu, out, &input, fault, wire),
        "hang" => loop {
            std::thread::sleep(Duration::from_secs(3600));
        },
        "drop-before-response" => {
            out.drop_now();
            return Ok(false);
        }
        "slow-first-byte" => std::thread::sleep(Duration::from_secs_f64(emu.cli.delay_first_byte)),
        _ => {}
    }
    let repair = input.messages.iter().any(|m| m.0 == "assistant");
    let mut content = answer(&input, fault, repair);
    let mut done_reason = "stop";
    if let Some(cap) = input.num_predict.filter(|n| *n > 0) {
        let max_chars = cap as usize * 4;
        if content.len() > max_chars {
            content = content.chars().take(max_chars).collect();
            done_reason = "length";
        }
    }
    let eval_count = (content.len() as u64).div_ceil(4);
    // Ollama streams a token or two per line; the huge answer comes in bigger pieces so that it takes no longer.
    let piece = if fault == "huge-answer" { 4096 } else { 12 };
    let chunks: Vec<String> = content.chars().collect::<Vec<_>>().chunks(piece).map(|c| c.iter().collect()).collect();
    emu.stats.lock().map(|mut s| s.answered += 1).ok();
    if wire == Wire::OpenAi {
        return openai_answer(emu, out, &input, fault, &chunks, &content, done_reason, (prompt_eval_count, eval_count));
    }
    let mut done = json!({"model": input.model, "created_at": rfc3339(SystemTime::now()),
        "message": {"role": "assistant", "content": ""}, "done": true, "done_reason": done_reason});
    add_metrics(&mut done, started, load_ns, prompt_eval_count, 2_900_000, eval_count, 1_100_000);
    if !input.stream {
        done["message"]["content"] = json!(content);
        json_response(out, 200, &done)?;
        return Ok(true);
    }
    // Streaming: headers go out with the first chunk; chunked transfer encoding, one JSON object per line.
    write_stream_head(out, Wire::Ollama)?;
    let interval = Duration::from_secs_f64(if fault == "stall" { emu.cli.stall } else { emu.cli.chunk_interval });
    for (i, piece) in chunks.iter().enumerate() {
        if i > 0 {
            std::thread::sleep(interval);
        }
        let line = json!({"model": input.model, "created_at": rfc3339(SystemTime::now()),
            "message": {"role": "assistant", "content": piece}, "done": false});
        write_chunk(out, format!("{line}\n").as_bytes())?;
        if i == 0 {
            match fault {
                "error-after-200" => {
                    write_chunk(out, b"{\"error\":\"model runner has unexpectedly stopped, this may be due to resource limitations or an internal error, check ollama server logs for details\"}\n")?;
                    write_chunk(out, b"")?;
                    return Ok(true);
                }
                "drop-mid-stream" => {
                    out.drop_now();
                    return Ok(false);
                }
                "malformed-stream" => write_chunk(out, b"{\"model\": \"qwen2.5vl\", \"message\": {\"content\": \n")?,
                _ => {}
            }
        }
    }
    write_chunk(out, format!("{done}\n").as_bytes())?;
    write_chunk(out, b"")?;
    Ok(true)
}

/// The answer on `/v1/chat/completions`: one `chat.completion` object, or server-sent events of
/// `chat.completion.chunk` (the role first, a piece of the content each, the finish reason, the usage when asked
/// for) and `data: [DONE]`, with the faults of the stream in the same places as on the native API.
#[allow(clippy::too_many_arguments)]
fn openai_answer(
    emu: &Emulator,
    out: &mut dyn Conn,
    input: &ChatInput,
    fault: &str,
    chunks: &[String],
    content: &str,
    finish_reason: &str,
    (prompt_tokens, completion_tokens): (u64, u64),
) -> std::io::Result<bool> {
    let created = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default().as_secs();
    let id = format!("chatcmpl-{}", created % 1000 + prompt_tokens);
    let usage = json!({"prompt_tokens": prompt_tokens, "completion_tokens": completion_tokens,
        "total_tokens": prompt_tokens + completion_tokens});
    if !input.stream {
        let v = json!({"id": id, "object": "chat.completion", "created": created, "model": input.model,
            "system_fingerprint": "fp_ollama", "choices": [{"index": 0, "message": {"role": "assistant",
            "content": content}, "finish_reason": finish_reason}], "usage": usage});
        json_response(out, 200, &v)?;
        return Ok(true);
    }
    let chunk = |delta: Value, finish: Value| {
        let v = json!({"id": id, "object": "chat.completion.chunk", "created": created, "model": input.model,
            "system_fingerprint": "fp_ollama", "choices": [{"index": 0, "delta": delta, "finish_reason": finish}]});
        format!("data: {v}\n\n")
    };
    write_stream_head(out, Wire::OpenAi)?;
    let interval = Duration::from_secs_f64(if fault == "stall" { emu.cli.stall } else { emu.cli.chunk_interval });
    for (i, piece) in chunks.iter().enumerate() {
        if i > 0 {
            std::thread::sleep(interval);
        }
        let delta = if i == 0 { json!({"role": "assistant", "content": piece}) } else { json!({"content": piece}) };
        write_chunk(out, chunk(delta, Value::Null).as_bytes())?;
        if i == 0 {
            match fault {
                "error-after-200" => {
                    write_chunk(out, b"data: {\"error\":{\"message\":\"model runner has unexpectedly stopped, this may be due to resource limitations or an internal error, check ollama server logs for details\",\"type\":\"api_error\",\"param\":null,\"code\":null}}\n\n")?;
                    write_chunk(out, b"")?;
                    return Ok(true);
                }
                "drop-mid-stream" => {
                    out.drop_now();
                    return Ok(false);
                }
                "malformed-stream" => write_chunk(out, b"data: {\"id\": \"chatcmpl-1\", \"choices\": [\n\n")?,
                _ => {}
            }
        }
    }
    write_chunk(out, chunk(json!({}), json!(finish_reason)).as_bytes())?;
    if input.include_usage {
        let v = json!({"id": id, "object": "chat.completion.chunk", "created": created, "model": input.model,
            "system_fingerprint": "fp_ollama", "choices": [], "usage": usage});
        write_chunk(out, format!("data: {v}\n\n").as_bytes())?;
    }
    write_chunk(out, b"data: [DONE]\n\n")?;
    write_chunk(out, b"")?;
    Ok(true)
}

/// A 200 stream that never ends, until the client goes away: one line that never ends, or valid lines that never
/// say `done`.
fn endless(emu: &Emulator, out: &mut dyn Conn, input: &ChatInput, fault: &str, wire: Wire) -> std::io::Result<bool> {
    write_stream_head(out, wire)?;
    let as_wire = |line: Value| match wire {
        Wire::Ollama => format!("{line}\n"),
        Wire::OpenAi => {
            let content = line["message"]["content"].clone();
            let chunk = json!({"id": "chatcmpl-0", "object": "chat.completion.chunk", "model": input.model,
                "choices": [{"index": 0, "delta": {"content": content}, "finish_reason": null}]});
            format!("data: {chunk}\n\n")
        }
    };
    if fault == "drip" {
        let line = json!({"model": input.model, "message": {"role": "assistant", "content": "x"}, "done": false});
        for byte in as_wire(line).bytes().cycle() {
            if write_chunk(out, &[byte]).is_err() {
                return Ok(false);
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    let data = if fault == "endless-line" {
        vec![b'a'; 64 * 1024]
    } else {
        let line = json!({"model": input.model, "created_at": rfc3339(SystemTime::now()),
            "message": {"role": "assistant", "content": "z".repeat(8 * 1024)}, "done": false});
        as_wire(line).into_bytes()
    };
    let interval = Duration::from_secs_f64(emu.cli.chunk_interval);
    loop {
        if write_chunk(out, &data).is_err() {
            return Ok(false);
        }
        std::thread::sleep(interval);
    }
}

/// The headers of a streamed 200 in chunked transfer encoding: NDJSON on the native API, server-sent events on the
/// OpenAI one, as Ollama sends them.
fn write_stream_head(out: &mut dyn Conn, wire: Wire) -> std::io::Result<()> {
    let content_type = match wire {
        Wire::Ollama => "application/x-ndjson",
        Wire::OpenAi => "text/event-stream",
    };
    out.write_all(
        format!(
            "HTTP/1.1 200 OK\r\nContent-Type: {content_type}\r\nDate: {}\r\nTransfer-Encoding: chunked\r\n\r\n",
            http_date()
        )
        .as_bytes(),
    )
}

fn write_chunk(out: &mut dyn Conn, data: &[u8]) -> std::io::Result<()> {
    out.write_all(format!("{:x}\r\n", data.len()).as_bytes())?;
    out.write_all(data)?;
    out.write_all(b"\r\n")?;
    out.flush()
}

fn send_single_or_stream(out: &mut dyn Conn, stream: bool, _chunks: &[String], done: Value) -> std::io::Result<bool> {
    if stream {
        let line = format!("{done}\n");
        write_stream_head(out, Wire::Ollama)?;
        write_chunk(out, line.as_bytes())?;
        write_chunk(out, b"")?;
    } else {
        json_response(out, 200, &done)?;
    }
    Ok(true)
}

/// Metrics in nanoseconds; zero values are left out, as Ollama's `omitempty` does.
fn add_metrics(
    v: &mut Value,
    started: Instant,
    load_ns: u64,
    prompt_count: u64,
    prompt_ns: u64,
    eval_count: u64,
    eval_ns: u64,
) {
    let total = started.elapsed().as_nanos() as u64 + load_ns + prompt_ns + eval_ns;
    for (k, x) in [
        ("total_duration", total),
        ("load_duration", load_ns),
        ("prompt_eval_count", prompt_count),
        ("prompt_eval_duration", if prompt_count > 0 { prompt_ns } else { 0 }),
        ("eval_count", eval_count),
        ("eval_duration", if eval_count > 0 { eval_ns } else { 0 }),
    ] {
        if x != 0 {
            v[k] = json!(x);
        }
    }
}

/// The answer text under the emulator's rule (see the module docs).
fn answer(input: &ChatInput, fault: &str, repair: bool) -> String {
    let text = valid_answer(input, fault, repair);
    if fault != "huge-answer" {
        return text;
    }
    let Ok(Value::Object(mut objects)) = serde_json::from_str::<Value>(&text) else { return text };
    for value in objects.values_mut() {
        let reason = value["reason"].as_str().unwrap_or("").to_string();
        value["reason"] = json!(format!("{reason} {}", "ü".repeat(20_000)));
    }
    Value::Object(objects).to_string()
}

fn valid_answer(input: &ChatInput, fault: &str, repair: bool) -> String {
    match fault {
        "malformed-json" => return "{\"robot_arm\": {\"status\": \"norm".into(),
        "schema-violation" => return "{\"robot_arm\": {\"status\": \"broken\", \"sub_failure\": 7}}".into(),
        "invalid-once" if !repair => return "I think the robot is fine.".into(),
        _ => {}
    }
    let schema = match &input.format {
        Value::Object(o) => o.clone(),
        Value::String(s) if s == "json" => Map::new(),
        _ => return "The image shows a robot cell.".into(),
    };
    let vision = input.base != TEXT_MODEL;
    let chosen = if vision { nearest_reference(&input.messages) } else { None };
    let required: Vec<String> = schema
        .get("required")
        .and_then(Value::as_array)
        .map(|r| r.iter().filter_map(|x| x.as_str().map(str::to_string)).collect())
        .unwrap_or_default();
    let mut out = Map::new();
    for name in &required {
        // A property that is not a failure object (a check's `{"ok": boolean}`): the type's plain value.
        let plain = match schema["properties"][name.as_str()]["type"].as_str() {
            Some("boolean") => Some(json!(vision)),
            Some("string") => Some(json!("")),
            Some("integer" | "number") => Some(json!(0)),
            _ => None,
        };
        if let Some(value) = plain {
            out.insert(name.clone(), value);
            continue;
        }
        let filled = chosen.as_ref().and_then(|gt| gt.get(name)).cloned();
        let value = filled.unwrap_or_else(|| {
            let sub_enum = &schema["properties"][name.as_str()]["properties"]["sub_failure"]["enum"];
            let (status, reason) = if vision {
                ("unknown", "no reference example to compare the window with")
            } else {
                ("normal", "looks fine")
            };
            let sub = match sub_enum.as_array() {
                Some(opts) if opts.iter().any(|o| o == status) => status.to_string(),
                Some(opts) => opts.first().and_then(Value::as_str).unwrap_or("").to_string(),
                None => {
                    if vision {
                        "unknown".into()
                    } else {
                        "none".into()
                    }
                }
            };
            json!({"status": status, "sub_failure": sub, "reason": reason})
        });
        out.insert(name.clone(), value);
    }
    if required.is_empty() {
        if let Some(gt) = chosen {
            return Value::Object(gt).to_string();
        }
    }
    Value::Object(out).to_string()
}

/// The ground truth of the reference whose image is nearest to the last image (the live window).
fn nearest_reference(messages: &[(String, String, Vec<Vec<u8>>)]) -> Option<Map<String, Value>> {
    let (query_pos, query) = messages.iter().enumerate().rev().find_map(|(i, m)| m.2.last().map(|img| (i, img)))?;
    let q = thumb(query)?;
    let mut best: Option<(f64, Map<String, Value>)> = None;
    for (_, text, images) in &messages[..query_pos] {
        let (Some(img), Some(start)) = (images.first(), text.find('{')) else { continue };
        let Ok(Value::Object(gt)) = serde_json::from_str::<Value>(text[start..].trim()) else { continue };
        let Some(r) = thumb(img) else { continue };
        let d: f64 = q.iter().zip(&r).map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs()).sum();
        if best.as_ref().is_none_or(|(bd, _)| d < *bd) {
            best = Some((d, gt));
        }
    }
    best.map(|(_, gt)| gt)
}

fn thumb(bytes: &[u8]) -> Option<Vec<u8>> {
    let img = image::load_from_memory(bytes).ok()?;
    Some(image::imageops::resize(&img.to_rgb8(), 16, 16, image::imageops::FilterType::Triangle).into_raw())
}

/// RFC 3339 with nanoseconds, UTC, as Go's `time.RFC3339Nano`.
fn rfc3339(t: SystemTime) -> String {
    let d = t.duration_since(UNIX_EPOCH).unwrap_or_default();
    let (y, mo, day, h, mi, s) = failrag_ipc::clock::civil_utc(d.as_secs());
    format!("{y:04}-{mo:02}-{day:02}T{h:02}:{mi:02}:{s:02}.{:09}Z", d.subsec_nanos())
}

fn http_date() -> String {
    let secs = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default().as_secs();
    let (y, mo, d, h, mi, s) = failrag_ipc::clock::civil_utc(secs);
    let wd = ["Thu", "Fri", "Sat", "Sun", "Mon", "Tue", "Wed"][((secs / 86400) % 7) as usize];
    let mon = ["Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec"][(mo - 1) as usize];
    format!("{wd}, {d:02} {mon} {y} {h:02}:{mi:02}:{s:02} GMT")
}
