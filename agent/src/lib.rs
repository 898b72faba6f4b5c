//! The Fail-RAG agent: from camera frames to verdicts.
//!
//! ```text
//! frames (iceoryx2) → intake → planner → compositor → embedder → retriever → verdict publisher → verdicts (iceoryx2)
//!                                                                     └→ VLM stage (Ollama) → revision 2 ┘
//! ```
//!
//! Each stage runs on its own thread; stages are joined by bounded channels that drop the oldest item when full
//! ([`channel`]). The engine (`failrag-clip`), the VLM client (`failrag-vlm`), the index (`failrag-index`) and the IPC
//! contract (`failrag-ipc`) are crates of their own; this crate wires them into pipelines and holds the tools built
//! on them (index build and analysis, model fetch). `ARCHITECTURE.md` walks one frame through them.

pub mod analysis;
pub mod capture;
pub mod channel;
pub mod compose;
pub mod config;
pub mod dataset;
pub mod embedder;
pub mod eval;
pub mod eval_report;
pub mod eval_vlm;
pub mod fetch;
pub mod intake;
pub mod pipeline;
pub mod planner;
pub mod preflight;
pub mod publish;
pub mod reload;
pub mod retrieve;
pub mod serve;
mod splitmix;
pub mod stage_clock;
pub mod synth;
pub mod teach;
pub mod vlm_stage;
pub mod watch;
