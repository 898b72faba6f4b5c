//! `model quantize`: the int8 rewrite of every conformance graph loads and agrees numerically with onnxruntime's f32
//! reference outputs; bad inputs are refused without writing anything. The weights are random, so the agreement
//! figures are numerical ones, never a statement about retrieval quality.

use failrag_agent::embed::{l2_normalise, Embedder, TractClipEmbedder};
use failrag_agent::quantize::quantize_file;
use std::path::{Path, PathBuf};

fn conformance_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/conformance/clip");
    if dir.join("golden.json").is_file() {
        Some(dir)
    } else {
        eprintln!("SKIPPED: {} is absent; conformance graphs not available", dir.display());
        None
    }
}

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let na = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    let nb = b.iter().map(|x| x * x).sum::<f32>().sqrt();
    dot / (na * nb)
}

fn fixture_model() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx")
}

#[test]
fn int8_conformance_graphs_load_and_agree_with_the_f32_reference() {
    let Some(dir) = conformance_dir() else { return };
    let golden: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("golden.json")).expect("golden")).expect("json");
    let bytes = std::fs::read(dir.join("grid-640x240.preprocessed.f32le")).expect("f32le");
    let input: Vec<f32> = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let tmp = tempfile::tempdir().expect("tmp");
    for (file, m) in golden["models"].as_object().expect("models") {
        let want: Vec<f32> = m["embedding_from_preprocessed"].as_array().expect("array").iter().map(|v| v.as_f64().expect("number") as f32).collect();
        let out = tmp.path().join(file);
        let summary = quantize_file(&dir.join(file), &out).unwrap_or_else(|e| panic!("{file}: {e:#}"));
        assert!(summary.quantized >= 7, "{file}: {summary:?}");
        assert_eq!(summary.quantized + summary.dynamic_operand + summary.unsupported_weight, summary.matmuls, "{file}");
        assert!(summary.weight_bytes_int8 * 3 < summary.weight_bytes_f32, "{file}: {summary:?}");
        let q = TractClipEmbedder::load(&out).unwrap_or_else(|e| panic!("{file} (int8): {e:#}"));
        assert_eq!(q.identity().embedding_dim as usize, want.len(), "{file}");
        let got = q.run_preprocessed(input.clone()).expect("runs");
        let cos = cosine(&got, &want);
        let (gn, wn) = (l2_normalise(got), l2_normalise(want));
        let max_err = gn.iter().zip(&wn).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        eprintln!("{file}: int8 {}/{} matmuls, cosine to f32 reference {cos:.6}, max abs error (unit vectors) {max_err:.5}", summary.quantized, summary.matmuls);
        assert!(cos >= 0.995, "{file}: cosine {cos} to the f32 reference");
        // The rewrite is not a no-op: int8 rounding moves the output.
        assert!(max_err > 0.0, "{file}: identical to f32, so nothing was quantized");
    }
}

#[test]
fn quantized_fixture_embeds_images_through_the_agent_path() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("q.onnx");
    quantize_file(&fixture_model(), &out).expect("quantizes");
    let (f32_model, int8_model) = (TractClipEmbedder::load(&fixture_model()).expect("f32"), TractClipEmbedder::load(&out).expect("int8"));
    assert_ne!(f32_model.identity().sha256, int8_model.identity().sha256, "a quantized file is a different model");
    assert_eq!(f32_model.info().quantization, None);
    assert_eq!(int8_model.info().quantization.as_deref(), Some(failrag_agent::quantize::METADATA_VALUE), "`model info` tells");
    let img = image::RgbImage::from_fn(320, 240, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x + y) % 256) as u8]));
    let (a, b) = (f32_model.embed(&img).expect("f32 embeds"), int8_model.embed(&img).expect("int8 embeds"));
    let cos = cosine(&a, &b);
    eprintln!("fixture: cosine int8 vs f32 {cos:.6}");
    assert!(cos >= 0.99, "cosine {cos}");
}

#[test]
fn refuses_bad_input_and_writes_nothing() {
    let tmp = tempfile::tempdir().expect("tmp");
    let garbage = tmp.path().join("garbage.onnx");
    std::fs::write(&garbage, b"\xff\xff\xff\xffnot a protobuf").expect("write");
    let out = tmp.path().join("out.onnx");
    let err = quantize_file(&garbage, &out).expect_err("garbage refused");
    assert!(format!("{err:#}").contains("not an ONNX model"), "{err:#}");
    assert!(!out.exists());

    let once = tmp.path().join("once.onnx");
    quantize_file(&fixture_model(), &once).expect("first time");
    let twice = tmp.path().join("twice.onnx");
    let err = quantize_file(&once, &twice).expect_err("second time refused");
    assert!(format!("{err:#}").contains("already quantized"), "{err:#}");
    assert!(!twice.exists());
    let missing = quantize_file(Path::new("/nonexistent/model.onnx"), &out).expect_err("missing");
    assert!(format!("{missing:#}").contains("/nonexistent/model.onnx"), "{missing:#}");
    // Nothing but the two outputs asked for (no temporary files left behind).
    let mut names: Vec<_> = std::fs::read_dir(tmp.path()).expect("dir").map(|e| e.expect("entry").file_name()).collect();
    names.sort();
    assert_eq!(names, ["garbage.onnx", "once.onnx"]);
}
