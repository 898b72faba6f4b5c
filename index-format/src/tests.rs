//! Format, reader and search tests. Hostile files are made by editing a valid file and resealing its checksums, so
//! each test reaches the check it is about instead of stopping at the first checksum.

use crate::format::*;
use crate::reader::{u32_at, u64_at};
use crate::*;
use proptest::prelude::*;
use std::path::{Path, PathBuf};

fn model(dim: u32) -> ModelIdentity {
    ModelIdentity { name: "m.onnx".into(), sha256: "ab".repeat(32), input_size: 224, embedding_dim: dim }
}

fn operations() -> Vec<OperationSettings> {
    let comp = CompositionSettings {
        frames_per_window: 4,
        columns: 2,
        rows: 2,
        tile_width: 160,
        tile_height: 120,
        canvas_side: 320,
        background: [0, 0, 0],
    };
    ["pick", "place"]
        .iter()
        .map(|n| OperationSettings { name: n.to_string(), template_json: "{}".into(), composition: comp.clone() })
        .collect()
}

fn record(op: &str, scenario: &str, rate: f32) -> EntryRecord {
    EntryRecord {
        operation: op.into(),
        scenario: scenario.into(),
        rate_hz: rate,
        instance: "i0".into(),
        ground_truth_json: "{}".into(),
    }
}

/// Three unit vectors of dimension 4 in "pick" (thumbnails on entries 0 and 2), one in "place".
fn write_small(path: &Path, element: ElementType) {
    let mut w = IndexWriter::create(path, model(4), operations(), element).expect("create");
    for (i, s) in ["normal", "dropped", "flipped"].iter().enumerate() {
        let mut v = [0.0f32; 4];
        v[i] = 1.0;
        let thumb = (i != 1).then(|| vec![0xFF, 0xD8, i as u8, 0xFF, 0xD9]);
        w.push(record("pick", s, 2.0), &v, thumb.as_deref()).expect("push");
    }
    w.push(record("place", "normal", 0.5), &[0.5, 0.5, 0.5, 0.5], None).expect("push");
    w.finish().expect("finish");
}

fn small_bytes(element: ElementType) -> Vec<u8> {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("a.fidx");
    write_small(&p, element);
    std::fs::read(&p).expect("read")
}

fn open_bytes(bytes: &[u8]) -> Result<Index, IndexError> {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("x.fidx");
    std::fs::write(&p, bytes).expect("write");
    Index::open(&p)
}

/// Recomputes the table and header checksums after an edit.
fn reseal(mut b: Vec<u8>) -> Vec<u8> {
    let n = u32_at(&b, 20) as usize;
    let table = 64..64 + n * 32;
    let crc = crc32fast::hash(&b[table]);
    b[40..44].copy_from_slice(&crc.to_le_bytes());
    let crc = crc32fast::hash(&b[..60]);
    b[60..64].copy_from_slice(&crc.to_le_bytes());
    b
}

/// Position of the table entry of section `kind`.
fn entry_of(b: &[u8], kind: u32) -> usize {
    let n = u32_at(b, 20) as usize;
    (0..n).map(|i| 64 + i * 32).find(|&e| u32_at(b, e) == kind).expect("section present")
}

#[test]
fn round_trip_f32_and_f16() {
    for element in [ElementType::F32, ElementType::F16] {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.fidx");
        write_small(&p, element);
        let idx = Index::open(&p).expect("open");
        assert_eq!(idx.len(), 4);
        assert_eq!(idx.dimension(), 4);
        assert_eq!(idx.element_type(), element);
        assert_eq!(idx.vector(1), Some(vec![0.0, 1.0, 0.0, 0.0]));
        assert_eq!(idx.vector(4), None);
        assert_eq!(idx.records()[2].scenario, "flipped");
        assert_eq!(idx.thumbnail(0), Some(&[0xFF, 0xD8, 0, 0xFF, 0xD9][..]));
        assert_eq!(idx.thumbnail(1), None);
        assert_eq!(idx.thumbnail(2).map(|t| t[2]), Some(2));
        assert_eq!(idx.thumbnail(99), None);
        assert!((idx.norms()[3] - 1.0).abs() < 1e-6);
        assert_eq!(std::fs::read_dir(dir.path()).expect("ls").count(), 1, "no temporary file left behind");
    }
    assert_eq!(small_bytes(ElementType::F32), small_bytes(ElementType::F32), "deterministic bytes");
    let vec_len = |b: &[u8]| u64_at(b, entry_of(b, kind::VECTORS) + 16);
    assert_eq!(
        vec_len(&small_bytes(ElementType::F16)) * 2,
        vec_len(&small_bytes(ElementType::F32)),
        "f16 halves the vectors"
    );
}

/// `Index::read` serves its own copy: the same index as `open`, and untouched when the file is truncated and
/// rewritten in place afterwards (under `open`'s mapping that search would die of SIGBUS). Empty files and garbage
/// are refused as `open` refuses them.
#[test]
fn a_read_index_survives_its_file_being_rewritten_in_place() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("a.fidx");
    write_small(&p, ElementType::F32);
    let mapped = Index::open(&p).expect("open");
    let read = Index::read(&p).expect("read");
    assert_eq!(read.content_id(), mapped.content_id());
    assert_eq!(read.records(), mapped.records());
    drop(mapped);
    std::fs::OpenOptions::new().write(true).open(&p).expect("open").set_len(0).expect("truncate");
    let hits = read.search(&[0.0, 1.0, 0.0, 0.0], 1, Metric::Cosine, &SearchFilter { operation: None, rate_hz: None });
    assert_eq!(hits.first().map(|h| h.entry), Some(1), "the copy still answers");
    assert_eq!(read.vector(1), Some(vec![0.0, 1.0, 0.0, 0.0]));
    assert!(matches!(Index::read(&p), Err(IndexError::TooShort { len: 0 })));
    std::fs::write(&p, b"FAILRAGX and no more").expect("write");
    assert!(Index::read(&p).is_err());
}

#[test]
fn an_unfinished_writer_leaves_the_target_alone() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("a.fidx");
    write_small(&p, ElementType::F32);
    let before = std::fs::read(&p).expect("read");
    {
        let mut w = IndexWriter::create(&p, model(4), operations(), ElementType::F32).expect("create");
        w.push(record("pick", "x", 2.0), &[1.0, 0.0, 0.0, 0.0], None).expect("push");
        // dropped without finish: a crash or an error half-way
    }
    assert_eq!(std::fs::read(&p).expect("read"), before);
    assert_eq!(std::fs::read_dir(dir.path()).expect("ls").count(), 1);
    let w = IndexWriter::create(&p, model(4), operations(), ElementType::F32).expect("create");
    assert!(matches!(w.finish(), Err(WriteError::Empty)));
    assert_eq!(std::fs::read(&p).expect("read"), before);
}

#[test]
fn the_writer_refuses_bad_entries() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut w =
        IndexWriter::create(&dir.path().join("a.fidx"), model(4), operations(), ElementType::F16).expect("create");
    assert!(matches!(w.push(record("pick", "x", 1.0), &[1.0; 3], None), Err(WriteError::Dimension { got: 3, .. })));
    assert!(matches!(w.push(record("pick", "x", 1.0), &[f32::NAN; 4], None), Err(WriteError::NonFinite { .. })));
    assert!(
        matches!(w.push(record("pick", "x", 1.0), &[1e6; 4], None), Err(WriteError::NonFinite { .. })),
        "f16 overflow"
    );
    assert!(matches!(w.push(record("weld", "x", 1.0), &[1.0; 4], None), Err(WriteError::UnknownOperation { .. })));
}

#[test]
fn every_truncation_is_an_error() {
    let bytes = small_bytes(ElementType::F32);
    for len in 0..bytes.len() {
        assert!(open_bytes(&bytes[..len]).is_err(), "truncation to {len} bytes accepted");
    }
}

/// Which bytes of a file the header, the section table and the sections claim; the rest is padding.
fn covered_bytes(bytes: &[u8]) -> Vec<bool> {
    let n = u32_at(bytes, 20) as usize;
    let mut covered = vec![false; bytes.len()];
    covered[..64 + n * 32].iter_mut().for_each(|c| *c = true);
    for i in 0..n {
        let e = 64 + i * 32;
        let (off, len) = (u64_at(bytes, e + 8) as usize, u64_at(bytes, e + 16) as usize);
        covered[off..off + len].iter_mut().for_each(|c| *c = true);
    }
    covered
}

#[test]
fn every_bit_flip_outside_padding_is_an_error() {
    let bytes = small_bytes(ElementType::F16);
    let covered = covered_bytes(&bytes);
    // Reserved header bytes 44..60 are covered by the header checksum too.
    let mut flipped = 0;
    for pos in (0..bytes.len()).filter(|&p| covered[p]) {
        let mut b = bytes.clone();
        b[pos] ^= 0x08;
        assert!(open_bytes(&b).is_err(), "bit flip at byte {pos} accepted");
        flipped += 1;
    }
    assert!(flipped > 300);
}

/// Padding carries no checksum, so `open` accepts a changed padding byte; `check_padding` (what `index verify`
/// runs) refuses every one of them, and a sound file passes.
#[test]
fn every_changed_padding_byte_is_found_by_check_padding() {
    let bytes = small_bytes(ElementType::F16);
    let covered = covered_bytes(&bytes);
    open_bytes(&bytes).expect("sound").check_padding().expect("zero padding");
    let padding: Vec<usize> = (0..bytes.len()).filter(|&p| !covered[p]).collect();
    assert!(padding.len() > 10, "the small file has padding between its sections");
    for &pos in &padding {
        let mut b = bytes.clone();
        b[pos] = 0x5A;
        let idx = open_bytes(&b).expect("padding is covered by no checksum");
        match idx.check_padding() {
            Err(IndexError::NonZeroPadding { offset, value: 0x5A }) => assert_eq!(offset as usize, pos),
            other => panic!("changed padding byte {pos}: {other:?}"),
        }
    }
}

#[test]
fn hostile_headers_and_tables_are_named() {
    let bytes = small_bytes(ElementType::F32);
    let mut huge = bytes.clone();
    huge[24..32].copy_from_slice(&u64::MAX.to_le_bytes());
    assert!(matches!(
        open_bytes(&reseal(huge)),
        Err(IndexError::SectionLength { section: "vectors", expected: None, .. })
    ));

    let mut far = bytes.clone();
    let e = entry_of(&far, kind::VECTORS);
    far[e + 8..e + 16].copy_from_slice(&(u64::MAX - 4).to_le_bytes());
    assert!(matches!(open_bytes(&reseal(far)), Err(IndexError::SectionBounds { section: "vectors", .. })));

    let mut overlap = bytes.clone();
    let (v, n) = (entry_of(&overlap, kind::VECTORS), entry_of(&overlap, kind::NORMS));
    let vec_off = overlap[v + 8..v + 16].to_vec();
    overlap[n + 8..n + 16].copy_from_slice(&vec_off);
    assert!(matches!(open_bytes(&reseal(overlap)), Err(IndexError::SectionsOverlap { .. })));

    let mut dup = bytes.clone();
    let n = entry_of(&dup, kind::NORMS);
    dup[n..n + 4].copy_from_slice(&kind::VECTORS.to_le_bytes());
    assert!(matches!(
        open_bytes(&reseal(dup)),
        Err(IndexError::DuplicateSection("vectors") | IndexError::SectionsOverlap { .. })
    ));

    let mut major = bytes.clone();
    major[8..10].copy_from_slice(&7u16.to_le_bytes());
    assert!(matches!(open_bytes(&reseal(major)), Err(IndexError::MajorVersion { found: 7 })));

    let mut sections = bytes.clone();
    sections[20..24].copy_from_slice(&1000u32.to_le_bytes());
    let crc = crc32fast::hash(&sections[..60]);
    sections[60..64].copy_from_slice(&crc.to_le_bytes());
    assert!(matches!(open_bytes(&sections), Err(IndexError::SectionCount(1000))));

    let mut elem = bytes.clone();
    elem[12..16].copy_from_slice(&9u32.to_le_bytes());
    assert!(matches!(open_bytes(&reseal(elem)), Err(IndexError::ElementType(9))));

    let mut table = bytes.clone();
    table[70] ^= 1;
    assert!(matches!(open_bytes(&table), Err(IndexError::TableChecksum)));

    assert!(matches!(open_bytes(&[b'x'; 200]), Err(IndexError::Magic)));
    assert!(matches!(open_bytes(b"FAILRAGX"), Err(IndexError::TooShort { len: 8 })));
}

#[test]
fn unknown_sections_optional_skipped_required_refused() {
    let bytes = small_bytes(ElementType::F32);
    // Turn the (optional) thumbnail section into an unknown optional kind: the file still opens.
    let mut optional = bytes.clone();
    let t = entry_of(&optional, kind::THUMBNAILS);
    optional[t..t + 4].copy_from_slice(&900u32.to_le_bytes());
    let idx = open_bytes(&reseal(optional.clone())).expect("unknown optional section is skipped");
    assert!(!idx.has_thumbnails());
    // The same section marked required: refused, with its kind named.
    optional[t + 4..t + 8].copy_from_slice(&FLAG_REQUIRED.to_le_bytes());
    assert!(matches!(open_bytes(&reseal(optional)), Err(IndexError::UnknownRequiredSection(900))));
    // A required section missing.
    let mut missing = bytes.clone();
    let n = entry_of(&missing, kind::NORMS);
    missing[n..n + 4].copy_from_slice(&901u32.to_le_bytes());
    assert!(matches!(open_bytes(&reseal(missing)), Err(IndexError::UnknownRequiredSection(901))));
}

#[test]
fn impossible_composition_settings_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("c.fidx");
    let mut ops = operations();
    ops[0].composition.columns = 0; // a compositor would divide by zero
    let mut w = IndexWriter::create(&p, model(4), ops, ElementType::F32).expect("create");
    w.push(record("pick", "s", 1.0), &[1.0, 0.0, 0.0, 0.0], None).expect("push");
    w.finish().expect("finish");
    assert!(matches!(Index::open(&p), Err(IndexError::BadComposition { .. })));
    let mut ops = operations();
    ops[1].composition.canvas_side = u32::MAX; // an unbounded allocation
    let mut w = IndexWriter::create(&p, model(4), ops, ElementType::F32).expect("create");
    w.push(record("pick", "s", 1.0), &[1.0, 0.0, 0.0, 0.0], None).expect("push");
    w.finish().expect("finish");
    assert!(matches!(Index::open(&p), Err(IndexError::BadComposition { .. })));
}

fn per_rate_settings() -> IndexSettings {
    let mut comp = operations()[0].composition.clone();
    comp.frames_per_window = 9;
    comp.columns = 3;
    comp.rows = 3;
    comp.tile_width = 100;
    comp.tile_height = 75;
    IndexSettings {
        embeddings: Embeddings::Raw,
        rate_compositions: vec![RateComposition { operation: "pick".into(), rate_hz: 2.0, composition: comp }],
    }
}

fn write_with_settings(path: &Path, settings: IndexSettings) -> Result<(), WriteError> {
    let w = IndexWriter::create(path, model(4), operations(), ElementType::F32)?;
    let mut w = w.with_settings(settings)?;
    w.push(record("pick", "s", 2.0), &[3.0, 0.0, 0.0, 0.0], None)?;
    w.push(record("pick", "s", 0.5), &[0.0, 2.0, 0.0, 0.0], None)?;
    w.finish()
}

#[test]
fn settings_round_trip_and_default_to_unit_vectors_and_one_composition() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("s.fidx");
    write_with_settings(&p, per_rate_settings()).expect("write");
    let idx = Index::open(&p).expect("open");
    assert_eq!(idx.minor_version(), FORMAT_MINOR);
    assert_eq!(idx.embeddings(), Embeddings::Raw);
    assert_eq!(idx.settings(), &per_rate_settings());
    assert_eq!(idx.composition("pick", 2.0).map(|c| c.frames_per_window), Some(9), "the rate's own");
    assert_eq!(idx.composition("pick", 2.00001).map(|c| c.frames_per_window), Some(9), "same rate in decimals");
    assert_eq!(idx.composition("pick", 0.5).map(|c| c.frames_per_window), Some(4), "the operation's");
    assert_eq!(idx.composition("place", 2.0).map(|c| c.frames_per_window), Some(4));
    assert_eq!(idx.composition("weld", 2.0), None);
    assert!((idx.norms()[0] - 3.0).abs() < 1e-6, "raw vectors keep their norm");
    let b = std::fs::read(&p).expect("read");
    let e = entry_of(&b, kind::SETTINGS);
    assert_eq!(u32_at(&b, e + 4), FLAG_REQUIRED, "non-default settings are required");

    // A file with the default settings marks the section optional, so a 1.0 reader (which skips it) reads it
    // right; and a file without the section (as 1.0 wrote them) means the defaults.
    let small = small_bytes(ElementType::F32);
    let e = entry_of(&small, kind::SETTINGS);
    assert_eq!(u32_at(&small, e + 4), 0);
    let mut old = small.clone();
    old[e..e + 4].copy_from_slice(&902u32.to_le_bytes());
    let idx = open_bytes(&reseal(old)).expect("no settings section");
    assert_eq!(idx.settings(), &IndexSettings::default());
    assert_eq!(idx.embeddings(), Embeddings::Unit);
    assert_eq!(idx.composition("pick", 2.0), Some(&operations()[0].composition));
    // What a 1.0 reader does with a raw or per-rate file: it does not know kind 6, and the section is required.
    let mut newer = b.clone();
    newer[e..e + 4].copy_from_slice(&902u32.to_le_bytes());
    assert!(matches!(open_bytes(&reseal(newer)), Err(IndexError::UnknownRequiredSection(902))));
}

#[test]
fn bad_settings_are_refused_by_the_writer_and_the_reader() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("s.fidx");
    let mut unknown = per_rate_settings();
    unknown.rate_compositions[0].operation = "weld".into();
    assert!(matches!(write_with_settings(&p, unknown), Err(WriteError::UnknownRateOperation(_))));
    let mut twice = per_rate_settings();
    let mut again = twice.rate_compositions[0].clone();
    again.rate_hz = 2.00001;
    twice.rate_compositions.push(again);
    assert!(matches!(write_with_settings(&p, twice), Err(WriteError::DuplicateRate { .. })));
    assert!(!p.exists(), "nothing written");

    // The reader checks what a writer in another language might get wrong.
    let mut impossible = per_rate_settings();
    impossible.rate_compositions[0].composition.rows = 1; // 3 cells for 9 frames
    write_with_settings(&p, impossible).expect("this writer leaves composition checks to the reader");
    assert!(matches!(Index::open(&p), Err(IndexError::BadComposition { operation, .. }) if operation == "pick"));
    let mut no_rate = per_rate_settings();
    no_rate.rate_compositions[0].rate_hz = f32::NAN;
    write_with_settings(&p, no_rate).expect("write");
    assert!(matches!(Index::open(&p), Err(IndexError::BadComposition { .. })));
    // Undecodable settings bytes.
    write_with_settings(&p, per_rate_settings()).expect("write");
    let mut b = std::fs::read(&p).expect("read");
    let e = entry_of(&b, kind::SETTINGS);
    let (off, len) = (u64_at(&b, e + 8) as usize, u64_at(&b, e + 16) as usize);
    b[off] = 7; // no such Embeddings variant
    let crc = crc32fast::hash(&b[off..off + len]);
    b[e + 24..e + 28].copy_from_slice(&crc.to_le_bytes());
    assert!(matches!(open_bytes(&reseal(b)), Err(IndexError::Decode { section: "settings", .. })));
}

#[test]
fn unit_preparation_scales_to_one_and_raw_leaves_the_vector() {
    let v = Embeddings::Unit.prepare(vec![3.0, 4.0]);
    assert!((v[0] - 0.6).abs() < 1e-7 && (v[1] - 0.8).abs() < 1e-7);
    assert_eq!(Embeddings::Raw.prepare(vec![3.0, 4.0]), vec![3.0, 4.0]);
    assert_eq!(Embeddings::Unit.prepare(vec![0.0, 0.0]), vec![0.0, 0.0]);
    assert_eq!(Embeddings::parse(" Raw "), Some(Embeddings::Raw));
    assert_eq!(Embeddings::parse("normalised"), None);
    assert!(same_rate(0.05, 0.05000001) && !same_rate(0.05, 0.06) && !same_rate(2.0, 2.5));
}

#[test]
fn a_wrong_model_digest_is_refused() {
    let idx = open_bytes(&small_bytes(ElementType::F32)).expect("open");
    assert!(idx.check_model(&"ab".repeat(32)).is_ok());
    let err = idx.check_model(&"cd".repeat(32)).expect_err("other model");
    assert!(err.to_string().contains("m.onnx"), "{err}");
}

#[test]
fn search_every_metric_and_filters() {
    for element in [ElementType::F32, ElementType::F16] {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.fidx");
        write_small(&p, element);
        let idx = Index::open(&p).expect("open");
        let pick = SearchFilter { operation: Some("pick"), rate_hz: None };
        let q = [0.1, 0.9, 0.05, 0.0];
        for m in Metric::ALL {
            let hits = idx.search(&q, 2, m, &pick);
            assert_eq!(hits.iter().map(|h| h.entry).collect::<Vec<_>>(), vec![1, 0], "{m:?} {element:?}");
        }
        assert!(idx.search(&q, 3, Metric::Cosine, &SearchFilter { operation: Some("weld"), rate_hz: None }).is_empty());
        assert!(idx
            .search(&q, 3, Metric::Cosine, &SearchFilter { operation: Some("pick"), rate_hz: Some(1.0) })
            .is_empty());
        let place = idx.search(&q, 3, Metric::Cosine, &SearchFilter { operation: Some("place"), rate_hz: Some(0.5) });
        assert_eq!(place.len(), 1);
        assert!(idx.search(&[1.0, 0.0], 3, Metric::Cosine, &pick).is_empty());
        assert!(idx.search(&[f32::NAN, 0.0, 0.0, 0.0], 3, Metric::Cosine, &pick).is_empty());
        assert!(idx.search(&[1.0, 0.0, 0.0, 0.0], 1, Metric::Cosine, &pick)[0].distance.abs() < 1e-6);
    }
}

/// The reference: every distance in f64, sorted, no tricks.
fn naive(rows: &[Vec<f32>], q: &[f32], metric: Metric) -> Vec<(usize, f64)> {
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum::<f64>();
    let mut d: Vec<(usize, f64)> = rows
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let v = match metric {
                Metric::Cosine => {
                    let n = (dot(q, q) * dot(e, e)).sqrt();
                    if n > 0.0 {
                        1.0 - dot(q, e) / n
                    } else {
                        1.0
                    }
                }
                Metric::L2 => q.iter().zip(e).map(|(a, b)| (*a as f64 - *b as f64).powi(2)).sum::<f64>().sqrt(),
                Metric::Dot => -dot(q, e),
            };
            (i, v)
        })
        .collect();
    d.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    d
}

fn build(dir: &Path, rows: &[Vec<f32>], element: ElementType) -> PathBuf {
    let p = dir.join("p.fidx");
    let dim = rows[0].len() as u32;
    let mut w = IndexWriter::create(&p, model(dim), operations(), element).expect("create");
    for r in rows {
        w.push(record("pick", "s", 1.0), r, None).expect("push");
    }
    w.finish().expect("finish");
    p
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn search_equals_the_naive_reference(
        dim in 1usize..70,
        n in 1usize..60,
        k in 1usize..8,
        seed in any::<u64>(),
        metric_ix in 0usize..3,
        f16 in any::<bool>(),
    ) {
        let mut state = seed | 1;
        let mut next = || { state ^= state << 13; state ^= state >> 7; state ^= state << 17; ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0 };
        let rows: Vec<Vec<f32>> = (0..n).map(|_| (0..dim).map(|_| next()).collect()).collect();
        let q: Vec<f32> = (0..dim).map(|_| next()).collect();
        let element = if f16 { ElementType::F16 } else { ElementType::F32 };
        let metric = Metric::ALL[metric_ix];
        let dir = tempfile::tempdir().expect("tempdir");
        let idx = Index::open(&build(dir.path(), &rows, element)).expect("open");
        // The reference sees what is stored (f16-rounded rows when stored as f16).
        let stored: Vec<Vec<f32>> = (0..n).map(|i| idx.vector(i).expect("row")).collect();
        let want = naive(&stored, &q, metric);
        let got = idx.search(&q, k, metric, &SearchFilter::default());
        prop_assert_eq!(got.len(), k.min(n));
        let tol = 1e-4 * (1.0 + dim as f64).sqrt();
        let kth = want[got.len() - 1].1;
        for (rank, hit) in got.iter().enumerate() {
            let reference = want.iter().find(|(i, _)| *i == hit.entry).map(|(_, d)| *d).expect("entry exists");
            prop_assert!((hit.distance as f64 - reference).abs() <= tol, "distance {} vs {}", hit.distance, reference);
            prop_assert!(reference <= kth + tol, "entry {} ranked {} is not among the true top-k", hit.entry, rank);
            prop_assert!((want[rank].1 - hit.distance as f64).abs() <= tol, "rank {} distance", rank);
        }
    }
}

/// "pick" entries with 3 frame vectors each (dimension 4): entry 0's frames are e0, e1, e2; entry 1's e2, e1, e0;
/// entry 2 has none (a composed-image instance).
fn write_with_frames(path: &Path, element: ElementType) {
    let e = |i: usize| {
        let mut v = vec![0.0f32; 4];
        v[i] = 1.0;
        v
    };
    let mut w = IndexWriter::create(path, model(4), operations(), element).expect("create");
    w.push_with_frames(record("pick", "forward", 2.0), &e(3), &[e(0), e(1), e(2)], None).expect("push");
    w.push_with_frames(record("pick", "backward", 2.0), &e(3), &[e(2), e(1), e(0)], None).expect("push");
    w.push(record("pick", "composed", 2.0), &e(3), None).expect("push");
    w.finish().expect("finish");
}

#[test]
fn frame_vectors_round_trip_and_are_searched_time_aligned_with_a_shift() {
    for element in [ElementType::F32, ElementType::F16] {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("f.fidx");
        write_with_frames(&p, element);
        let idx = Index::open(&p).expect("open");
        assert!(idx.has_frame_vectors());
        assert_eq!((idx.frame_count(0), idx.frame_count(1), idx.frame_count(2), idx.frame_count(9)), (3, 3, 0, 0));
        let e = |i: usize| {
            let mut v = vec![0.0f32; 4];
            v[i] = 1.0;
            v
        };
        // The same sequence: distance 0 to "forward"; "backward" matches only in the middle frame.
        let hits = idx.search_frames(&[e(0), e(1), e(2)], 5, Metric::Cosine, &SearchFilter::default(), 0);
        assert_eq!(hits.iter().map(|h| h.entry).collect::<Vec<_>>(), [0, 1], "the composed entry has no frames");
        assert!(hits[0].distance.abs() < 1e-6);
        assert!((hits[1].distance - 2.0 / 3.0).abs() < 1e-6, "{:?}", hits[1]);
        // One frame late (the first frame missed, one more at the end): no exact match without the shift, exact
        // over the overlap with a shift of 1.
        let late = [e(1), e(2), e(3)];
        let strict = idx.frames_distance(&late, 0, Metric::Cosine, 0).expect("distance");
        let shifted = idx.frames_distance(&late, 0, Metric::Cosine, 1).expect("distance");
        assert!(strict > 0.5 && shifted.abs() < 1e-6, "strict {strict}, shifted {shifted}");
        assert_eq!(idx.frames_distance(&late, 2, Metric::Cosine, 1), None);
        // Dynamic time warping aligns a window that dwells on a frame (a pause), as no whole-window shift can; the
        // same frames are 0 apart.
        let same = idx.frames_distance_aligned(&[e(0), e(1), e(2)], 0, Metric::Cosine, FrameAlignment::Dtw);
        assert!(same.expect("distance").abs() < 1e-6, "{same:?}");
        let paused = [e(0), e(0), e(0), e(1), e(2)];
        let dtw = idx.frames_distance_aligned(&paused, 0, Metric::Cosine, FrameAlignment::Dtw).expect("distance");
        let shift = idx.frames_distance(&paused, 0, Metric::Cosine, 1).expect("distance");
        assert!(dtw < 0.25 * shift, "a pause is aligned away: dtw {dtw}, shift {shift}");
        let hits = idx.search_frames_aligned(&paused, 1, Metric::Cosine, &SearchFilter::default(), FrameAlignment::Dtw);
        assert_eq!(hits[0].entry, 0);
        assert!(idx.search_frames(&[vec![f32::NAN; 4]], 3, Metric::L2, &SearchFilter::default(), 1).is_empty());
        assert!(idx
            .search_frames(&[e(0)], 3, Metric::L2, &SearchFilter { operation: Some("weld"), rate_hz: None }, 1)
            .is_empty());
    }
    // An index without frames: composite search only.
    let small = open_bytes(&small_bytes(ElementType::F32)).expect("open");
    assert!(!small.has_frame_vectors());
    assert_eq!(small.frame_count(0), 0);
}

#[test]
fn a_bad_frame_vectors_table_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("f.fidx");
    write_with_frames(&p, ElementType::F32);
    let b = std::fs::read(&p).expect("read");
    let e = entry_of(&b, kind::FRAME_VECTORS);
    let (off, len) = (u64_at(&b, e + 8) as usize, u64_at(&b, e + 16) as usize);
    let reseal_section = |mut b: Vec<u8>| {
        let crc = crc32fast::hash(&b[off..off + len]);
        b[e + 24..e + 28].copy_from_slice(&crc.to_le_bytes());
        reseal(b)
    };
    // Offsets that go backwards.
    let mut backwards = b.clone();
    backwards[off + 24..off + 32].copy_from_slice(&1u64.to_le_bytes()); // offsets 0, 3, 1, 6
    assert!(matches!(open_bytes(&reseal_section(backwards)), Err(IndexError::FrameTable { .. })));
    // A total that does not fit the section.
    let mut too_many = b.clone();
    too_many[off + 8 + 3 * 8..off + 8 + 4 * 8].copy_from_slice(&7u64.to_le_bytes());
    assert!(matches!(open_bytes(&reseal_section(too_many)), Err(IndexError::FrameTable { .. })));
    // The wrong entry count.
    let mut count = b.clone();
    count[off..off + 8].copy_from_slice(&2u64.to_le_bytes());
    assert!(matches!(open_bytes(&reseal_section(count)), Err(IndexError::FrameTable { entry: 0 })));
    // The writer refuses a frame of the wrong size.
    let mut w = IndexWriter::create(&p, model(4), operations(), ElementType::F32).expect("create");
    let err = w.push_with_frames(record("pick", "x", 1.0), &[1.0; 4], &[vec![1.0; 3]], None).expect_err("3 dims");
    assert!(matches!(err, WriteError::FrameVector { frame: 0, got: 3, .. }));
}

#[test]
fn non_finite_elements_are_refused_and_overflowing_queries_find_nothing() {
    // A NaN written into the vectors behind valid checksums (the stored norm stays finite): refused at open.
    let b = small_bytes(ElementType::F32);
    let e = entry_of(&b, kind::VECTORS);
    let (off, len) = (u64_at(&b, e + 8) as usize, u64_at(&b, e + 16) as usize);
    let mut nan = b.clone();
    nan[off + 4 * 5..off + 4 * 6].copy_from_slice(&f32::NAN.to_le_bytes()); // entry 1, element 1
    let crc = crc32fast::hash(&nan[off..off + len]);
    nan[e + 24..e + 28].copy_from_slice(&crc.to_le_bytes());
    assert!(matches!(open_bytes(&reseal(nan)), Err(IndexError::NonFiniteVector { entry: 1 })));
    // The same in a frame vector.
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("f.fidx");
    write_with_frames(&p, ElementType::F32);
    let mut b = std::fs::read(&p).expect("read");
    let e = entry_of(&b, kind::FRAME_VECTORS);
    let (off, len) = (u64_at(&b, e + 8) as usize, u64_at(&b, e + 16) as usize);
    let data = off + 8 + 8 * 4; // count and 4 offsets
    b[data + 4 * 4 * 4..data + 4 * 4 * 4 + 4].copy_from_slice(&f32::INFINITY.to_le_bytes()); // entry 1's first frame
    let crc = crc32fast::hash(&b[off..off + len]);
    b[e + 24..e + 28].copy_from_slice(&crc.to_le_bytes());
    assert!(matches!(open_bytes(&reseal(b)), Err(IndexError::NonFiniteVector { entry: 1 })));
    // A query of finite elements whose norm overflows would give NaN cosines: nothing is found, under every metric.
    let idx = open_bytes(&small_bytes(ElementType::F32)).expect("open");
    let huge = [3e38f32, 3e38, 3e38, 3e38];
    for metric in Metric::ALL {
        let hits = idx.search(&huge, 4, metric, &SearchFilter::default());
        assert!(hits.iter().all(|h| h.distance.is_finite()), "{metric:?}: {hits:?}");
    }
    assert!(idx.search(&huge, 4, Metric::Cosine, &SearchFilter::default()).is_empty());
}

/// `index add | remove` copy entries instead of re-embedding them: a copy of every entry of an index (f32 and f16,
/// with frame vectors, thumbnails and per-rate settings) is the same file byte for byte, and a copy with one entry
/// left out and one added holds exactly the others, unchanged.
#[test]
fn copied_entries_are_bit_exact() {
    let dir = tempfile::tempdir().expect("tempdir");
    for element in [ElementType::F32, ElementType::F16] {
        let src = dir.path().join(format!("src-{}.fidx", element.name()));
        let e = |i: usize| {
            let mut v = vec![0.1f32; 4];
            v[i % 4] = 0.7 + i as f32 * 0.013;
            v
        };
        let mut w = IndexWriter::create(&src, model(4), operations(), element)
            .expect("create")
            .with_settings(per_rate_settings())
            .expect("settings");
        w.push_with_frames(record("pick", "a", 2.0), &e(0), &[e(1), e(2)], Some(&[0xFF, 0xD8, 1, 0xFF, 0xD9]))
            .expect("push");
        w.push(record("pick", "b", 2.0), &e(1), None).expect("push");
        w.push_with_frames(record("place", "c", 0.5), &e(2), &[e(3), e(0)], Some(&[0xFF, 0xD8, 2, 0xFF, 0xD9]))
            .expect("push");
        w.finish().expect("finish");
        let source = Index::open(&src).expect("open");

        let whole = dir.path().join("whole.fidx");
        let mut w = IndexWriter::like(&source, &whole).expect("like");
        (0..source.len()).for_each(|i| w.copy_entry(&source, i).expect("copy"));
        w.finish().expect("finish");
        assert_eq!(std::fs::read(&whole).expect("read"), std::fs::read(&src).expect("read"), "{element:?}");

        assert_eq!(source.compositor_version(), None, "a file that does not say");
        let versioned = dir.path().join("versioned.fidx");
        let mut w = IndexWriter::like(&source, &versioned).expect("like").with_compositor(2);
        (0..source.len()).for_each(|i| w.copy_entry(&source, i).expect("copy"));
        w.finish().expect("finish");
        let v = Index::open(&versioned).expect("open");
        assert_eq!(v.compositor_version(), Some(2));
        let copy = dir.path().join("copy.fidx");
        let mut w = IndexWriter::like(&v, &copy).expect("like");
        w.copy_entry(&v, 0).expect("copy");
        w.finish().expect("finish");
        assert_eq!(Index::open(&copy).expect("open").compositor_version(), Some(2), "a copy keeps the version");

        // The difference section: which operations compose frame differences; kept by a copy, refused for an
        // operation the file does not have.
        assert!(source.difference_operations().is_empty() && !source.composes_difference("pick"));
        let diff = dir.path().join("difference.fidx");
        let mut w = IndexWriter::like(&source, &diff).expect("like").with_difference(&["pick".into()]).expect("known");
        (0..source.len()).for_each(|i| w.copy_entry(&source, i).expect("copy"));
        w.finish().expect("finish");
        let d = Index::open(&diff).expect("open");
        assert!(d.composes_difference("pick") && !d.composes_difference("place"));
        let copy = dir.path().join("difference-copy.fidx");
        let mut w = IndexWriter::like(&d, &copy).expect("like");
        w.copy_entry(&d, 1).expect("copy");
        w.finish().expect("finish");
        assert_eq!(Index::open(&copy).expect("open").difference_operations(), ["pick".to_string()]);
        assert!(matches!(
            IndexWriter::like(&source, &copy).expect("like").with_difference(&["weld".into()]),
            Err(WriteError::UnknownDifferenceOperation(o)) if o == "weld"
        ));

        let edited = dir.path().join("edited.fidx");
        let mut w = IndexWriter::like(&source, &edited).expect("like");
        w.copy_entry(&source, 0).expect("copy");
        w.copy_entry(&source, 2).expect("copy");
        w.push(record("pick", "new", 2.0), &e(3), None).expect("push");
        assert!(matches!(w.copy_entry(&source, 9), Err(WriteError::NoSuchEntry(9))));
        w.finish().expect("finish");
        let out = Index::open(&edited).expect("open");
        assert_eq!(out.len(), 3);
        for (new, old) in [(0, 0), (1, 2)] {
            assert_eq!(out.records()[new], source.records()[old]);
            assert_eq!(out.vector(new), source.vector(old));
            assert_eq!(out.thumbnail(new), source.thumbnail(old));
            assert_eq!(out.frame_count(new), source.frame_count(old));
        }
        assert_eq!(out.settings(), source.settings());
        assert_eq!(out.records()[2].scenario, "new");
    }
}

/// The region section: each operation's region of interest, kept by a copy; a region outside the frame, twice for an
/// operation or for an operation the file does not have is refused by the writer, and one another writer got wrong
/// by the reader.
#[test]
fn regions_round_trip_are_copied_and_bad_ones_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let src = dir.path().join("src.fidx");
    write_small(&src, ElementType::F32);
    let source = Index::open(&src).expect("open");
    assert!(source.regions().is_empty() && source.region_of("pick").is_none());
    let region = Region { x: 0.25, y: 0.5, width: 0.5, height: 0.5 };
    let with = |path: &Path, regions: &[OperationRegion]| {
        let mut w = IndexWriter::like(&source, path).expect("like").with_regions(regions)?;
        (0..source.len()).for_each(|i| w.copy_entry(&source, i).expect("copy"));
        w.finish().expect("finish");
        Ok::<_, WriteError>(())
    };
    let cropped = dir.path().join("cropped.fidx");
    with(&cropped, &[OperationRegion { operation: "pick".into(), region }]).expect("a region inside the frame");
    let c = Index::open(&cropped).expect("open");
    assert_eq!(c.region_of("pick"), Some(region));
    assert_eq!(c.region_of("place"), None);
    assert_eq!(c.minor_version(), FORMAT_MINOR);
    let copy = dir.path().join("copy.fidx");
    let mut w = IndexWriter::like(&c, &copy).expect("like");
    w.copy_entry(&c, 0).expect("copy");
    w.finish().expect("finish");
    assert_eq!(Index::open(&copy).expect("open").regions(), c.regions(), "a copy keeps the regions");

    let refused = |regions: &[OperationRegion]| match with(&dir.path().join("refused.fidx"), regions) {
        Err(WriteError::BadRegion { why, .. }) => why,
        other => panic!("{regions:?}: {other:?}"),
    };
    let past = Region { x: 0.6, ..region };
    assert!(refused(&[OperationRegion { operation: "pick".into(), region: past }]).contains("right or bottom edge"));
    assert!(refused(&[OperationRegion { operation: "weld".into(), region }]).contains("without settings"));
    let twice =
        [OperationRegion { operation: "pick".into(), region }, OperationRegion { operation: "pick".into(), region }];
    assert!(refused(&twice).contains("twice"));
    assert!(!dir.path().join("refused.fidx").exists(), "nothing written");

    // Another writer's region of width 0: the reader names it. The section is [1, 4, "pick", x, y, w, h].
    let mut b = std::fs::read(&cropped).expect("read");
    let e = entry_of(&b, kind::REGION);
    let (off, len) = (u64_at(&b, e + 8) as usize, u64_at(&b, e + 16) as usize);
    assert_eq!(&b[off..off + 6], &[1, 4, b'p', b'i', b'c', b'k']);
    b[off + 14..off + 18].copy_from_slice(&0f32.to_le_bytes());
    let crc = crc32fast::hash(&b[off..off + len]);
    b[e + 24..e + 28].copy_from_slice(&crc.to_le_bytes());
    let err = open_bytes(&reseal(b)).err().expect("refused");
    assert!(matches!(&err, IndexError::BadRegion { operation, .. } if operation == "pick"), "{err}");
    assert!(err.to_string().contains("more than 0"), "{err}");
}

#[test]
fn regions_parse_and_map_to_pixels_inside_the_frame() {
    let r = Region::parse("0.25, 0.5,0.5,0.5").expect("parses");
    assert_eq!(r.pixels(640, 480), (160, 240, 320, 240));
    assert_eq!(r.to_string(), "0.25,0.5,0.5,0.5");
    assert_eq!(Region::parse(&r.to_string()), Ok(r));
    // A one-pixel frame still gets a pixel; a region rounding to nothing gets one.
    assert_eq!(r.pixels(1, 1), (0, 0, 1, 1));
    assert_eq!(Region { x: 0.0, y: 0.0, width: 1e-6, height: 1e-6 }.pixels(100, 100), (0, 0, 1, 1));
    // Unchecked numbers never reach past the frame.
    let wild = Region { x: 0.9, y: -3.0, width: 7.0, height: f32::NAN };
    let (x, y, w, h) = wild.pixels(100, 50);
    assert!(x + w <= 100 && y + h <= 50 && w >= 1 && h >= 1, "{:?}", (x, y, w, h));
    for bad in ["0.1,0.1,0.5", "a,b,c,d", "0.5,0,0.6,1", "0,0,0,1", "-0.1,0,0.5,0.5", "0,0,inf,1"] {
        assert!(Region::parse(bad).is_err(), "{bad}");
    }
    assert!(Region::parse("0.1,0.2,0.9,0.8").is_ok(), "0.1 + 0.9 is 1 within the slack");
}

/// A file with every section this writer emits at once (per-rate settings, compositor, difference, region,
/// thumbnails, frame vectors) reads back whole: the section table never runs into the vectors.
#[test]
fn a_file_with_every_section_reads_back() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("all.fidx");
    let e = |i: usize| {
        let mut v = vec![0.1f32; 4];
        v[i % 4] = 0.9;
        v
    };
    let region = Region { x: 0.0, y: 0.5, width: 1.0, height: 0.5 };
    let mut w = IndexWriter::create(&p, model(4), operations(), ElementType::F16)
        .expect("create")
        .with_settings(per_rate_settings())
        .expect("settings")
        .with_compositor(2)
        .with_difference(&["pick".into()])
        .expect("difference")
        .with_regions(&[OperationRegion { operation: "place".into(), region }])
        .expect("region");
    w.push_with_frames(record("pick", "a", 2.0), &e(0), &[e(1), e(2)], Some(&[0xFF, 0xD8, 1, 0xFF, 0xD9]))
        .expect("push");
    w.push_with_frames(record("place", "b", 0.5), &e(1), &[e(3)], Some(&[0xFF, 0xD8, 2, 0xFF, 0xD9])).expect("push");
    w.finish().expect("finish");
    let idx = Index::open(&p).expect("every section reads back");
    idx.check_padding().expect("padding zero");
    assert_eq!((idx.len(), idx.compositor_version(), idx.region_of("place")), (2, Some(2), Some(region)));
    assert!(idx.composes_difference("pick") && idx.has_frame_vectors() && idx.thumbnail(1).is_some());
    assert_eq!(idx.settings(), &per_rate_settings());
}
