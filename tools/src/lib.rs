//! The Fail-RAG offline tools, run by `failrag-agent`'s offline commands, never on the live path: the labelled
//! dataset and the index built from it ([`dataset`]), the synthetic scenarios ([`synth`]), the evaluation with its
//! report and VLM comparison ([`eval`]), the index's separability ([`analysis`]) and the model download
//! ([`fetch`]). Built on the method (`failrag-method`), as the live pipeline is; plotting lives here only.

pub mod analysis;
pub mod dataset;
pub mod eval;
pub mod fetch;
mod splitmix;
pub mod synth;
