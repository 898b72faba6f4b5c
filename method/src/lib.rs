//! The Fail-RAG method, shared by the live agent and the offline tools: how a window becomes an image
//! ([`compose`]), a vector ([`embedder`]) and a retrieval-only verdict ([`retrieve`]); the one TOML config
//! ([`config`]), what must hold before a camera is served ([`preflight`]) and how each camera is served, resolved
//! once ([`plan`]); the files the method names and
//! writes ([`files`]) and the bounded drop-oldest channel its threads are joined by ([`channel`]).
//!
//! It knows nothing of shared memory, threads per stage or HTTP: the live pipeline (`failrag-agent`) and the offline
//! tools (`failrag-tools`) are built on it, and it depends on neither.

pub mod channel;
pub mod compose;
pub mod config;
pub mod embedder;
pub mod files;
pub mod plan;
pub mod preflight;
pub mod retrieve;
