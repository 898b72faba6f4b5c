//! The engine's integration tests, one binary: the bundled fixture encoder, its `model quantize` copy, the NNEF
//! cache, the bundled trained (non-CLIP) encoder, and the real-exporter graphs of `../shared/conformance/clip/`.

mod conformance;
mod fixture_model;
mod nnef_cache;
mod quantize;
mod trained_encoder;

use std::path::PathBuf;

/// The bundled untrained encoder (tests/fixtures/models/).
pub fn fixture_model() -> PathBuf {
    PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
        .join("../tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx")
}

pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let na = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    let nb = b.iter().map(|x| x * x).sum::<f32>().sqrt();
    dot / (na * nb)
}

/// A test that cannot run here says so; under CI (`CI` set) that is a failure, since CI provides everything.
pub fn skip(reason: &str) {
    if std::env::var_os("CI").is_some() {
        panic!("{reason}; CI must provide it, so this skip fails the test");
    }
    eprintln!("SKIPPED: {reason}");
}
