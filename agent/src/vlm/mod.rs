//! The VLM stage: asks a vision-language model served by Ollama to fill the operation's answer template, with the
//! retrieved references as context, and falls back to the retrieval-only verdict whenever it cannot.
//!
//! - [`schema`]: the template as a JSON Schema (Ollama's `format`), and validation of the answer;
//! - [`prompt`]: the messages of one window's chat, and the context size they need;
//! - [`client`]: the Ollama API over ureq, with its timeouts;
//! - [`host`]: the host's health, probes and circuit breaker, shared by the cameras;
//! - [`stage`]: one camera's stage thread (revision 2 of each window, by its deadline);
//! - [`secret`]: the bearer token.

pub mod client;
pub mod host;
pub mod prompt;
pub mod schema;
pub mod secret;
pub mod stage;
