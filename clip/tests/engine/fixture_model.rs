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

/// Plans for 1, 2 and 4 images: a batch embeds each image as one at a time does (7 images: passes of 4, 2 and 1),
/// every plan takes the agent's attention cores, and the plans share one packed copy of the weights.
#[test]
fn batched_embeddings_are_the_single_ones_with_one_copy_of_the_weights() {
    let options = failrag_clip::LoadOptions { max_batch: 5, ..Default::default() };
    let m = ClipEncoder::load_with(&fixture_model(), &options).expect("loads");
    assert_eq!(m.info().batches, vec![1, 2, 4]);
    assert_eq!(m.max_batch(), 4);
    let images: Vec<image::RgbImage> = (0..7u32)
        .map(|i| {
            image::RgbImage::from_fn(160 + 9 * i, 120, |x, y| image::Rgb([(x * i % 256) as u8, (y % 256) as u8, 40]))
        })
        .collect();
    let refs: Vec<&image::RgbImage> = images.iter().collect();
    let batched = m.embed_raw_batch(&refs);
    assert_eq!(batched.len(), 7);
    for (i, (image, got)) in images.iter().zip(&batched).enumerate() {
        let got = got.as_ref().expect("embeds");
        let want = m.embed_raw(image).expect("embeds");
        let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs() / (1.0 + w.abs())).fold(0f32, f32::max);
        assert!(worst < 1e-4, "image {i}: relative difference {worst}");
    }
    assert_ne!(batched[0].as_ref().expect("0"), batched[1].as_ref().expect("1"), "different images, different outputs");
    let side = m.info().input_size as usize;
    let four: Vec<f32> = (0..4 * 3 * side * side).map(|i| ((i % 89) as f32 - 44.0) / 40.0).collect();
    let ops = m.profile_preprocessed(four).expect("profiles the plan for 4");
    let core = ops.iter().find(|o| o.op == "AttentionCore").expect("the batch plan keeps the attention cores");
    assert_eq!(core.nodes, 2, "{ops:?}");
    let err = m.run_preprocessed(vec![0.0; 3 * 3 * side * side]).expect_err("no plan takes 3 images");
    assert!(format!("{err}").contains("[1, 2, 4]"), "{err}");
    let (matmuls, copies) = m.packed_weights();
    let single = ClipEncoder::load(&fixture_model()).expect("loads").packed_weights();
    if failrag_clip::own_matmul_kernel_available() {
        assert_eq!(matmuls, 3 * single.0, "every plan runs the agent's matmuls");
        assert_eq!(copies, single.1, "one packed copy of each weight across the three plans");
    }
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

/// Cameras embed from threads of their own into one encoder on a pool of two: on tract's matmuls, two passes at once
/// let a pool worker run the second pass nested inside the first's matmul, where tract's per-thread scratch space
/// is still borrowed (a panic, and an abort of the agent). One pass at a time, every embedding comes back, each the
/// one its image gets alone.
#[test]
fn concurrent_embeddings_from_several_threads_on_tracts_matmuls_all_come_back() {
    failrag_clip::configure_threads(2);
    for tract_matmul in [true, false] {
        let options = failrag_clip::LoadOptions { tract_matmul, ..Default::default() };
        let m = std::sync::Arc::new(ClipEncoder::load_with(&fixture_model(), &options).expect("loads"));
        let image =
            |i: u32| image::RgbImage::from_fn(96, 64, move |x, y| image::Rgb([(x * i % 256) as u8, y as u8, 9]));
        let alone: Vec<Vec<f32>> = (1..=3).map(|i| m.embed_raw(&image(i)).expect("embeds")).collect();
        let threads: Vec<_> = (1..=3u32)
            .map(|i| {
                let m = std::sync::Arc::clone(&m);
                std::thread::spawn(move || (0..40).map(|_| m.embed_raw(&image(i)).expect("embeds")).collect::<Vec<_>>())
            })
            .collect();
        for (i, t) in threads.into_iter().enumerate() {
            for got in t.join().expect("the thread's embeddings") {
                assert_eq!(got, alone[i], "tract_matmul {tract_matmul}: thread {i}");
            }
        }
    }
}
