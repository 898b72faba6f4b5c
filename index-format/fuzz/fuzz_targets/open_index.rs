//! Any bytes handed to the reader: it must return an error or a usable index, never panic or read out of bounds;
//! and whatever it accepts must be searchable without panicking.
//!
//! Inputs whose first byte is odd are "resealed" first: the rest is taken as a file whose header, table and section
//! checksums are recomputed, so mutations get past the checksums to the structural checks behind them.
#![no_main]

use failrag_index::{Index, Metric, SearchFilter};
use libfuzzer_sys::fuzz_target;

fn crc_into(b: &mut [u8], at: usize, range: std::ops::Range<usize>) {
    if range.end <= b.len() && at + 4 <= b.len() && range.start <= range.end {
        let crc = crc32(&b[range]);
        b[at..at + 4].copy_from_slice(&crc.to_le_bytes());
    }
}

/// CRC-32 (IEEE), bitwise: independent of the crate under test.
fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &byte in data {
        crc ^= byte as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

fn reseal(mut b: Vec<u8>) -> Vec<u8> {
    if b.len() < 64 {
        return b;
    }
    let sections = u32::from_le_bytes([b[20], b[21], b[22], b[23]]).min(64) as usize;
    let table = 64..64 + sections * 32;
    if table.end <= b.len() {
        for i in 0..sections {
            let e = 64 + i * 32;
            let off = u64::from_le_bytes(b[e + 8..e + 16].try_into().unwrap_or([0; 8]));
            let len = u64::from_le_bytes(b[e + 16..e + 24].try_into().unwrap_or([0; 8]));
            if let Some(end) = off.checked_add(len) {
                if end <= b.len() as u64 {
                    crc_into(&mut b, e + 24, off as usize..end as usize);
                }
            }
        }
        crc_into(&mut b, 40, table);
    }
    crc_into(&mut b, 60, 0..60);
    b
}

fuzz_target!(|data: &[u8]| {
    let bytes = match data.split_first() {
        Some((flag, rest)) if flag & 1 == 1 => reseal(rest.to_vec()),
        Some((_, rest)) => rest.to_vec(),
        None => return,
    };
    let Ok(mut map) = memmap2::MmapMut::map_anon(bytes.len().max(1)) else { return };
    map[..bytes.len()].copy_from_slice(&bytes);
    let Ok(map) = map.make_read_only() else { return };
    let Ok(index) = Index::from_map("fuzz".into(), map) else { return };
    let q = vec![0.5f32; index.dimension()];
    for metric in Metric::ALL {
        let _ = index.search(&q, 3, metric, &SearchFilter::default());
    }
    if let Some(op) = index.meta().operations.first() {
        let _ = index.search(&q, 2, Metric::Cosine, &SearchFilter { operation: Some(&op.name), rate_hz: Some(1.0) });
    }
    let _ = index.embeddings().prepare(q.clone());
    for i in 0..index.len().min(64) {
        let _ = index.vector(i);
        let _ = index.thumbnail(i);
        if let Some(r) = index.records().get(i) {
            let _ = index.composition(&r.operation, r.rate_hz);
        }
        let _ = index.frame_vectors(i);
        let _ = index.frames_distance(&[q.clone(), q.clone()], i, Metric::Cosine, 1);
    }
    let _ = index.search_frames(&[q.clone()], 3, Metric::L2, &SearchFilter::default(), 1);
    let _ = index.content_id();
});
