//! Helpers the agent's integration tests share (each test file is its own crate and uses some of them).
#![allow(dead_code)]

use std::path::PathBuf;

/// The bundled untrained encoder (tests/fixtures/models/).
pub fn fixture_model() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx")
}

pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let na = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    let nb = b.iter().map(|x| x * x).sum::<f32>().sqrt();
    dot / (na * nb)
}
