//! The Fail-RAG agent: from camera frames to verdicts, and the operator's loop beside it.
//!
//! ```text
//! frames (iceoryx2) → intake → planner → compositor → embedder → retriever → verdict publisher → verdicts (iceoryx2)
//!                                                                     └→ VLM stage (Ollama) → revision 2 ┘
//! ```
//!
//! - [`pipeline`] — the live path: one thread per stage, joined by bounded drop-oldest channels, one camera's
//!   stages wired by `pipeline::start`.
//! - [`supervisor`] — `failrag-agent run`: prepares the model, the index and every camera's plan, starts the
//!   pipelines and supervises them for systemd.
//! - [`operator`] — the operator's loop, off the hot path: the capture store the pipeline hands windows to, teaching
//!   a label into the index, and the review page.
//!
//! - [`test_hooks`] — what the system tests can ask of a `test-hooks` build; nothing in a release build.
//!
//! Both are built on the method (`failrag-method`: compose, embed, retrieve, config, preflight); the offline tools
//! are `failrag-tools` and the verdict clients `failrag-outputs`. `ARCHITECTURE.md` walks one frame through them.

pub mod build_info;
pub mod operator;
pub mod pipeline;
pub mod supervisor;
pub mod test_hooks;
