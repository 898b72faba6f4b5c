//! The NNEF cache of decluttered models: written on the first load, used on the next, giving the same embeddings as
//! the ONNX path, and never served for a changed model file. On the bundled untrained encoder and, when
//! `../shared/conformance/clip/` is present, on every real-exporter graph.

use crate::fixture_model;
use failrag_clip::ClipEncoder;
use std::path::{Path, PathBuf};

fn image() -> image::RgbImage {
    image::RgbImage::from_fn(320, 240, |x, y| image::Rgb([(x % 200) as u8, (y % 180) as u8, ((x * y) % 250) as u8]))
}

fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|d| d.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    v.sort();
    v
}

fn round_trip(model: &Path) {
    let cache = tempfile::tempdir().expect("tempdir");
    let plain = ClipEncoder::load(model).expect("onnx load");
    let first = ClipEncoder::load_cached(model, Some(cache.path())).expect("load, writing the cache");
    let written = entries(cache.path());
    assert_eq!(written.iter().filter(|n| n.ends_with(".nnef.tar")).count(), 1, "{written:?}");
    assert!(written.iter().any(|n| n.ends_with(".json")), "{written:?}");
    let second = ClipEncoder::load_cached(model, Some(cache.path())).expect("load from the cache");
    assert_eq!(entries(cache.path()), written, "the entry is reused, not rewritten");
    let img = image();
    let (a, b, c) = (plain.embed(&img).expect("a"), first.embed(&img).expect("b"), second.embed(&img).expect("c"));
    assert_eq!(a, b);
    let max = a.iter().zip(&c).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(max <= 1e-6, "{}: cached model differs by {max}", model.display());
    assert_eq!(second.identity(), plain.identity(), "the identity (SHA-256) is the file's, not the cache's");
    assert_eq!(second.info().embedding_output, plain.info().embedding_output);
}

#[test]
fn the_cache_serves_the_same_model() {
    round_trip(&fixture_model());
    let dir =
        PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
            .join("../../shared/conformance/clip");
    match std::fs::read_dir(&dir) {
        Ok(d) => {
            let mut graphs: Vec<PathBuf> =
                d.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "onnx")).collect();
            graphs.sort();
            assert!(!graphs.is_empty());
            for g in graphs {
                round_trip(&g);
            }
        }
        Err(_) => crate::skip(&format!("{} is absent; the conformance graphs are not cached", dir.display())),
    }
}

#[test]
fn a_changed_model_file_is_never_served_from_a_stale_entry() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = dir.path().join("cache");
    let model = dir.path().join("m.onnx");
    std::fs::copy(fixture_model(), &model).expect("copy");
    let before = ClipEncoder::load_cached(&model, Some(&cache)).expect("load");
    // Same graph, other bytes: an unknown protobuf field appended changes the digest and the size.
    let mut bytes = std::fs::read(&model).expect("read");
    bytes.extend_from_slice(&[0xC0, 0x3E, 0x01]);
    std::fs::write(&model, bytes).expect("write");
    let after = ClipEncoder::load_cached(&model, Some(&cache)).expect("load");
    assert_ne!(before.identity().sha256, after.identity().sha256);
    assert_eq!(entries(&cache).iter().filter(|n| n.ends_with(".nnef.tar")).count(), 2, "a new entry for the new file");

    // A cache entry whose recorded digest is not the file's (same size and time, other content) is rebuilt.
    for name in entries(&cache).iter().filter(|n| n.ends_with(".json")) {
        let p = cache.join(name);
        let text = std::fs::read_to_string(&p).expect("info");
        std::fs::write(&p, text.replace(&after.identity().sha256, &"0".repeat(64))).expect("tamper");
    }
    let again = ClipEncoder::load_cached(&model, Some(&cache)).expect("load");
    assert_eq!(again.identity().sha256, after.identity().sha256);
    let fresh = entries(&cache)
        .into_iter()
        .filter(|n| n.ends_with(".json"))
        .map(|n| std::fs::read_to_string(cache.join(n)).expect("info"));
    assert!(
        fresh.into_iter().any(|t| t.contains(&after.identity().sha256)),
        "the rebuilt entry records the file's digest"
    );

    // An unreadable cache entry is ignored, not fatal.
    for name in entries(&cache).iter().filter(|n| n.ends_with(".nnef.tar")) {
        std::fs::write(cache.join(name), b"garbage").expect("corrupt");
    }
    assert!(ClipEncoder::load_cached(&model, Some(&cache)).is_ok());
}

/// An int8 file from `model quantize` runs with fused operators that have no NNEF form: it loads from its ONNX file
/// every time and leaves nothing in the cache directory (no half-written entry either).
#[test]
fn int8_files_are_not_cached() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let q = tmp.path().join("q.onnx");
    failrag_clip::quantize_file(&fixture_model(), &q).expect("quantizes");
    let cache = tmp.path().join("cache");
    let first = ClipEncoder::load_cached(&q, Some(&cache)).expect("loads");
    let second = ClipEncoder::load_cached(&q, Some(&cache)).expect("loads again");
    assert_eq!(entries(&cache), Vec::<String>::new());
    assert_eq!(first.embed(&image()).expect("a"), second.embed(&image()).expect("b"));
}
