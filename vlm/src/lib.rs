//! The VLM client: asks a vision-language model served by Ollama (Qwen2.5-VL in the paper) to fill an operation's
//! answer template, with the retrieved references as context.
//!
//! - [`template`]: the answer template — failure objects, ground truth, the JSON Schema sent as Ollama's `format`,
//!   and validation of the answer (the one template type of the product);
//! - [`prompt`]: the messages of one window's chat, and the context size they need;
//! - [`client`]: Ollama's native API over ureq, with its timeouts;
//! - [`host`]: the host's health, probes and circuit breaker, shared by the cameras;
//! - [`secret`]: the bearer token.
//!
//! The agent's VLM stage (one thread per camera, revision 2 of each window by its deadline) wires these into the
//! pipeline; this crate knows nothing of windows, indexes or shared memory.

pub mod client;
pub mod host;
pub mod prompt;
pub mod secret;
pub mod template;

pub use template::{overall_status, AnswerTemplate, OVERALL};
