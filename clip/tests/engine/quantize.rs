//! `model quantize` on the bundled fixture: the int8 copy embeds through the agent's path close to the f32 model, and
//! bad inputs are refused without writing anything. (Its agreement on the exporters' graphs is in conformance.rs.)
//! The weights are random, so agreement figures are numerical ones, never a statement about retrieval quality.

use crate::{cosine, fixture_model};
use failrag_clip::quantize_file;
use failrag_clip::ClipEncoder;
use std::path::Path;

#[test]
fn quantized_fixture_embeds_images_through_the_agent_path() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("q.onnx");
    quantize_file(&fixture_model(), &out).expect("quantizes");
    let (f32_model, int8_model) =
        (ClipEncoder::load(&fixture_model()).expect("f32"), ClipEncoder::load(&out).expect("int8"));
    assert_ne!(f32_model.identity().sha256, int8_model.identity().sha256, "a quantized file is a different model");
    assert_eq!(f32_model.info().quantization, None);
    assert_eq!(
        int8_model.info().quantization.as_deref(),
        Some(failrag_clip::quantization_mark(8).as_str()),
        "`model info` tells"
    );
    let img = image::RgbImage::from_fn(320, 240, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x + y) % 256) as u8])
    });
    let (a, b) = (f32_model.embed(&img).expect("f32 embeds"), int8_model.embed(&img).expect("int8 embeds"));
    let cos = cosine(&a, &b);
    eprintln!("fixture: cosine int8 vs f32 {cos:.6}");
    assert!(cos >= 0.99, "cosine {cos}");
    // In a batch each image is quantized with its own scale: a dark image beside a bright one comes out as alone.
    let options = failrag_clip::LoadOptions { max_batch: 2, ..Default::default() };
    let batched = ClipEncoder::load_with(&out, &options).expect("int8 loads");
    // On tract's MatMulInteger (no agent int8 kernel for this CPU: aarch64 without FAILRAG_DENSE_ISA=portable) the
    // scale stays per pass, and the load's own check refuses the batch plan.
    let agents = batched.info().rewrites.agent_int8_matmuls > 0;
    assert_eq!(batched.info().batches, if agents { vec![1, 2] } else { vec![1] });
    let dark = image::RgbImage::from_fn(200, 150, |x, y| image::Rgb([(x % 7) as u8, (y % 5) as u8, 3]));
    let two = batched.embed_raw_batch(&[&dark, &img]);
    assert_eq!(two.len(), 2);
    for (image, got) in [&dark, &img].into_iter().zip(&two) {
        let want = int8_model.embed_raw(image).expect("embeds");
        let got = got.as_ref().expect("embeds");
        let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0f32, f32::max);
        let top = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(worst <= 1e-5 * top, "{worst} against outputs up to {top}");
    }
}

/// 7-bit weights (`model quantize --weight-bits 7`) put every int8 matmul on the unsigned × signed kernel, and stay
/// close to the f32 model.
#[test]
fn seven_bit_weights_take_the_unsigned_kernel() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (w7, w8) = (tmp.path().join("w7.onnx"), tmp.path().join("w8.onnx"));
    let summary =
        failrag_clip::quantize_file_with(&fixture_model(), &w7, &failrag_clip::QuantizeOptions { weight_bits: 7 })
            .expect("quantizes");
    quantize_file(&fixture_model(), &w8).expect("quantizes");
    let (m7, m8) = (ClipEncoder::load(&w7).expect("w7"), ClipEncoder::load(&w8).expect("w8"));
    assert_eq!(m7.info().quantization.as_deref(), Some(failrag_clip::quantization_mark(7).as_str()));
    assert_eq!(summary.patch_embeddings, 1, "the patch convolution is quantized, as a matmul");
    assert_eq!(m7.info().rewrites.patch_embeddings, 0, "the file holds it as a matmul already");
    if failrag_clip::own_matmul_kernel_available() {
        assert_eq!(m7.info().rewrites.agent_int8_matmuls, summary.quantized);
        assert_eq!(m7.info().rewrites.agent_int8_matmuls_u8, summary.quantized, "every 7-bit weight fits");
        let kernel = m7.info().rewrites.agent_int8_kernel.expect("the int8 kernel is named");
        let named = serde_json::to_value(kernel).expect("serializes");
        assert!(
            ["avx512-vnni", "avx512-bw", "avx-vnni", "avx2", "sse2", "portable"]
                .contains(&named.as_str().unwrap_or("")),
            "{named}"
        );
    }
    let f32_model = ClipEncoder::load(&fixture_model()).expect("f32");
    let img = image::RgbImage::from_fn(224, 224, |x, y| image::Rgb([(x * 3 % 256) as u8, (y * 5 % 256) as u8, 90]));
    let reference = f32_model.embed(&img).expect("f32 embeds");
    let (c7, c8) = (
        cosine(&reference, &m7.embed(&img).expect("w7 embeds")),
        cosine(&reference, &m8.embed(&img).expect("w8 embeds")),
    );
    eprintln!("fixture: cosine to f32, 7-bit weights {c7:.6}, 8-bit {c8:.6}");
    assert!(c7 >= 0.99 && c8 >= 0.99, "cosines {c7} {c8}");
    let err =
        failrag_clip::quantize_file_with(&fixture_model(), &w7, &failrag_clip::QuantizeOptions { weight_bits: 1 })
            .expect_err("1-bit weights refused");
    assert!(err.to_string().contains("bits"), "{err}");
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
    let mut names: Vec<_> =
        std::fs::read_dir(tmp.path()).expect("dir").map(|e| e.expect("entry").file_name()).collect();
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
    let q = ClipEncoder::load(&out).unwrap_or_else(|e| panic!("{e:#}"));
    assert_eq!(q.info().inputs.len(), 1, "{:?}", q.info().inputs);
    let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8, y as u8, 128]));
    q.embed(&img).expect("embeds");
}
