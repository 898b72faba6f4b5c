//! `model quantize` on the bundled fixture: the int8 copy embeds through the agent's path close to the f32 model, and
//! bad inputs are refused without writing anything. (Its agreement on the exporters' graphs is in conformance.rs.)
//! The weights are random, so agreement figures are numerical ones, never a statement about retrieval quality.

use failrag_agent::embed::{Embedder, TractClipEmbedder};
use failrag_agent::quantize::quantize_file;
use std::path::Path;
mod common;
use common::{cosine, fixture_model};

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

/// Files of ONNX IR version < 4 list every initializer among the graph inputs too; the rewrite must not leave the
/// weights it replaced behind as inputs the encoder would then ask for.
#[test]
fn initializers_listed_as_inputs_are_dropped_with_their_weights() {
    use prost::Message;
    use tract_onnx::pb::{ModelProto, ValueInfoProto};
    let bytes = std::fs::read(fixture_model()).expect("fixture");
    let mut model = ModelProto::decode(bytes.as_slice()).expect("decodes");
    let graph = model.graph.as_mut().expect("graph");
    let names: Vec<String> = graph.initializer.iter().map(|t| t.name.clone()).collect();
    graph.input.extend(names.into_iter().map(|name| ValueInfoProto { name, ..Default::default() }));
    let tmp = tempfile::tempdir().expect("tmp");
    let (old_style, out) = (tmp.path().join("ir3.onnx"), tmp.path().join("ir3-int8.onnx"));
    std::fs::write(&old_style, model.encode_to_vec()).expect("write");
    quantize_file(&old_style, &out).expect("quantizes");
    let q = TractClipEmbedder::load(&out).unwrap_or_else(|e| panic!("{e:#}"));
    assert_eq!(q.info().inputs.len(), 1, "{:?}", q.info().inputs);
    let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8, y as u8, 128]));
    q.embed(&img).expect("embeds");
}

/// The agent runs an int8 file with its quantization steps fused (int8_ops.rs): the same result as tract running
/// the file's standard ONNX nodes one by one, and every prologue and epilogue found.
#[test]
fn fused_int8_steps_compute_what_the_file_says() {
    use tract_onnx::prelude::*;
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("q.onnx");
    let summary = quantize_file(&fixture_model(), &out).expect("quantizes");

    let mut proto = tract_onnx::onnx().proto_model_for_path(&out).expect("reads");
    let fused = failrag_agent::int8_ops::fuse(&mut proto);
    assert_eq!((fused.quantize, fused.dequantize), (summary.quantized, summary.quantized), "every group fused");
    let graph = proto.graph.as_ref().expect("graph");
    for gone in ["Abs", "ReduceMax", "Round", "Cast"] {
        assert!(graph.node.iter().all(|n| n.op_type != gone), "{gone} left after fusing");
    }
    assert_eq!(graph.node.iter().filter(|n| n.domain == failrag_agent::int8_ops::DOMAIN).count(), 2 * summary.quantized);

    let agent = TractClipEmbedder::load(&out).expect("loads fused");
    let rewrites = agent.info().rewrites;
    assert_eq!((rewrites.int8_quantize_fused, rewrites.int8_dequantize_fused), (summary.quantized, summary.quantized), "`model info` says so");
    let side = agent.info().input_size as usize;
    let input: Vec<f32> = (0..3 * side * side).map(|i| ((i * 31 % 211) as f32 - 105.0) / 60.0).collect();
    let fused_out = agent.run_preprocessed(input.clone()).expect("runs");

    let plain = tract_onnx::onnx()
        .with_ignore_value_info(true)
        .model_for_path(&out)
        .expect("parses")
        .with_input_fact(0, f32::fact([1, 3, side, side]).into())
        .expect("input")
        .into_optimized()
        .expect("optimises")
        .into_runnable()
        .expect("plan");
    let tensor = Tensor::from_shape(&[1, 3, side, side], &input).expect("tensor");
    let unfused = plain.run(tvec!(tensor.into())).expect("runs unfused");
    let unfused: Vec<f32> = unfused[0].to_plain_array_view::<f32>().expect("f32").iter().copied().collect();
    assert_eq!(fused_out.len(), unfused.len());
    let cos = cosine(&fused_out, &unfused);
    let worst = fused_out.iter().zip(&unfused).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    let scale = unfused.iter().map(|v| v.abs()).fold(0f32, f32::max);
    eprintln!("fused vs unfused: cosine {cos:.8}, max abs difference {worst:.3e} (largest value {scale:.3e})");
    // tract turns x / s into x * (1 / s), which rounds a rare activation to the neighbouring int8 value.
    assert!(cos > 0.99999, "cosine {cos}");
    assert!(worst <= 1e-3 * scale, "max abs difference {worst}");
}
