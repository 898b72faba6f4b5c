//! The OpenAI chat-completions protocol (`GET /v1/models`, `POST /v1/chat/completions`) behind the [`VlmBackend`]
//! seam: what vLLM, llama.cpp's server, SGLang, LM Studio and hosted gateways speak. Everything of the protocol is
//! private to this file: content parts with images as `data:` URLs, the answer constrained by `response_format`, the
//! server-sent-events stream and its `[DONE]`, the error objects (whose `code` is a string on OpenAI and an integer
//! on vLLM and llama.cpp), the model list.
//!
//! Two things a server does not say up front are learned by asking, once per probe:
//! - whether it takes `response_format: {"type": "json_schema"}` (llama-cpp-python answers 500; TGI 422): the
//!   warm-up asks with `json_schema` and, when that is refused, with `json_object` and the schema beside it, which
//!   such servers understand; the system prompt carries the schema in any case;
//! - whether the model takes images, where `/v1/models` does not tell (vLLM does not): the warm-up sends a 16 × 16
//!   image, so a text-only model is refused at the probe, and a refusal of an image in a window's call opens the
//!   circuit with that reason.

use crate::backend::{
    ChatAnswer, ChatEvent, ChatRequest, ServerInfo, Timeouts, VlmBackend, VlmError, MAX_ANSWER_BYTES, MAX_LINE_BYTES,
    PROBE_IMAGE,
};
use crate::budget::ContextBudget;
use crate::http::{io_error, read_json, read_line_bounded, response_error};
use crate::http::{HttpClient, SetupError};
use crate::secret::Secret;
use base64::Engine;
use serde_json::{json, Value};
use std::io::BufReader;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// A client of one OpenAI-compatible host.
pub struct OpenAiBackend {
    http: HttpClient,
    /// Set when the server refused `json_schema` and took `json_object` with the schema (learned at the warm-up).
    json_object_fallback: AtomicBool,
}

/// How the answer is constrained in a request body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Constraint {
    /// `{"type": "json_schema", "json_schema": {"name", "schema", "strict"}}` (OpenAI, vLLM, llama-server, SGLang).
    JsonSchema,
    /// `{"type": "json_object", "schema": …}` (llama-cpp-python; others take it as plain JSON mode).
    JsonObject,
}

impl OpenAiBackend {
    /// `url` is `http(s)://host[:port][/path]` without the `/v1` (a trailing `/v1` is taken off), or `host[:port]`
    /// (then http, port 8000 as vLLM's default). `ca_pem`: extra trusted certificates (PEM).
    pub fn new(
        url: &str,
        token: Option<Secret>,
        timeouts: Timeouts,
        ca_pem: Option<&[u8]>,
    ) -> Result<Self, SetupError> {
        let trimmed = url.trim().trim_end_matches('/');
        let without_v1 = trimmed.strip_suffix("/v1").unwrap_or(trimmed);
        Ok(Self {
            http: HttpClient::new(without_v1, 8000, token, timeouts, ca_pem)?,
            json_object_fallback: AtomicBool::new(false),
        })
    }

    pub fn has_token(&self) -> bool {
        self.http.has_token()
    }

    /// Whether the server refused `json_schema` at the last warm-up, so that answers are asked as `json_object`.
    pub fn uses_json_object_fallback(&self) -> bool {
        self.json_object_fallback.load(Ordering::Relaxed)
    }

    fn constraint(&self) -> Constraint {
        if self.uses_json_object_fallback() {
            Constraint::JsonObject
        } else {
            Constraint::JsonSchema
        }
    }

    /// `GET /v1/models`.
    fn models(&self) -> Result<Value, VlmError> {
        read_json(self.http.get_metadata("/v1/models")?)
    }

    /// One small constrained request, not streamed: the warm-up and `vlm check`'s timed request.
    fn tiny_request(&self, model: &str, constraint: Constraint) -> Result<ChatAnswer, VlmError> {
        let schema = json!({"type": "object", "properties": {"ok": {"type": "boolean"}}, "required": ["ok"],
            "additionalProperties": false});
        let b64 = base64::engine::general_purpose::STANDARD.encode(PROBE_IMAGE);
        let body = json!({
            "model": model,
            "messages": [{"role": "user", "content": [
                {"type": "text", "text": "Is there an image? Answer with JSON: {\"ok\": true}."},
                {"type": "image_url", "image_url": {"url": format!("data:image/jpeg;base64,{b64}")}}
            ]}],
            "stream": false,
            "temperature": 0.0,
            "max_tokens": 16,
            "response_format": response_format(constraint, &schema),
        })
        .to_string();
        let resp = self.http.post_json("/v1/chat/completions", body.as_bytes())?;
        let value = read_json(resp).map_err(|e| image_refusal(e, model, &self.http.base))?;
        completion_answer(&value)
    }

    /// The warm-up's request with its latency, for `vlm check`: which constraint the server took, and how long the
    /// small constrained request took.
    pub fn timed_request(&self, model: &str) -> Result<(std::time::Duration, &'static str), VlmError> {
        let started = Instant::now();
        self.warm_up(model, 0)?;
        let how = if self.uses_json_object_fallback() { "json_object with the schema" } else { "json_schema" };
        Ok((started.elapsed(), how))
    }
}

/// The `response_format` of a constraint.
fn response_format(constraint: Constraint, schema: &Value) -> Value {
    match constraint {
        Constraint::JsonSchema => json!({"type": "json_schema",
            "json_schema": {"name": "answer_template", "schema": schema, "strict": true}}),
        Constraint::JsonObject => json!({"type": "json_object", "schema": schema}),
    }
}

/// A refusal that names images is the model's, not the request's: [`VlmError::Unsuitable`], which opens the circuit
/// with the reason (vLLM: 400 "… is not a multimodal model"; llama.cpp without an mmproj: 500 "image input is not
/// supported").
fn image_refusal(error: VlmError, model: &str, base: &str) -> VlmError {
    let message = match &error {
        VlmError::Refused { message, .. } | VlmError::Server { message, .. } => message.to_ascii_lowercase(),
        _ => return error,
    };
    if ["image", "multimodal", "vision", "mmproj"].iter().any(|w| message.contains(w)) {
        return VlmError::Unsuitable(format!(
            "model {model} on {base} cannot take images ({error}); serve a vision model such as \
             Qwen/Qwen2.5-VL-7B-Instruct (llama.cpp: with its --mmproj)"
        ));
    }
    error
}

/// Whether a refused warm-up may be the `json_schema` dialect: 400, 422 (TGI), 500 (llama-cpp-python), and not a
/// refusal of the token, the model or the load.
fn may_be_the_dialect(error: &VlmError) -> bool {
    match error {
        VlmError::Refused { status, .. } | VlmError::Server { status, .. } => matches!(status, 400 | 422 | 500),
        _ => false,
    }
}

/// The answer of a non-streamed `chat.completion`.
fn completion_answer(value: &Value) -> Result<ChatAnswer, VlmError> {
    if let Some(message) = error_text(value) {
        return Err(VlmError::Stream(message));
    }
    let choice = &value["choices"][0];
    let content = choice["message"]["content"]
        .as_str()
        .ok_or_else(|| VlmError::Stream("the completion has no choices[0].message.content".into()))?;
    Ok(ChatAnswer {
        content: content.to_string(),
        done_reason: choice["finish_reason"].as_str().unwrap_or("").to_string(),
        prompt_eval_count: value["usage"]["prompt_tokens"].as_u64(),
        eval_count: value["usage"]["completion_tokens"].as_u64(),
        total_duration_ns: None,
    })
}

/// The message of an `{"error": …}` object (OpenAI and vLLM: `{"error": {"message"}}`; some proxies: a string).
fn error_text(value: &Value) -> Option<String> {
    let error = value.get("error")?;
    if error.is_null() {
        return None;
    }
    Some(error["message"].as_str().or(error.as_str()).map(str::to_string).unwrap_or_else(|| error.to_string()))
}

/// The entry of `model` in a `/v1/models` answer, and the names it lists.
fn find_model<'a>(models: &'a Value, model: &str) -> (Option<&'a Value>, Vec<String>) {
    let data = models["data"].as_array().map(Vec::as_slice).unwrap_or(&[]);
    let names = data.iter().filter_map(|m| m["id"].as_str().map(str::to_string)).collect();
    (data.iter().find(|m| m["id"].as_str() == Some(model)), names)
}

/// What a model entry says of image input: llama.cpp's `architecture.input_modalities` or a flat
/// `input_modalities`; `None` where the server does not say (vLLM, OpenAI).
fn takes_images(entry: &Value) -> Option<bool> {
    let modalities = entry.pointer("/architecture/input_modalities").or(entry.get("input_modalities"))?.as_array()?;
    Some(modalities.iter().any(|m| m.as_str() == Some("image")))
}

impl VlmBackend for OpenAiBackend {
    fn protocol(&self) -> &'static str {
        "openai"
    }

    fn base_url(&self) -> &str {
        &self.http.base
    }

    fn timeouts(&self) -> Timeouts {
        self.http.timeouts
    }

    /// `/v1/models`: the model must be listed; where the entry says what input it takes, it must take images.
    fn probe(&self, model: &str) -> Result<ServerInfo, VlmError> {
        let models = self.models()?;
        let (entry, names) = find_model(&models, model);
        let Some(entry) = entry else {
            return Err(VlmError::Unsuitable(format!(
                "model {model} is not served by {} (it lists: {}); name one of them in vlm.model",
                self.http.base,
                if names.is_empty() { "nothing".to_string() } else { names.join(", ") }
            )));
        };
        match takes_images(entry) {
            Some(false) => {
                return Err(VlmError::Unsuitable(format!(
                    "model {model} on {} cannot take images (its input modalities: {}); serve a vision model",
                    self.http.base,
                    entry
                        .pointer("/architecture/input_modalities")
                        .or(entry.get("input_modalities"))
                        .unwrap_or(&Value::Null)
                )))
            }
            Some(true) => {}
            None => tracing::debug!(
                model,
                "the VLM host does not say whether the model takes images; the warm-up sends one"
            ),
        }
        let owner = entry["owned_by"].as_str().unwrap_or("unknown");
        let context_limit = entry["max_model_len"].as_u64().and_then(|n| u32::try_from(n).ok());
        Ok(ServerInfo { version: format!("openai-compatible (owned_by {owner})"), context_limit })
    }

    /// The server's context is fixed when it starts (vLLM `--max-model-len`, llama.cpp `-c`); the budget is what the
    /// chats need, and a server that reports a smaller limit gets a warning naming the flag.
    fn context_for(&self, budget: &ContextBudget, server: &ServerInfo) -> u32 {
        // Qwen2.5-VL through vLLM or llama.cpp: image tokens from the image size, no Ollama floor.
        let need = budget.num_ctx("0");
        if let Some(limit) = server.context_limit.filter(|l| *l < need) {
            tracing::warn!(need, limit, host = %self.http.base,
                "the VLM host's context is smaller than a window's chat needs; start it with a larger \
                 --max-model-len (vLLM) or -c (llama.cpp)");
        }
        need
    }

    /// A small constrained request with an image: the server loads nothing on demand, but this finds a model that
    /// takes no images and a server that refuses `json_schema` before the first window does.
    fn warm_up(&self, model: &str, _context_tokens: u32) -> Result<(), VlmError> {
        let first = self.tiny_request(model, Constraint::JsonSchema);
        match first {
            Ok(_) => {
                self.json_object_fallback.store(false, Ordering::Relaxed);
                Ok(())
            }
            Err(e) if may_be_the_dialect(&e) => match self.tiny_request(model, Constraint::JsonObject) {
                Ok(_) => {
                    if !self.json_object_fallback.swap(true, Ordering::Relaxed) {
                        tracing::warn!(host = %self.http.base, "the VLM host refused response_format json_schema \
                            ({e}); answers are asked as json_object with the schema (and the schema is in the prompt)");
                    }
                    Ok(())
                }
                Err(_) => Err(e),
            },
            Err(e) => Err(e),
        }
    }

    /// The `/v1/chat/completions` body: text and images as content parts (images as `data:image/jpeg;base64,` URLs),
    /// the schema as `response_format`, usage asked for at the stream's end.
    fn chat_body(&self, request: &ChatRequest<'_>) -> Vec<u8> {
        let b64 = base64::engine::general_purpose::STANDARD;
        let messages: Vec<Value> = request
            .messages
            .iter()
            .map(|m| {
                if m.images.is_empty() {
                    return json!({"role": m.role, "content": m.content});
                }
                let mut parts = vec![json!({"type": "text", "text": m.content})];
                parts.extend(m.images.iter().map(|i| {
                    json!({"type": "image_url", "image_url": {"url": format!("data:image/jpeg;base64,{}", b64.encode(i))}})
                }));
                json!({"role": m.role, "content": parts})
            })
            .collect();
        let g = request.generation;
        json!({
            "model": request.model,
            "messages": messages,
            "stream": true,
            "stream_options": {"include_usage": true},
            "response_format": response_format(self.constraint(), request.schema),
            "temperature": g.temperature,
            "max_tokens": g.max_tokens,
            "seed": g.seed,
        })
        .to_string()
        .into_bytes()
    }

    /// `POST /v1/chat/completions`, streamed as server-sent events, until `deadline`: `data:` lines of
    /// `chat.completion.chunk`, `data: [DONE]` at the end, an `{"error"}` object mid-stream is the server's failure.
    /// A server that ignores `stream` and answers one JSON object is read as such.
    fn chat_stream(
        &self,
        request_body: &[u8],
        deadline: Instant,
        events: &dyn Fn(ChatEvent),
    ) -> Result<ChatAnswer, VlmError> {
        let resp = self.http.post_streamed("/v1/chat/completions", request_body, "text/event-stream", deadline)?;
        let model = serde_json::from_slice::<Value>(request_body)
            .ok()
            .and_then(|v| v["model"].as_str().map(str::to_string))
            .unwrap_or_default();
        events(ChatEvent::FirstByte);
        if resp.status().as_u16() != 200 {
            return Err(image_refusal(response_error(resp), &model, &self.http.base));
        }
        let json_body = resp
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.starts_with("application/json"));
        if json_body {
            return completion_answer(&read_json(resp)?);
        }
        let mut reader = BufReader::new(resp.into_body().into_reader());
        let mut answer = ChatAnswer::default();
        let (mut events_read, mut finished) = (0u64, false);
        let mut line = Vec::new();
        while read_line_bounded(&mut reader, &mut line, MAX_LINE_BYTES).map_err(|e| io_error(&e))? {
            if line.len() > MAX_LINE_BYTES {
                return Err(VlmError::Stream(format!("a streamed line longer than {MAX_LINE_BYTES} bytes")));
            }
            if line.last() == Some(&b'\r') {
                line.pop();
            }
            // Blank lines end an event; `:` lines are comments (keep-alives); `event:`, `id:`, `retry:` carry
            // nothing the answer needs.
            let Some(data) = line.strip_prefix(b"data:") else { continue };
            let data = data.strip_prefix(b" ").unwrap_or(data);
            events_read += 1;
            events(ChatEvent::Chunk);
            if data == b"[DONE]" {
                if !finished && answer.content.is_empty() {
                    return Err(VlmError::Stream("the stream ended with [DONE] before any answer".into()));
                }
                return Ok(answer);
            }
            let chunk: Value = serde_json::from_slice(data)
                .map_err(|e| VlmError::Stream(format!("event {events_read} of the stream is not JSON: {e}")))?;
            if let Some(message) = error_text(&chunk) {
                return Err(VlmError::Stream(message));
            }
            if let Some(usage) = chunk.get("usage").filter(|u| u.is_object()) {
                answer.prompt_eval_count = usage["prompt_tokens"].as_u64();
                answer.eval_count = usage["completion_tokens"].as_u64();
            }
            let Some(choice) = chunk["choices"].get(0) else { continue };
            if let Some(piece) = choice["delta"]["content"].as_str() {
                if answer.content.len() + piece.len() > MAX_ANSWER_BYTES {
                    return Err(VlmError::Stream(format!(
                        "the answer grew past {MAX_ANSWER_BYTES} bytes in {events_read} events without [DONE]"
                    )));
                }
                answer.content.push_str(piece);
            }
            if let Some(reason) = choice["finish_reason"].as_str() {
                answer.done_reason = reason.to_string();
                finished = true;
            }
        }
        // Some servers close after the last chunk without [DONE]; a finished choice is a whole answer.
        if finished {
            return Ok(answer);
        }
        Err(VlmError::Stream(format!("the stream ended after {events_read} events without [DONE]")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{ChatMessage, Generation};
    use std::time::Duration;

    fn backend(url: &str) -> OpenAiBackend {
        let s = Duration::from_secs(1);
        let timeouts = Timeouts { connect: s, first_byte: s, between_chunks: s, metadata: s };
        OpenAiBackend::new(url, None, timeouts, None).expect("client")
    }

    #[test]
    fn images_are_data_url_parts_and_the_schema_is_the_response_format() {
        let openai = backend("gpu-box");
        assert_eq!(openai.base_url(), "http://gpu-box:8000");
        assert_eq!(backend("https://llm.plant.example/v1/").base_url(), "https://llm.plant.example");
        let messages = [
            ChatMessage { role: "system", content: "rules".into(), images: vec![] },
            ChatMessage { role: "user", content: "look".into(), images: vec![vec![0xff, 0xd8, 0xff, 0x00]] },
        ];
        let generation = Generation { temperature: 0.0, max_tokens: 512, seed: 7 };
        let schema = json!({"type": "object"});
        let request = ChatRequest {
            model: "Qwen/Qwen2.5-VL-7B-Instruct",
            messages: &messages,
            schema: &schema,
            generation: &generation,
            context_tokens: 8192,
        };
        let body: Value = serde_json::from_slice(&openai.chat_body(&request)).expect("json");
        assert_eq!(body["messages"][0]["content"], "rules", "a message without images stays a string");
        assert_eq!(body["messages"][1]["content"][0], json!({"type": "text", "text": "look"}));
        assert_eq!(body["messages"][1]["content"][1]["image_url"]["url"], "data:image/jpeg;base64,/9j/AA==");
        assert_eq!(body["response_format"]["type"], "json_schema");
        assert_eq!(body["response_format"]["json_schema"]["schema"], schema);
        assert_eq!(
            (body["stream"].clone(), body["max_tokens"].clone(), body["seed"].clone()),
            (true.into(), 512.into(), 7.into())
        );
        openai.json_object_fallback.store(true, Ordering::Relaxed);
        let body: Value = serde_json::from_slice(&openai.chat_body(&request)).expect("json");
        assert_eq!(body["response_format"], json!({"type": "json_object", "schema": schema}));
    }

    #[test]
    fn refusals_that_name_images_are_the_models() {
        let e = VlmError::Server { status: 500, message: "image input is not supported".into() };
        assert!(
            matches!(image_refusal(e, "m", "http://h"), VlmError::Unsuitable(t) if t.contains("cannot take images"))
        );
        let e = VlmError::Refused { status: 400, message: "'messages' is required".into() };
        assert!(matches!(image_refusal(e, "m", "http://h"), VlmError::Refused { .. }));
        assert!(may_be_the_dialect(&VlmError::Server { status: 500, message: String::new() }));
        assert!(!may_be_the_dialect(&VlmError::Refused { status: 401, message: String::new() }));
    }

    #[test]
    fn model_lists_are_read_tolerantly() {
        let vllm = json!({"object": "list", "data": [{"id": "Qwen/Qwen2.5-VL-7B-Instruct", "object": "model",
            "owned_by": "vllm", "max_model_len": 32768}]});
        let (entry, names) = find_model(&vllm, "Qwen/Qwen2.5-VL-7B-Instruct");
        assert_eq!(names, ["Qwen/Qwen2.5-VL-7B-Instruct"]);
        assert_eq!(takes_images(entry.expect("listed")), None, "vLLM does not say");
        let llama = json!({"data": [{"id": "tiny", "architecture": {"input_modalities": ["text"]}}]});
        assert_eq!(takes_images(find_model(&llama, "tiny").0.expect("listed")), Some(false));
        assert!(find_model(&json!({"detail": "x"}), "tiny").0.is_none());
        assert_eq!(error_text(&json!({"error": {"message": "m", "code": 400}})).as_deref(), Some("m"));
        assert_eq!(error_text(&json!({"error": "plain"})).as_deref(), Some("plain"));
        assert_eq!(error_text(&json!({"error": null, "choices": []})), None);
    }
}
