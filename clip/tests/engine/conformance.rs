//! The loader and preprocessing against graphs from the real CLIP exporters (`../shared/conformance/clip/`), with
//! onnxruntime's reference outputs. Skipped, with a message, only when that folder is absent.

use crate::cosine;
use failrag_clip::{l2_normalise, to_clip_tensor, ClipEncoder, LoadOptions};
use std::path::{Path, PathBuf};

fn conformance_dir() -> Option<PathBuf> {
    let dir =
        PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
            .join("../../shared/conformance/clip");
    if dir.join("golden.json").is_file() {
        Some(dir)
    } else {
        crate::skip(&format!("{} is absent; conformance graphs not available", dir.display()));
        None
    }
}

fn golden(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("golden.json")).expect("golden.json")).expect("json")
}

/// onnxruntime's embedding of the preprocessed picture, for one model of golden.json.
fn golden_embedding(model: &serde_json::Value) -> Vec<f32> {
    model["embedding_from_preprocessed"]
        .as_array()
        .expect("array")
        .iter()
        .map(|v| v.as_f64().expect("number") as f32)
        .collect()
}

fn preprocessed(dir: &Path) -> Vec<f32> {
    let bytes = std::fs::read(dir.join("grid-640x240.preprocessed.f32le")).expect("f32le");
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

#[test]
fn every_exporter_layout_loads_and_matches_onnxruntime() {
    let Some(dir) = conformance_dir() else { return };
    let g = golden(&dir);
    let input = preprocessed(&dir);
    let models = g["models"].as_object().expect("models");
    assert_eq!(models.len(), 4, "expected the four conformance graphs");
    for (file, m) in models {
        let embedder = ClipEncoder::load(&dir.join(file)).unwrap_or_else(|e| panic!("{file}: {e:#}"));
        let want = golden_embedding(m);
        assert_eq!(embedder.identity().embedding_dim as usize, want.len(), "{file}: embedding size");
        assert_eq!(embedder.info().embedding_output, m["output"].as_str().expect("output"), "{file}");
        let got = embedder.run_preprocessed(input.clone()).expect("runs");
        let max_err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(max_err <= 1e-4, "{file}: max abs error {max_err} > 1e-4");
        // The agent's rewrites reached every layout: the patch embedding runs as a matmul (patchify.rs), not through
        // tract's im2col, and each layer's attention core — both products, the scale and the softmax — is one
        // operator of the agent's (attention.rs), so neither tract's softmax nor its matmul is left.
        let rewrites = embedder.info().rewrites;
        assert_eq!((rewrites.patch_embeddings, rewrites.attention_cores), (1, 2), "{file}: `model info` counts them");
        let ops = embedder.profile_preprocessed(input.clone()).expect("profiles");
        let nodes = |name: &str| ops.iter().filter(|o| o.op == name).map(|o| o.nodes).sum::<usize>();
        for gone in ["LazyIm2col", "Softmax", "RowSoftmax"] {
            assert_eq!(nodes(gone), 0, "{file}: {gone} left: {ops:?}");
        }
        // The projections are the agent's matmuls where it has a kernel for the CPU (AVX-512F, AVX2); elsewhere
        // (aarch64, x86-64 without AVX2) they stay tract's, on its own NEON or SSE kernels.
        if failrag_clip::own_matmul_kernel_available() {
            assert_eq!(nodes("OptMatMul"), 0, "{file}: OptMatMul left: {ops:?}");
        } else {
            assert_eq!((nodes("DenseF32"), rewrites.agent_matmuls), (0, 0), "{file}: {ops:?}");
        }
        assert_eq!(nodes("AttentionCore"), 2, "{file}: {ops:?}");
        assert_eq!(nodes("LayerNorm"), 0, "{file}: {ops:?}");
        assert_eq!(nodes("LayerNormAffine"), rewrites.layer_norms, "{file}: {ops:?}");
        assert!(rewrites.layer_norms >= 5, "{file}: pre-norm, two per layer, post-norm: {rewrites:?}");
        // Where the CPU has AVX-512F or AVX2, every constant-weight matmul is the agent's (dense.rs).
        if failrag_clip::own_matmul_kernel_available() {
            assert_eq!(nodes("DenseF32"), rewrites.agent_matmuls, "{file}: {ops:?}");
            assert!(rewrites.agent_matmuls > 0, "{file}: {rewrites:?}");
            // One activation per layer: a QuickGELU folded into the matmul before it, or tract's exact GELU.
            assert_eq!(nodes("Sigmoid"), 0, "{file}: {ops:?}");
            assert_eq!(rewrites.quick_gelus_fused + nodes("GeluExact"), 2, "{file}: {ops:?}");
        }
        // tract's kernels, when asked for, meet the same reference: its matmuls, and the agent's row softmax only.
        let options = LoadOptions { tract_matmul: true, ..LoadOptions::default() };
        let tract = ClipEncoder::load_with(&dir.join(file), &options).unwrap_or_else(|e| panic!("{file}: {e:#}"));
        let tract_rewrites = tract.info().rewrites;
        assert_eq!((tract_rewrites.agent_matmuls, tract_rewrites.attention_cores), (0, 0), "{file}");
        assert_eq!(tract_rewrites.row_softmaxes, 2, "{file}");
        let by_tract = tract.run_preprocessed(input.clone()).expect("runs");
        let max_err = by_tract.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(max_err <= 1e-4, "{file} on tract's matmul: max abs error {max_err} > 1e-4");
    }
}

#[test]
fn preprocessing_matches_open_clip() {
    let Some(dir) = conformance_dir() else { return };
    let img = image::open(dir.join("grid-640x240.png")).expect("png").to_rgb8();
    let ours = to_clip_tensor(&img, 224);
    let reference = preprocessed(&dir);
    assert_eq!(ours.len(), reference.len());
    let max_err = ours.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    // One 8-bit step divided by the smallest std is 0.0146; the PIL-exact resampler should stay far below it.
    eprintln!("preprocessing max abs error vs open_clip: {max_err:e}");
    assert!(max_err < 1e-5, "max abs error {max_err}");
}

#[test]
fn end_to_end_embeddings_agree_with_the_reference() {
    let Some(dir) = conformance_dir() else { return };
    let g = golden(&dir);
    let img = image::open(dir.join("grid-640x240.png")).expect("png").to_rgb8();
    for (file, m) in g["models"].as_object().expect("models") {
        let embedder = ClipEncoder::load(&dir.join(file)).expect("loads");
        let want = golden_embedding(m);
        let got = embedder.embed(&img).expect("embeds");
        let c = cosine(&got, &l2_normalise(want));
        assert!(c >= 0.999, "{file}: cosine {c}");
        let norm = got.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "{file}: not L2-normalised ({norm})");
    }
}

/// `model quantize` on every exporter layout: the int8 copy loads and stays close to onnxruntime's f32 output.
#[test]
fn int8_conformance_graphs_load_and_agree_with_the_f32_reference() {
    let Some(dir) = conformance_dir() else { return };
    let golden = golden(&dir);
    let input = preprocessed(&dir);
    let tmp = tempfile::tempdir().expect("tmp");
    let mut quantized = Vec::new();
    for (file, m) in golden["models"].as_object().expect("models") {
        let want = golden_embedding(m);
        let out = tmp.path().join(file);
        let summary = failrag_clip::quantize_file(&dir.join(file), &out).unwrap_or_else(|e| panic!("{file}: {e:#}"));
        quantized.push((file.clone(), summary.quantized));
        assert_eq!(summary.quantized + summary.dynamic_operand + summary.unsupported_weight, summary.matmuls, "{file}");
        assert!(summary.weight_bytes_int8 * 3 < summary.weight_bytes_f32, "{file}: {summary:?}");
        let q = ClipEncoder::load(&out).unwrap_or_else(|e| panic!("{file} (int8): {e:#}"));
        assert_eq!(q.identity().embedding_dim as usize, want.len(), "{file}");
        let got = q.run_preprocessed(input.clone()).expect("runs");
        let cos = cosine(&got, &want);
        let (gn, wn) = (l2_normalise(got), l2_normalise(want));
        let max_err = gn.iter().zip(&wn).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        eprintln!(
            "{file}: int8 {}/{} matmuls, cosine to f32 reference {cos:.6}, max abs error (unit vectors) {max_err:.5}",
            summary.quantized, summary.matmuls
        );
        assert!(cos >= 0.995, "{file}: cosine {cos} to the f32 reference");
        // The rewrite is not a no-op: int8 rounding moves the output.
        assert!(max_err > 0.0, "{file}: identical to f32, so nothing was quantized");
    }
    // The four files are one network exported four ways: each layout must give up the same weights, including
    // dynamo's, whose attention weights reach their matmuls through Split and Transpose nodes.
    assert!(quantized.iter().all(|(_, n)| *n == quantized[0].1 && *n > 0), "{quantized:?}");
}

/// The two real CLIP ViT-B/32 exports the operator's manual names, in their layouts with random weights (made by
/// `clip/tests/layouts/named_exports.py` from the conformance graphs, with onnxruntime's embedding of each):
/// Transformers.js's `onnx/vision_model.onnx` (optimum's `CLIPVisionModelWithProjection`: `pixel_values` with all
/// four dimensions symbolic, `image_embeds` first of two outputs) and Immich's `visual/model.onnx` (open_clip's
/// tower as `image` → `embedding`, batch fixed at 1, the L2 normalisation inside the graph). Each loads, takes the
/// 224 input and the right output, and matches onnxruntime.
#[test]
fn the_named_real_exports_layouts_load_and_match_onnxruntime() {
    let Some(dir) = conformance_dir() else { return };
    let have_python = std::process::Command::new("python3")
        .args(["-c", "import onnx, onnxruntime"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !have_python {
        crate::skip("python3 with onnx and onnxruntime is needed to build the named exports' layouts");
        return;
    }
    let out = tempfile::tempdir().expect("tempdir");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/layouts/named_exports.py");
    let made = std::process::Command::new("python3").arg(script).arg(&dir).arg(out.path()).output().expect("runs");
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let reference: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("reference.json")).expect("reference"))
            .expect("json");
    let input = preprocessed(&dir);
    for (file, input_name, output_name, tolerance) in [
        ("transformers-js-vision_model.onnx", "pixel_values", "image_embeds", 1e-4),
        ("transformers-js-vision_model_quantized.onnx", "pixel_values", "image_embeds", 1e-4),
        ("immich-visual-model.onnx", "image", "embedding", 1e-4),
    ] {
        let r = &reference[file];
        assert_eq!((r["input"].as_str(), r["output"].as_str()), (Some(input_name), Some(output_name)), "{file}");
        let encoder = ClipEncoder::load(&out.path().join(file)).unwrap_or_else(|e| panic!("{file}: {e:#}"));
        let info = encoder.info();
        assert_eq!(info.embedding_output, output_name, "{file}");
        assert_eq!(info.inputs[0].name, input_name, "{file}");
        assert_eq!((info.input_size, info.embedding_dim), (224, 32), "{file}");
        let want: Vec<f32> =
            r["embedding"].as_array().expect("array").iter().map(|v| v.as_f64().expect("number") as f32).collect();
        let got = encoder.run_preprocessed(input.clone()).expect("runs");
        let max_err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(max_err <= tolerance, "{file}: max abs error {max_err} > {tolerance}");
        let similarity = cosine(&l2_normalise(got), &l2_normalise(want));
        assert!(similarity > 0.9999, "{file}: cosine {similarity}");
        eprintln!("{file}: max abs error {max_err:.2e}, cosine to onnxruntime {similarity:.7}");
    }
}
