//! Ollama's native API (`/api/version`, `/api/show`, `/api/chat`) behind the [`VlmBackend`] seam, with the timeouts
//! the protocol calls for: a short connect timeout, a long first-byte allowance (Ollama sends no byte until
//! queueing, model load and image prefill are done), and an idle limit between streamed chunks. Everything of the
//! protocol is private to this file: the request body (images as plain base64, the schema as `format`, `num_ctx`,
//! `keep_alive`), the NDJSON stream and its `done` line, the `vision` capability.

use crate::backend::{
    ChatAnswer, ChatEvent, ChatRequest, ServerInfo, Timeouts, VlmBackend, VlmError, MAX_ANSWER_BYTES, MAX_LINE_BYTES,
};
use crate::budget::ContextBudget;
use crate::http::{io_error, read_json, read_line_bounded, response_error, transport_error};
use crate::http::{HttpClient, SetupError};
use crate::secret::Secret;
use base64::Engine;
use serde::Deserialize;
use serde_json::Value;
use std::io::BufReader;
use std::time::Instant;

/// What `/api/show` says about a model.
#[derive(Debug, Clone, Default, Deserialize)]
struct ModelShow {
    /// Absent on servers older than the capabilities field.
    #[serde(default)]
    capabilities: Option<Vec<String>>,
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
pub struct OllamaBackend {
    http: HttpClient,
    /// How long Ollama keeps the model loaded after a request (`keep_alive`).
    keep_alive: String,
}

impl OllamaBackend {
    /// `url` is `http(s)://host[:port][/path]`, or `host[:port]` (then http, port 11434 as Ollama's own default).
    /// `ca_pem`: extra trusted certificates (PEM) for an HTTPS proxy with a plant-internal CA.
    pub fn new(
        url: &str,
        token: Option<Secret>,
        timeouts: Timeouts,
        ca_pem: Option<&[u8]>,
        keep_alive: String,
    ) -> Result<Self, SetupError> {
        Ok(Self { http: HttpClient::new(url, 11434, token, timeouts, ca_pem)?, keep_alive })
    }

    /// Whether requests carry a bearer token.
    pub fn has_token(&self) -> bool {
        self.http.has_token()
    }

    /// `GET /api/version`.
    fn version(&self) -> Result<String, VlmError> {
        let value = read_json(self.http.get_metadata("/api/version")?)?;
        value["version"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| VlmError::Stream("/api/version has no version".into()))
    }

    /// `POST /api/show` for `model`.
    fn show(&self, model: &str) -> Result<ModelShow, VlmError> {
        let body = serde_json::json!({"model": model}).to_string();
        let req = self.http.authorised(self.http.agent.post(format!("{}/api/show", self.http.base)));
        let resp = req
            .config()
            .timeout_global(Some(self.http.timeouts.metadata))
            .build()
            .content_type("application/json")
            .send(body.as_bytes())
            .map_err(transport_error)?;
        serde_json::from_value(read_json(resp)?).map_err(|e| VlmError::Stream(format!("/api/show answer: {e}")))
    }
}

impl VlmBackend for OllamaBackend {
    fn protocol(&self) -> &'static str {
        "ollama"
    }

    fn base_url(&self) -> &str {
        &self.http.base
    }

    fn timeouts(&self) -> Timeouts {
        self.http.timeouts
    }

    /// `/api/version`, then `/api/show`: the model must have the `vision` capability where the server reports
    /// capabilities (older servers do not; then a warning, and the first refusal of an image opens the circuit).
    fn probe(&self, model: &str) -> Result<ServerInfo, VlmError> {
        let version = self.version()?;
        let show = self.show(model)?;
        match &show.capabilities {
            Some(caps) if !caps.iter().any(|c| c == "vision") => {
                return Err(VlmError::Unsuitable(format!(
                    "model {model} on {} cannot see images (capabilities: {}); pull a vision model such as \
                     qwen2.5vl:7b",
                    self.http.base,
                    caps.join(", ")
                )));
            }
            Some(_) => {}
            None => tracing::warn!(model, version = %version,
                "the VLM host does not report model capabilities; cannot check that the model sees images"),
        }
        Ok(ServerInfo { version, context_limit: None })
    }

    /// `num_ctx` from the budget and the server's version (image tokens grew in Ollama 0.30).
    fn context_for(&self, budget: &ContextBudget, server: &ServerInfo) -> u32 {
        budget.num_ctx(&server.version)
    }

    /// A chat without messages loads `model` with `num_ctx`, so that the first window does not pay the load.
    fn warm_up(&self, model: &str, context_tokens: u32) -> Result<(), VlmError> {
        let body = serde_json::json!({
            "model": model, "messages": [], "stream": false, "keep_alive": self.keep_alive,
            "options": {"num_ctx": context_tokens}
        })
        .to_string();
        let value = read_json(self.http.post_json("/api/chat", body.as_bytes())?)?;
        let done_reason = value["done_reason"].as_str().unwrap_or("");
        if done_reason != "load" {
            tracing::debug!(done_reason, "warm-up answered without done_reason load");
        }
        Ok(())
    }

    /// The `/api/chat` body: images as standard base64 without a data-URI prefix, the schema as `format`.
    fn chat_body(&self, request: &ChatRequest<'_>) -> Vec<u8> {
        let b64 = base64::engine::general_purpose::STANDARD;
        let messages: Vec<Value> = request
            .messages
            .iter()
            .map(|m| {
                let mut v = serde_json::json!({"role": m.role, "content": m.content});
                if !m.images.is_empty() {
                    v["images"] = m.images.iter().map(|i| Value::String(b64.encode(i))).collect();
                }
                v
            })
            .collect();
        let g = request.generation;
        serde_json::json!({
            "model": request.model,
            "messages": messages,
            "stream": true,
            "format": request.schema,
            "keep_alive": self.keep_alive,
            "options": {
                "temperature": g.temperature,
                "num_ctx": request.context_tokens,
                "num_predict": g.max_tokens,
                "seed": g.seed
            }
        })
        .to_string()
        .into_bytes()
    }

    /// `POST /api/chat`, streamed, until `deadline`. Calls `events` for the first byte and each chunk; returns the
    /// whole answer. Runs on a thread of its own (see the agent's VLM stage) so that the caller can enforce the idle
    /// limit between chunks, which ureq's timeouts cannot express.
    fn chat_stream(
        &self,
        request_body: &[u8],
        deadline: Instant,
        events: &dyn Fn(ChatEvent),
    ) -> Result<ChatAnswer, VlmError> {
        let resp = self.http.post_streamed("/api/chat", request_body, "application/x-ndjson", deadline)?;
        events(ChatEvent::FirstByte);
        if resp.status().as_u16() != 200 {
            return Err(response_error(resp));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{ChatMessage, Generation};
    use std::time::Duration;

    #[test]
    fn images_are_plain_standard_base64_and_the_generation_goes_into_options() {
        let timeouts = Timeouts {
            connect: Duration::from_secs(1),
            first_byte: Duration::from_secs(1),
            between_chunks: Duration::from_secs(1),
            metadata: Duration::from_secs(1),
        };
        let ollama = OllamaBackend::new("gpu-box", None, timeouts, None, "30m".into()).expect("client");
        let m = ChatMessage { role: "user", content: "look".into(), images: vec![vec![0xff, 0xd8, 0xff, 0x00]] };
        let generation = Generation { temperature: 0.0, max_tokens: 512, seed: 0 };
        let request = ChatRequest {
            model: "qwen2.5vl:7b",
            messages: &[m],
            schema: &serde_json::json!({}),
            generation: &generation,
            context_tokens: 8192,
        };
        let body: Value = serde_json::from_slice(&ollama.chat_body(&request)).expect("json");
        assert_eq!(body["messages"][0]["images"][0], "/9j/AA==");
        assert_eq!(body["stream"], true);
        assert_eq!(body["keep_alive"], "30m");
        assert_eq!(body["options"]["num_ctx"], 8192);
        assert_eq!(body["options"]["num_predict"], 512);
        assert_eq!(body["options"]["temperature"], 0.0);
        assert_eq!(ollama.base_url(), "http://gpu-box:11434");
    }
}
