//! The bundled untrained fixture encoder loads through the same path as a real export and behaves like an encoder:
//! deterministic, L2-normalised, and different images give different embeddings.

use failrag_clip::ClipEncoder;

use crate::fixture_model;

#[test]
fn fixture_encoder_embeds_deterministically() {
    let m = ClipEncoder::load(&fixture_model()).expect("loads");
    assert_eq!(m.info().input_size, 224);
    assert_eq!(m.info().embedding_dim, 32);
    let a = image::RgbImage::from_fn(300, 200, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, 90]));
    let b = image::RgbImage::from_pixel(300, 200, image::Rgb([200, 30, 30]));
    let ea = m.embed(&a).expect("embeds");
    assert_eq!(ea, m.embed(&a).expect("embeds"), "deterministic");
    let eb = m.embed(&b).expect("embeds");
    let norm = ea.iter().map(|x| x * x).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5);
    let cos: f32 = ea.iter().zip(&eb).map(|(x, y)| x * y).sum();
    assert!(cos < 0.9999, "different images gave the same embedding (cos {cos})");
}

#[test]
fn unloadable_files_get_a_clear_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("garbage.onnx");
    std::fs::write(&p, b"this is not an onnx protobuf").expect("write");
    let err = format!("{:#}", ClipEncoder::load(&p).err().expect("must fail"));
    assert!(err.contains("garbage.onnx"), "{err}");
    let missing = format!("{:#}", ClipEncoder::load(&dir.path().join("none.onnx")).err().expect("must fail"));
    assert!(missing.contains("none.onnx"), "{missing}");
}

/// The plan runs each layer's attention core as the agent's operator (tract's row softmax where tract keeps the
/// products), and the per-operator profile accounts for every node.
#[test]
fn the_profile_shows_where_the_forward_pass_goes() {
    let m = ClipEncoder::load(&fixture_model()).expect("loads");
    let side = m.info().input_size as usize;
    let input: Vec<f32> = (0..3 * side * side).map(|i| ((i % 97) as f32 - 48.0) / 40.0).collect();
    let ops = m.profile_preprocessed(input.clone()).expect("profiles");
    let core = ops.iter().find(|o| o.op == "AttentionCore").expect("the attention core is the agent's");
    assert_eq!(core.nodes, 2, "one per layer of the fixture: {ops:?}");
    assert!(core.ms > 0.0, "{ops:?}");
    assert!(ops.iter().all(|o| o.op != "Softmax"), "{ops:?}");
    // The projections are tract's only where the agent has no matmul kernel for the CPU (aarch64, no AVX2).
    let tract_matmuls = ops.iter().any(|o| o.op == "OptMatMul");
    assert_eq!(tract_matmuls, !failrag_clip::own_matmul_kernel_available(), "{ops:?}");
    assert!(ops.windows(2).all(|w| w[0].ms >= w[1].ms), "slowest first");

    let options = failrag_clip::LoadOptions { tract_matmul: true, ..Default::default() };
    let on_tract = ClipEncoder::load_with(&fixture_model(), &options).expect("loads");
    let ops = on_tract.profile_preprocessed(input).expect("profiles");
    let softmax = ops.iter().find(|o| o.op == "RowSoftmax").expect("the attention softmax is the agent's");
    assert_eq!(softmax.nodes, 2, "one per layer of the fixture: {ops:?}");
    assert!(ops.iter().all(|o| o.op != "Softmax"), "{ops:?}");
    assert!(ops.iter().any(|o| o.op == "OptMatMul" && o.ms > 0.0), "{ops:?}");
}
