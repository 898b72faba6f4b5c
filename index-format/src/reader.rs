//! Opening an index: memory-map, then validate everything before any slice is handed out.

use crate::format::*;
use memmap2::Mmap;
use std::fs::File;
use std::path::{Path, PathBuf};

/// What is wrong with an index file. Every variant names the field or section at fault.
#[derive(Debug, thiserror::Error)]
pub enum IndexError {
    #[error("cannot open {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("file is {len} bytes, shorter than the {HEADER_LEN}-byte header")]
    TooShort { len: usize },
    #[error("not a .fidx file (bad magic)")]
    Magic,
    #[error("header checksum mismatch: the header is corrupt")]
    HeaderChecksum,
    #[error("format major version {found}; this build reads major version {FORMAT_MAJOR}")]
    MajorVersion { found: u16 },
    #[error("element type {0} is not supported (0 = f32)")]
    ElementType(u32),
    #[error("dimension {0} is out of range 1..=65536")]
    Dimension(u32),
    #[error("{section} section [{offset}, +{len}) lies outside the {file_len}-byte file or overlaps the header")]
    SectionBounds { section: &'static str, offset: u64, len: u64, file_len: usize },
    #[error("meta and vector sections overlap")]
    SectionsOverlap,
    #[error("vector section offset {0} is not 64-byte aligned")]
    Misaligned(u64),
    #[error("vector section is {len} bytes, but {count} entries x {dim} dims x 4 bytes = {expected:?}")]
    VectorLength { len: u64, count: u64, dim: u32, expected: Option<u64> },
    #[error("{0} section checksum mismatch: the file is corrupt")]
    Checksum(&'static str),
    #[error("meta section cannot be decoded: {0}")]
    Meta(postcard::Error),
    #[error("meta section lists {records} entry records, header says {count}")]
    RecordCount { records: usize, count: u64 },
    #[error("meta section says embedding size {meta}, header says {header}")]
    MetaDimension { meta: u32, header: u32 },
    #[error("entry {entry} names operation {operation:?}, which has no settings")]
    UnknownOperation { entry: usize, operation: String },
    #[error("this build reads little-endian files on little-endian hosts only")]
    Endianness,
}

/// An open, validated index. Cheap to share behind an `Arc`; the mapping stays valid even when the file is
/// replaced by rename (the old inode lives on until unmapped). Never truncate an index in place.
pub struct Index {
    path: PathBuf,
    map: Mmap,
    meta: IndexMeta,
    dim: usize,
    count: usize,
    vec_offset: usize,
    vec_crc: u32,
    minor: u16,
}

fn read_u16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn read_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}
fn read_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

/// Checks `[offset, offset+len)` lies inside the file, after the header; returns it as a usize range.
fn section(name: &'static str, offset: u64, len: u64, file_len: usize) -> Result<std::ops::Range<usize>, IndexError> {
    let err = || IndexError::SectionBounds { section: name, offset, len, file_len };
    let end = offset.checked_add(len).ok_or_else(err)?;
    if offset < HEADER_LEN as u64 || end > file_len as u64 {
        return Err(err());
    }
    Ok(offset as usize..end as usize)
}

impl Index {
    /// Maps and validates the file at `path`.
    pub fn open(path: &Path) -> Result<Self, IndexError> {
        let io = |source| IndexError::Io { path: path.to_path_buf(), source };
        let file = File::open(path).map_err(io)?;
        // SAFETY: the mapping is read-only. Modifying the file in place while mapped is outside the contract
        // (writers replace by rename); every byte read is validated, so content changes cannot cause UB in our code.
        let map = unsafe { Mmap::map(&file) }.map_err(io)?;
        Self::from_map(path.to_path_buf(), map)
    }

    fn from_map(path: PathBuf, map: Mmap) -> Result<Self, IndexError> {
        if cfg!(target_endian = "big") {
            return Err(IndexError::Endianness);
        }
        let b: &[u8] = &map;
        if b.len() < HEADER_LEN {
            return Err(IndexError::TooShort { len: b.len() });
        }
        if &b[0..8] != MAGIC {
            return Err(IndexError::Magic);
        }
        if crc32fast::hash(&b[0..72]) != read_u32(b, 72) {
            return Err(IndexError::HeaderChecksum);
        }
        let major = read_u16(b, 8);
        if major != FORMAT_MAJOR {
            return Err(IndexError::MajorVersion { found: major });
        }
        let minor = read_u16(b, 10);
        let elem = read_u32(b, 12);
        if elem != ELEMENT_F32 {
            return Err(IndexError::ElementType(elem));
        }
        let dim = read_u32(b, 16);
        if dim == 0 || dim > 65536 {
            return Err(IndexError::Dimension(dim));
        }
        let count = read_u64(b, 24);
        let meta = section("meta", read_u64(b, 32), read_u64(b, 40), b.len())?;
        let (vec_off, vec_len) = (read_u64(b, 48), read_u64(b, 56));
        let vectors = section("vector", vec_off, vec_len, b.len())?;
        if meta.start < vectors.end && vectors.start < meta.end {
            return Err(IndexError::SectionsOverlap);
        }
        if vec_off % VECTOR_ALIGN as u64 != 0 {
            return Err(IndexError::Misaligned(vec_off));
        }
        let expected = count.checked_mul(dim as u64).and_then(|n| n.checked_mul(4));
        if expected != Some(vec_len) {
            return Err(IndexError::VectorLength { len: vec_len, count, dim, expected });
        }
        if crc32fast::hash(&b[meta.clone()]) != read_u32(b, 64) {
            return Err(IndexError::Checksum("meta"));
        }
        let vec_crc = crc32fast::hash(&b[vectors.clone()]);
        if vec_crc != read_u32(b, 68) {
            return Err(IndexError::Checksum("vector"));
        }
        let decoded: IndexMeta = postcard::from_bytes(&b[meta]).map_err(IndexError::Meta)?;
        if decoded.entries.len() as u64 != count {
            return Err(IndexError::RecordCount { records: decoded.entries.len(), count });
        }
        if decoded.model.embedding_dim != dim {
            return Err(IndexError::MetaDimension { meta: decoded.model.embedding_dim, header: dim });
        }
        if let Some((entry, e)) =
            decoded.entries.iter().enumerate().find(|(_, e)| decoded.operation(&e.operation).is_none())
        {
            return Err(IndexError::UnknownOperation { entry, operation: e.operation.clone() });
        }
        let index = Self {
            path,
            map,
            meta: decoded,
            dim: dim as usize,
            count: count as usize,
            vec_offset: vectors.start,
            vec_crc,
            minor,
        };
        // The vector section is 64-byte aligned in a page-aligned mapping, so this cast cannot fail; checked anyway.
        bytemuck::try_cast_slice::<u8, f32>(index.vector_bytes()).map_err(|_| IndexError::Misaligned(vec_off))?;
        Ok(index)
    }

    fn vector_bytes(&self) -> &[u8] {
        &self.map[self.vec_offset..self.vec_offset + self.count * self.dim * 4]
    }

    /// All vectors, row-major, `len() * dimension()` floats.
    pub fn vectors(&self) -> &[f32] {
        // Validated in `from_map`; an empty slice is the impossible fallback, never a panic.
        bytemuck::try_cast_slice(self.vector_bytes()).unwrap_or(&[])
    }

    /// The vector of entry `i`, if it exists.
    pub fn vector(&self, i: usize) -> Option<&[f32]> {
        self.vectors().get(i * self.dim..(i + 1) * self.dim)
    }

    pub fn meta(&self) -> &IndexMeta {
        &self.meta
    }
    pub fn len(&self) -> usize {
        self.count
    }
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }
    pub fn dimension(&self) -> usize {
        self.dim
    }
    pub fn path(&self) -> &Path {
        &self.path
    }
    pub fn file_len(&self) -> usize {
        self.map.len()
    }
    pub fn minor_version(&self) -> u16 {
        self.minor
    }
    /// CRC-32 of the vector section as 8 hex digits: identifies the index content in verdicts.
    pub fn content_id(&self) -> String {
        format!("{:08x}", self.vec_crc)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::writer::IndexWriter;

    pub(crate) fn small_writer() -> IndexWriter {
        let model = ModelIdentity { name: "m.onnx".into(), sha256: "ab".repeat(32), input_size: 224, embedding_dim: 4 };
        let comp = CompositionSettings {
            frames_per_window: 4,
            columns: 2,
            rows: 2,
            tile_width: 160,
            tile_height: 120,
            canvas_side: 320,
            background: [0, 0, 0],
        };
        let ops = vec![OperationSettings { name: "pick".into(), template_json: "{}".into(), composition: comp }];
        let mut w = IndexWriter::new(model, ops);
        for (i, s) in ["normal", "dropped", "flipped"].iter().enumerate() {
            let mut v = [0.0f32; 4];
            v[i] = 1.0;
            let rec = EntryRecord {
                operation: "pick".into(),
                scenario: s.to_string(),
                rate_hz: 2.0,
                instance: "i0".into(),
                ground_truth_json: "{}".into(),
            };
            w.push(rec, &v).expect("valid entry");
        }
        w
    }

    fn open_bytes(bytes: &[u8]) -> Result<Index, IndexError> {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("x.fidx");
        std::fs::write(&p, bytes).expect("write");
        Index::open(&p)
    }

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.fidx");
        let w = small_writer();
        w.write(&p).expect("write");
        let idx = Index::open(&p).expect("open");
        assert_eq!(idx.len(), 3);
        assert_eq!(idx.dimension(), 4);
        assert_eq!(idx.vector(1), Some(&[0.0, 1.0, 0.0, 0.0][..]));
        assert_eq!(idx.vector(3), None);
        assert_eq!(idx.meta().entries[2].scenario, "flipped");
        // deterministic bytes
        assert_eq!(std::fs::read(&p).expect("read"), w.to_bytes().expect("bytes"));
        // no temporary file left behind
        assert_eq!(std::fs::read_dir(dir.path()).expect("ls").count(), 1);
    }

    #[test]
    fn every_truncation_is_an_error() {
        let bytes = small_writer().to_bytes().expect("bytes");
        for len in 0..bytes.len() {
            assert!(open_bytes(&bytes[..len]).is_err(), "truncation to {len} bytes accepted");
        }
    }

    #[test]
    fn every_bit_flip_is_an_error() {
        let bytes = small_writer().to_bytes().expect("bytes");
        for pos in 0..bytes.len() {
            let mut b = bytes.clone();
            b[pos] ^= 0x10;
            // Flips in padding bytes (zero, not covered by a checksum) are harmless; all others must be caught.
            let in_padding = (76..128).contains(&pos) || {
                let meta_end = 128 + read_u64(&bytes, 40) as usize;
                (meta_end..read_u64(&bytes, 48) as usize).contains(&pos)
            };
            let r = open_bytes(&b);
            if !in_padding {
                assert!(r.is_err(), "bit flip at byte {pos} accepted");
            }
        }
    }

    #[test]
    fn hostile_headers_are_named() {
        let bytes = small_writer().to_bytes().expect("bytes");
        let reseal = |mut b: Vec<u8>| {
            let crc = crc32fast::hash(&b[0..72]);
            b[72..76].copy_from_slice(&crc.to_le_bytes());
            b
        };
        let mut huge = bytes.clone();
        huge[24..32].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(matches!(open_bytes(&reseal(huge)), Err(IndexError::VectorLength { expected: None, .. })));
        let mut far = bytes.clone();
        far[48..56].copy_from_slice(&(u64::MAX - 4).to_le_bytes());
        assert!(matches!(open_bytes(&reseal(far)), Err(IndexError::SectionBounds { section: "vector", .. })));
        let mut overlap = bytes.clone();
        overlap[48..56].copy_from_slice(&128u64.to_le_bytes());
        assert!(matches!(open_bytes(&reseal(overlap)), Err(IndexError::SectionsOverlap)));
        let mut major = bytes.clone();
        major[8..10].copy_from_slice(&7u16.to_le_bytes());
        assert!(matches!(open_bytes(&reseal(major)), Err(IndexError::MajorVersion { found: 7 })));
        assert!(matches!(open_bytes(&[b'x'; 200]), Err(IndexError::Magic)));
        assert!(matches!(open_bytes(b"FAILRAGX"), Err(IndexError::TooShort { len: 8 })));
    }
}
