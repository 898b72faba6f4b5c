//! The agent's analysis tools on data whose answers are known: the separability analysis and the evaluation.

mod eval;
mod separability;
