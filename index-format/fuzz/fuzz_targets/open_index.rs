//! Any bytes handed to the reader: it must return an error or a usable index, never panic or read out of bounds;
//! and whatever it accepts must be searchable without panicking.
#![no_main]

use failrag_index::{Index, Metric, SearchFilter};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(mut map) = memmap2::MmapMut::map_anon(data.len().max(1)) else { return };
    map[..data.len()].copy_from_slice(data);
    let Ok(map) = map.make_read_only() else { return };
    // An anonymous mapping is at least as long as asked; the reader must use only the validated length.
    let Ok(index) = Index::from_map("fuzz".into(), map) else { return };
    let q = vec![0.5f32; index.dimension()];
    for metric in Metric::ALL {
        let _ = index.search(&q, 3, metric, &SearchFilter::default());
    }
    if let Some(op) = index.meta().operations.first() {
        let _ = index.search(&q, 2, Metric::Cosine, &SearchFilter { operation: Some(&op.name), rate_hz: Some(1.0) });
    }
    for i in 0..index.len().min(64) {
        let _ = index.vector(i);
        let _ = index.thumbnail(i);
    }
    let _ = index.content_id();
});
