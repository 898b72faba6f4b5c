//! Times `Index::search` for bench/search_vs_faiss.py: builds an index from raw vectors (not timed), then runs each
//! query and prints one JSON object with the median time per query.
//!
//!     search_bench VECTORS.f32 QUERIES.f32 DIM f32|f16 cosine|l2 K OUT_DIR

use failrag_index::*;
use std::time::Instant;

fn read_f32(path: &str) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("reading {path}: {e}"));
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    if a.len() != 8 {
        eprintln!("usage: search_bench VECTORS.f32 QUERIES.f32 DIM f32|f16 cosine|l2|dot K OUT_DIR");
        std::process::exit(2);
    }
    let dim: usize = a[3].parse().expect("DIM");
    let element = if a[4] == "f16" { ElementType::F16 } else { ElementType::F32 };
    let metric = Metric::parse(&a[5]).expect("metric");
    let k: usize = a[6].parse().expect("K");
    let vectors = read_f32(&a[1]);
    let queries = read_f32(&a[2]);
    let path = std::path::Path::new(&a[7]).join(format!("bench-{}.fidx", element.name()));
    let model = ModelIdentity { name: "bench".into(), sha256: "00".into(), input_size: 224, embedding_dim: dim as u32 };
    let comp = CompositionSettings { frames_per_window: 1, columns: 1, rows: 1, tile_width: 1, tile_height: 1, canvas_side: 1, background: [0; 3] };
    let ops = vec![OperationSettings { name: "op".into(), template_json: "{}".into(), composition: comp }];
    let mut w = IndexWriter::create(&path, model, ops, element).expect("create");
    for (i, v) in vectors.chunks_exact(dim).enumerate() {
        let rec = EntryRecord { operation: "op".into(), scenario: "s".into(), rate_hz: 1.0, instance: i.to_string(), ground_truth_json: String::new() };
        w.push(rec, v, None).expect("push");
    }
    w.finish().expect("finish");
    let idx = Index::open(&path).expect("open");
    let filter = SearchFilter::default();
    // Warm the page cache and the branch predictors once.
    let _ = idx.search(&queries[..dim], k, metric, &filter);
    let mut times = Vec::new();
    let mut results = Vec::new();
    for q in queries.chunks_exact(dim) {
        let t = Instant::now();
        let hits = idx.search(q, k, metric, &filter);
        times.push(t.elapsed().as_secs_f64() * 1e3);
        results.push(hits.iter().map(|h| h.entry).collect::<Vec<_>>());
    }
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    println!("{{\"median_ms\": {median}, \"queries\": {}, \"results\": {:?}}}", times.len(), results);
    let _ = std::fs::remove_file(&path);
}
