//! The Fail-RAG agent: from camera frames to verdicts.
//!
//! ```text
//! frames (iceoryx2) → intake → planner → compositor → embedder → retriever → verdict publisher → verdicts (iceoryx2)
//! ```
//!
//! Each stage runs on its own thread; stages are joined by bounded channels that drop the oldest item when full
//! ([`channel`]). The modules follow the same order; `ARCHITECTURE.md` walks one frame through them.

pub mod analysis;
pub mod channel;
pub mod compose;
pub mod config;
pub mod dataset;
pub mod dense;
pub mod embed;
pub mod fetch;
pub mod int8_ops;
pub mod intake;
pub mod onnx_proto;
pub mod patchify;
pub mod pipeline;
pub mod planner;
pub mod preprocess;
pub mod quantize;
pub mod publish;
pub mod reload;
pub mod retrieve;
pub mod row_softmax;
pub mod template;
pub mod vlm;
pub mod watch;
