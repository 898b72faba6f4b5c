//! Times `Index::search` for bench/search_vs_faiss.py: builds an index from raw vectors (not timed), maps it, then
//! serves timing requests, so the script can alternate it with its peers in rounds on one index: for each metric
//! name read from stdin (`cosine`, `l2`, `dot`) it runs every query once and prints one JSON line with the time of
//! each query and the hits.
//!
//!     search_bench VECTORS.f32 QUERIES.f32 DIM f32|f16 K OUT_DIR   (then metric names on stdin)

use failrag_index::*;
use std::io::BufRead;
use std::time::Instant;

fn read_f32(path: &str) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("reading {path}: {e}"));
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    if a.len() != 7 {
        eprintln!("usage: search_bench VECTORS.f32 QUERIES.f32 DIM f32|f16 K OUT_DIR  (then metric names on stdin)");
        std::process::exit(2);
    }
    let dim: usize = a[3].parse().expect("DIM");
    let element = if a[4] == "f16" { ElementType::F16 } else { ElementType::F32 };
    let k: usize = a[5].parse().expect("K");
    let vectors = read_f32(&a[1]);
    let queries = read_f32(&a[2]);
    let path = std::path::Path::new(&a[6]).join(format!("bench-{}.fidx", element.name()));
    let model = ModelIdentity { name: "bench".into(), sha256: "00".into(), input_size: 224, embedding_dim: dim as u32 };
    let comp = CompositionSettings {
        frames_per_window: 1,
        columns: 1,
        rows: 1,
        tile_width: 1,
        tile_height: 1,
        canvas_side: 1,
        background: [0; 3],
    };
    let ops = vec![OperationSettings { name: "op".into(), template_json: "{}".into(), composition: comp }];
    let mut w = IndexWriter::create(&path, model, ops, element).expect("create");
    for (i, v) in vectors.chunks_exact(dim).enumerate() {
        let rec = EntryRecord {
            operation: "op".into(),
            scenario: "s".into(),
            rate_hz: 1.0,
            instance: i.to_string(),
            ground_truth_json: String::new(),
        };
        w.push(rec, v, None).expect("push");
    }
    w.finish().expect("finish");
    drop(vectors);
    let idx = Index::open(&path).expect("open");
    let _ = std::fs::remove_file(&path); // the mapping stays valid; nothing is left behind if the script dies
    let filter = SearchFilter::default();
    for line in std::io::stdin().lock().lines() {
        let line = line.expect("stdin");
        let Some(metric) = Metric::parse(line.trim()) else {
            eprintln!("unknown metric {line:?}");
            std::process::exit(2);
        };
        // Warm the caches and the branch predictors once per request.
        let _ = idx.search(&queries[..dim], k, metric, &filter);
        let mut times = Vec::new();
        let mut results = Vec::new();
        for q in queries.chunks_exact(dim) {
            let t = Instant::now();
            let hits = idx.search(q, k, metric, &filter);
            times.push(t.elapsed().as_secs_f64() * 1e3);
            results.push(hits.iter().map(|h| h.entry).collect::<Vec<_>>());
        }
        println!("{{\"times_ms\": {times:?}, \"results\": {results:?}}}");
    }
}
