//! The bundled trained encoder, EfficientNet-Lite0 on ImageNet (not CLIP; tests/fixtures/models/NOTICE): the loader
//! takes it through tract's generic path (no CLIP rewrite applies to a convolutional network), and its output matches
//! onnxruntime's, recorded by `tests/fixtures/make_trained_encoder.py` on a fixed input, to 1e-4.

use failrag_clip::{ClipEncoder, LoadOptions};
use std::path::PathBuf;

fn model() -> PathBuf {
    PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
        .join("../tests/fixtures/models/efficientnet-lite0-imagenet-not-clip.onnx")
}

#[test]
fn efficientnet_lite0_loads_generically_and_matches_onnxruntime() {
    let encoder = ClipEncoder::load_with(&model(), &LoadOptions::default()).expect("loads");
    let info = encoder.info();
    assert_eq!((info.input_size, info.embedding_dim), (224, 1280));
    let r = &info.rewrites;
    assert_eq!(r.patch_embeddings + r.row_softmaxes + r.quick_gelus_fused, 0, "no ViT rewrite applies: {r:?}");

    let text = std::fs::read_to_string(model().with_extension("reference.json")).expect("reference file");
    let reference: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    let want: Vec<f32> = reference["output"]
        .as_array()
        .expect("output array")
        .iter()
        .map(|v| v.as_f64().expect("number") as f32)
        .collect();
    let probe: Vec<f32> = (0..3 * 224 * 224).map(|i| 2.0 * (0.01 * i as f64).sin() as f32).collect();
    let got = encoder.run_preprocessed(probe).expect("runs");
    assert_eq!(got.len(), want.len());
    let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs() / w.abs().max(1.0)).fold(0f32, f32::max);
    assert!(worst < 1e-4, "largest difference to onnxruntime {worst}");
    // Pooled ReLU6 features: non-negative and bounded by 6, and not all alike.
    assert!(got.iter().all(|v| (0.0..=6.0).contains(v)), "features outside ReLU6's range");
    assert!(got.iter().filter(|v| **v > 0.0).count() > 100);
}
