//! The agent binary's subcommands, one file each: `run`, `index`, `model`, `config`, `eval`, `watch`.

pub mod config;
pub mod eval;
pub mod index;
pub mod model;
pub mod run;
pub mod watch;
