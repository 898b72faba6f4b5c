//! The VLM client: asks a vision-language model (Qwen2.5-VL served by Ollama in the paper) to fill an operation's
//! answer template, with the retrieved references as context.
//!
//! - [`template`]: the answer template — failure objects, ground truth, the JSON Schema the answer must follow, and
//!   validation of the answer (the one template type of the product);
//! - [`prompt`]: the messages of one window's chat; [`budget`]: the context size they need;
//! - [`backend`]: the seam — [`backend::VlmBackend`], one implementation per server protocol, and the types that
//!   cross it; [`ollama`] is Ollama's native API, [`openai`] the OpenAI chat-completions protocol (vLLM, llama.cpp's
//!   server, SGLang, …); [`http`] the HTTP they share (ureq, TLS, token, error mapping);
//! - [`host`]: the host's health, probes and circuit breaker, shared by the cameras, over any backend;
//! - [`secret`]: the bearer token.
//!
//! The agent's VLM stage (one thread per camera, revision 2 of each window by its deadline) wires these into the
//! pipeline; this crate knows nothing of windows, indexes or shared memory.

pub mod backend;
pub mod budget;
pub mod host;
pub mod http;
pub mod ollama;
pub mod openai;
pub mod prompt;
pub mod secret;
pub mod template;

pub use template::{overall_status, AnswerError, AnswerTemplate, GroundTruthError, TemplateError, OVERALL};
