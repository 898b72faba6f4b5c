//! The operator's loop, beside the pipeline and off its hot path: the [`capture`] store keeps recent windows, the
//! review page ([`serve`]) shows them with live verdicts, and a label is [`teach`]-ed into a new index that the
//! pipeline's reloader takes over. Depends on the method, never on the pipeline.

pub mod capture;
pub mod serve;
pub mod teach;
