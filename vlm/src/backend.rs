//! The seam between the VLM stage and a VLM server's protocol: [`VlmBackend`], and the protocol-neutral types that
//! cross it (the chat's messages, the generation settings, the answer, the stream's events, the errors).
//!
//! Everything above the seam — the deadline of a window, the one repair of an invalid answer, the circuit breaker
//! ([`crate::host`]), the two revisions and the verdict's `vlm` states — is shared by every protocol. Below it, a
//! protocol is one file: how a chat becomes a request body, how the stream is read, how a model is checked and warmed
//! up ([`crate::ollama`] for Ollama's native API).

use crate::budget::ContextBudget;
use std::time::{Duration, Instant};

/// Timeouts of one host.
#[derive(Debug, Clone, Copy)]
pub struct Timeouts {
    pub connect: Duration,
    /// From sending the request to the response headers (Ollama's first chunk).
    pub first_byte: Duration,
    /// Between two streamed chunks.
    pub between_chunks: Duration,
    /// For the metadata requests of a probe, which answer at once on a healthy host.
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
    /// 5xx other than 503.
    #[error("the VLM host failed the request: HTTP {status}: {message}")]
    Server { status: u16, message: String },
    /// 429 (rate limit) or 503 (busy, overloaded): the host asks to come back, after `retry_after` where it says.
    #[error("the VLM host is busy: HTTP {status}: {message}{}", retry_after.map(|d| format!(" (retry after {:.0} s)", d.as_secs_f64())).unwrap_or_default())]
    Busy { status: u16, message: String, retry_after: Option<Duration> },
    /// An error in the stream after a 200, or a stream that ended without its last chunk.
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
            Self::Server { .. } | Self::Busy { .. } | Self::Stream(_) => S::ServerError,
        }
    }
}

/// One message of a chat.
#[derive(Debug, Clone)]
pub struct ChatMessage {
    pub role: &'static str,
    pub content: String,
    /// Raw image file bytes (JPEG); each protocol encodes them as it needs.
    pub images: Vec<Vec<u8>>,
}

/// How the answer is generated, whatever the protocol.
#[derive(Debug, Clone)]
pub struct Generation {
    pub temperature: f32,
    /// Most tokens of the answer (Ollama's `num_predict`).
    pub max_tokens: u32,
    pub seed: u64,
}

/// One streamed chat: the window's messages, the answer constrained to `schema`.
#[derive(Debug, Clone, Copy)]
pub struct ChatRequest<'a> {
    pub model: &'a str,
    pub messages: &'a [ChatMessage],
    /// The JSON Schema the answer must follow (the answer template's).
    pub schema: &'a serde_json::Value,
    pub generation: &'a Generation,
    /// The context window the chat needs, in tokens (what the host's probe sized; 0 = the server's own).
    pub context_tokens: u32,
}

/// A finished chat answer, with the server's counts and timing where it gives them.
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
    /// The response headers arrived.
    FirstByte,
    /// Another chunk arrived.
    Chunk,
    Done(Result<ChatAnswer, VlmError>),
}

/// What a probe learned of the server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerInfo {
    /// The server's version as it reports it.
    pub version: String,
    /// The most tokens the server takes in one request, where it says (vLLM's `max_model_len`).
    pub context_limit: Option<u32>,
}

/// A 16 × 16 grey JPEG (220 bytes) for the requests that check a host: a server that takes no images refuses it,
/// one that does reads it in a few tokens.
pub const PROBE_IMAGE: &[u8] = include_bytes!("probe.jpg");

/// Largest streamed line; a chat chunk is a few hundred bytes. Enforced while the line is read.
pub const MAX_LINE_BYTES: usize = 1 << 20;
/// Largest whole answer (the filled template is a few KB); a host that streams without end is cut off here, not
/// only at the deadline.
pub const MAX_ANSWER_BYTES: usize = 1 << 20;

/// A VLM server's protocol. Implementations are cheap to share (`Arc`): the host monitor probes through one while
/// each camera's calls run on threads of their own.
pub trait VlmBackend: Send + Sync {
    /// The protocol's name as the config spells it (`ollama`, `openai`).
    fn protocol(&self) -> &'static str;
    /// The server's base URL, for logs.
    fn base_url(&self) -> &str;
    fn timeouts(&self) -> Timeouts;
    /// Checks that the server answers and that `model` is there and can see images (`Unsuitable` otherwise).
    fn probe(&self, model: &str) -> Result<ServerInfo, VlmError>;
    /// The context window the chats of `budget` need on this server, in tokens.
    fn context_for(&self, budget: &ContextBudget, server: &ServerInfo) -> u32;
    /// Loads `model` with that context, so that the first window does not pay the load.
    fn warm_up(&self, model: &str, context_tokens: u32) -> Result<(), VlmError>;
    /// The request body of one streamed chat, in the protocol's form. The same request gives the same bytes (the
    /// evaluation caches answers by them).
    fn chat_body(&self, request: &ChatRequest<'_>) -> Vec<u8>;
    /// Sends a body made by [`chat_body`](Self::chat_body), streamed, until `deadline`. Calls `events` for the first
    /// byte and each chunk; returns the whole answer. Runs on a thread of its own (the agent's VLM stage) so that
    /// the caller can enforce the idle limit between chunks.
    fn chat_stream(&self, body: &[u8], deadline: Instant, events: &dyn Fn(ChatEvent)) -> Result<ChatAnswer, VlmError>;
}
