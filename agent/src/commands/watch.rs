//! `failrag-agent watch`: the verdict client of `failrag-outputs` (also its own binary, `failrag-watch`).

pub use failrag_outputs::watch::{run_args as run, WatchArgs};
