//! Opening an index: memory-map, then validate everything before any slice is handed out.

use crate::format::*;
use memmap2::Mmap;
use std::fs::File;
use std::ops::Range;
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
    #[error("element type code {0} is not supported (0 = f32, 1 = f16)")]
    ElementType(u32),
    #[error("dimension {0} is out of range 1..={MAX_DIMENSION}")]
    Dimension(u32),
    #[error("section count {0} is out of range 1..={MAX_SECTIONS}")]
    SectionCount(u32),
    #[error("section table [{offset}, +{len}) lies outside the {file_len}-byte file")]
    TableBounds { offset: u64, len: u64, file_len: usize },
    #[error("section table checksum mismatch: the table is corrupt")]
    TableChecksum,
    #[error("{section} section [{offset}, +{len}) lies outside the {file_len}-byte file or overlaps the header")]
    SectionBounds { section: &'static str, offset: u64, len: u64, file_len: usize },
    #[error("{first} and {second} sections overlap")]
    SectionsOverlap { first: &'static str, second: &'static str },
    #[error("{0} section appears twice")]
    DuplicateSection(&'static str),
    #[error("required section of unknown kind {0}: written by a newer version")]
    UnknownRequiredSection(u32),
    #[error("{0} section is missing")]
    MissingSection(&'static str),
    #[error("padding byte at offset {offset} is {value:#04x}; the format says padding is zero (the file was altered)")]
    NonZeroPadding { offset: u64, value: u8 },
    #[error("{section} section offset {offset} is not 64-byte aligned")]
    Misaligned { section: &'static str, offset: u64 },
    #[error("{section} section is {len} bytes, but {count} entries need {expected:?}")]
    SectionLength { section: &'static str, len: u64, count: u64, expected: Option<u64> },
    #[error("{0} section checksum mismatch: the file is corrupt")]
    Checksum(&'static str),
    #[error("{section} section cannot be decoded: {source}")]
    Decode { section: &'static str, source: postcard::Error },
    #[error("records section lists {records} entries, header says {count}")]
    RecordCount { records: usize, count: u64 },
    #[error("meta section says embedding size {meta}, header says {header}")]
    MetaDimension { meta: u32, header: u32 },
    #[error("entry {entry} names operation {operation:?}, which has no settings")]
    UnknownOperation { entry: usize, operation: String },
    #[error("operation {operation:?} has impossible composition settings: {why}")]
    BadComposition { operation: String, why: &'static str },
    #[error("the settings give a composition to operation {operation:?}, which has no settings")]
    UnknownRateOperation { operation: String },
    #[error("the difference section names operation {operation:?}, which has no settings")]
    UnknownDifferenceOperation { operation: String },
    #[error("the region section gives operation {operation:?} a region that {why}")]
    BadRegion { operation: String, why: &'static str },
    #[error("the settings give operation {operation:?} two compositions for {rate_hz} Hz")]
    DuplicateRate { operation: String, rate_hz: f32 },
    #[error("entry {entry} has a non-finite vector element (NaN or infinity)")]
    NonFiniteVector { entry: usize },
    #[error("entry {entry} has a non-finite norm")]
    BadNorm { entry: usize },
    #[error("frame-vectors table is inconsistent at entry {entry}")]
    FrameTable { entry: usize },
    #[error("thumbnail table is inconsistent at entry {entry}")]
    ThumbnailTable { entry: usize },
    #[error(
        "index was built with model {index_model} (sha256 {index_sha256}), the query model has sha256 {query_sha256}"
    )]
    ModelMismatch { index_model: String, index_sha256: String, query_sha256: String },
    #[error("this build reads little-endian files on little-endian hosts only")]
    Endianness,
}

/// The vectors, typed by their storage.
#[derive(Debug, Clone, Copy)]
pub enum Vectors<'a> {
    F32(&'a [f32]),
    F16(&'a [half::f16]),
}

/// An open, validated index. Cheap to share behind an `Arc`; the mapping stays valid even when the file is
/// replaced by rename (the old inode lives on until unmapped). Never truncate an index in place.
pub struct Index {
    path: PathBuf,
    map: Mmap,
    /// Byte ranges of the header, the table and every section.
    occupied: Vec<Range<usize>>,
    meta: IndexMeta,
    settings: IndexSettings,
    compositor: Option<u32>,
    difference: Vec<String>,
    regions: Vec<OperationRegion>,
    records: Vec<EntryRecord>,
    element: ElementType,
    dim: usize,
    count: usize,
    minor: u16,
    vectors: Range<usize>,
    norms: Range<usize>,
    /// Offsets range and blob range of the thumbnail section, if present.
    thumbnails: Option<(Range<usize>, Range<usize>)>,
    /// Offsets range (in frames) and element range of the frame-vectors section, if present.
    frame_vectors: Option<(Range<usize>, Range<usize>)>,
    vec_crc: u32,
    /// Per entry, the position of its operation in `meta.operations` (filters compare integers, not strings).
    pub(crate) entry_operation: Vec<u32>,
    pub(crate) entry_rate: Vec<f32>,
}

pub(crate) fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
pub(crate) fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}
pub(crate) fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

struct Entry {
    kind: u32,
    len: u64,
    crc: u32,
    range: Range<usize>,
}

/// Composition settings a compositor can use without dividing by zero or allocating without bound.
fn check_composition(c: &CompositionSettings) -> Result<(), &'static str> {
    const MAX_SIDE: u32 = 8192;
    if c.frames_per_window == 0 || c.columns == 0 || c.rows == 0 || c.tile_width == 0 || c.tile_height == 0 {
        return Err("a zero count or size");
    }
    if c.canvas_side == 0 || c.canvas_side > MAX_SIDE {
        return Err("canvas side outside 1..=8192");
    }
    if (c.columns as u64 * c.rows as u64) < c.frames_per_window as u64 {
        return Err("fewer grid cells than frames");
    }
    if c.columns as u64 * c.tile_width as u64 > c.canvas_side as u64
        || c.rows as u64 * c.tile_height as u64 > c.canvas_side as u64
    {
        return Err("the grid does not fit the canvas");
    }
    Ok(())
}

impl Index {
    /// Maps and validates the file at `path`, for short-lived readers (the CLI, eval, benchmarks). A process that
    /// serves an index for long uses [`Index::read`]: a file rewritten in place under a mapping can kill its reader.
    pub fn open(path: &Path) -> Result<Self, IndexError> {
        let io = |source| IndexError::Io { path: path.to_path_buf(), source };
        let file = File::open(path).map_err(io)?;
        // SAFETY: the mapping is read-only and every byte is validated before a slice is handed out. What that does
        // not cover: a file changed in place while mapped changes memory behind slices already handed out, which
        // Rust's memory model calls undefined behaviour (in practice wrong values, never an access out of bounds:
        // every bound comes from the checked header and is kept), and a file truncated under the mapping turns the
        // next access of a page past its end into SIGBUS, which kills the process. The product's writers
        // replace by rename, which neither does; a long-running reader (the agent) uses `Index::read`, its own
        // anonymous copy, so that nobody else's write to the file can reach it.
        let map = unsafe { Mmap::map(&file) }.map_err(io)?;
        // A hint, so its failure changes nothing: page the file in as 2 MiB folios where the file system can, so
        // the search's pass over every vector is not slowed by a TLB miss per 4 KiB page (see `HugeChunks` in the
        // writer, which makes the folios that big when the file is written).
        #[cfg(target_os = "linux")]
        let _ = map.advise(memmap2::Advice::HugePage);
        Self::from_map(path.to_path_buf(), map)
    }

    /// Reads the file at `path` into anonymous memory of its own, then validates it: the index a long-running
    /// process serves. A mapping of the file itself is only as safe as the file: `cp new.fidx index.fidx` truncates
    /// and rewrites it in place, and a process reading a truncated mapping dies of SIGBUS. This copy cannot change
    /// under the reader; a file read while being written fails its checksums and is refused like any corrupt file.
    /// (It costs one read of the file and its size in memory, which the page cache held anyway.)
    pub fn read(path: &Path) -> Result<Self, IndexError> {
        use std::io::Read;
        let io = |source| IndexError::Io { path: path.to_path_buf(), source };
        let mut file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let len = usize::try_from(len).map_err(|_| io(std::io::Error::other("larger than this platform's memory")))?;
        let mut anon = memmap2::MmapMut::map_anon(len.max(1)).map_err(io)?;
        file.read_exact(&mut anon[..len]).map_err(io)?;
        // A file that grew while it was read is being written: its copy would be torn.
        let mut probe = [0u8; 1];
        if file.read(&mut probe).map_err(io)? != 0 {
            return Err(IndexError::Io {
                path: path.to_path_buf(),
                source: std::io::Error::other("the file grew while it was read (being written?)"),
            });
        }
        #[cfg(target_os = "linux")]
        let _ = anon.advise(memmap2::Advice::HugePage);
        let map = anon.make_read_only().map_err(io)?;
        if len == 0 {
            return Err(IndexError::TooShort { len: 0 });
        }
        Self::from_map(path.to_path_buf(), map)
    }

    /// Checks that every byte outside the header, the table and the sections is zero, as the format requires. No
    /// checksum covers padding, so `open` does not look; `index verify` does, since non-zero padding means the file
    /// was altered after it was written.
    pub fn check_padding(&self) -> Result<(), IndexError> {
        let mut ranges = self.occupied.clone();
        ranges.sort_by_key(|r| r.start);
        let mut at = 0usize;
        let b: &[u8] = &self.map;
        for r in ranges.iter().chain(std::iter::once(&(b.len()..b.len()))) {
            if r.start > at {
                if let Some(pos) = b[at..r.start].iter().position(|&x| x != 0) {
                    let offset = at + pos;
                    return Err(IndexError::NonZeroPadding { offset: offset as u64, value: b[offset] });
                }
            }
            at = at.max(r.end);
        }
        Ok(())
    }

    /// Validates a mapping. Public for the fuzz target, which maps anonymous memory.
    pub fn from_map(path: PathBuf, map: Mmap) -> Result<Self, IndexError> {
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
        // The major version comes before the checksum: another major version may place the checksum elsewhere,
        // and "written by another version" is the more useful message for such a file.
        let major = u16_at(b, at::MAJOR);
        if major != FORMAT_MAJOR {
            return Err(IndexError::MajorVersion { found: major });
        }
        if crc32fast::hash(&b[..at::HEADER_CRC]) != u32_at(b, at::HEADER_CRC) {
            return Err(IndexError::HeaderChecksum);
        }
        let minor = u16_at(b, at::MINOR);
        let code = u32_at(b, at::ELEMENT);
        let element = ElementType::from_code(code).ok_or(IndexError::ElementType(code))?;
        let dim = u32_at(b, at::DIMENSION);
        if dim == 0 || dim > MAX_DIMENSION {
            return Err(IndexError::Dimension(dim));
        }
        let n_sections = u32_at(b, at::SECTIONS);
        if n_sections == 0 || n_sections > MAX_SECTIONS {
            return Err(IndexError::SectionCount(n_sections));
        }
        let count = u64_at(b, at::COUNT);
        let table_off = u64_at(b, at::TABLE_OFFSET);
        let table_len = n_sections as u64 * SECTION_ENTRY_LEN as u64;
        let table_end = table_off.checked_add(table_len);
        let table = match table_end {
            Some(end) if table_off >= HEADER_LEN as u64 && end <= b.len() as u64 => table_off as usize..end as usize,
            _ => return Err(IndexError::TableBounds { offset: table_off, len: table_len, file_len: b.len() }),
        };
        if crc32fast::hash(&b[table.clone()]) != u32_at(b, at::TABLE_CRC) {
            return Err(IndexError::TableChecksum);
        }

        let mut known: Vec<Entry> = Vec::new();
        // Every byte range the file's structure claims (header, table, each section, unknown ones included): the
        // rest is padding, which `check_padding` holds to zero.
        let mut occupied: Vec<Range<usize>> = vec![0..HEADER_LEN, table.clone()];
        for i in 0..n_sections as usize {
            let e = table.start + i * SECTION_ENTRY_LEN;
            let (kind_code, flags) = (u32_at(b, e), u32_at(b, e + 4));
            let (offset, len, crc) = (u64_at(b, e + 8), u64_at(b, e + 16), u32_at(b, e + 24));
            let name = kind::name(kind_code);
            let end = offset.checked_add(len);
            let range = match end {
                Some(end) if offset >= table.end as u64 && end <= b.len() as u64 => offset as usize..end as usize,
                _ => return Err(IndexError::SectionBounds { section: name, offset, len, file_len: b.len() }),
            };
            occupied.push(range.clone());
            if name == "unknown" {
                if flags & FLAG_REQUIRED != 0 {
                    return Err(IndexError::UnknownRequiredSection(kind_code));
                }
                continue; // optional and unknown: skipped, as the compatibility rules say
            }
            if known.iter().any(|k| k.kind == kind_code) {
                return Err(IndexError::DuplicateSection(name));
            }
            if let Some(other) = known.iter().find(|k| k.range.start < range.end && range.start < k.range.end) {
                return Err(IndexError::SectionsOverlap { first: kind::name(other.kind), second: name });
            }
            if offset % SECTION_ALIGN as u64 != 0 {
                return Err(IndexError::Misaligned { section: name, offset });
            }
            known.push(Entry { kind: kind_code, len, crc, range });
        }
        let find = |k: u32| known.iter().find(|e| e.kind == k);
        let need = |k: u32| find(k).ok_or(IndexError::MissingSection(kind::name(k)));
        let (vec_e, norm_e, rec_e, meta_e) =
            (need(kind::VECTORS)?, need(kind::NORMS)?, need(kind::RECORDS)?, need(kind::META)?);

        let expected_vec = count.checked_mul(dim as u64).and_then(|n| n.checked_mul(element.size() as u64));
        if expected_vec != Some(vec_e.len) {
            return Err(IndexError::SectionLength {
                section: "vectors",
                len: vec_e.len,
                count,
                expected: expected_vec,
            });
        }
        let expected_norms = count.checked_mul(4);
        if expected_norms != Some(norm_e.len) {
            return Err(IndexError::SectionLength {
                section: "norms",
                len: norm_e.len,
                count,
                expected: expected_norms,
            });
        }
        for e in &known {
            if crc32fast::hash(&b[e.range.clone()]) != e.crc {
                return Err(IndexError::Checksum(kind::name(e.kind)));
            }
        }
        let meta: IndexMeta = postcard::from_bytes(&b[meta_e.range.clone()])
            .map_err(|source| IndexError::Decode { section: "meta", source })?;
        let records: Vec<EntryRecord> = postcard::from_bytes(&b[rec_e.range.clone()])
            .map_err(|source| IndexError::Decode { section: "records", source })?;
        if records.len() as u64 != count {
            return Err(IndexError::RecordCount { records: records.len(), count });
        }
        if meta.model.embedding_dim != dim {
            return Err(IndexError::MetaDimension { meta: meta.model.embedding_dim, header: dim });
        }
        for op in &meta.operations {
            check_composition(&op.composition)
                .map_err(|why| IndexError::BadComposition { operation: op.name.clone(), why })?;
        }
        let settings: IndexSettings = match find(kind::SETTINGS) {
            Some(e) => postcard::from_bytes(&b[e.range.clone()])
                .map_err(|source| IndexError::Decode { section: "settings", source })?,
            None => IndexSettings::default(),
        };
        for (i, rc) in settings.rate_compositions.iter().enumerate() {
            let operation = rc.operation.clone();
            if meta.operation(&rc.operation).is_none() {
                return Err(IndexError::UnknownRateOperation { operation });
            }
            if !rc.rate_hz.is_finite() || rc.rate_hz <= 0.0 {
                return Err(IndexError::BadComposition { operation, why: "a per-rate composition at no valid rate" });
            }
            check_composition(&rc.composition).map_err(|why| IndexError::BadComposition { operation, why })?;
            let earlier = &settings.rate_compositions[..i];
            if earlier.iter().any(|e| e.operation == rc.operation && same_rate(e.rate_hz, rc.rate_hz)) {
                return Err(IndexError::DuplicateRate { operation: rc.operation.clone(), rate_hz: rc.rate_hz });
            }
        }
        let mut entry_operation = Vec::with_capacity(records.len());
        let mut entry_rate = Vec::with_capacity(records.len());
        for (entry, r) in records.iter().enumerate() {
            let op = meta
                .operations
                .iter()
                .position(|o| o.name == r.operation)
                .ok_or_else(|| IndexError::UnknownOperation { entry, operation: r.operation.clone() })?;
            entry_operation.push(op as u32);
            entry_rate.push(r.rate_hz);
        }
        let thumbnails = match find(kind::THUMBNAILS) {
            Some(t) => Some(Self::thumbnail_ranges(b, t.range.clone(), count)?),
            None => None,
        };
        let compositor: Option<u32> = match find(kind::COMPOSITOR) {
            Some(e) => Some(
                postcard::from_bytes(&b[e.range.clone()])
                    .map_err(|source| IndexError::Decode { section: "compositor", source })?,
            ),
            None => None,
        };
        let difference: Vec<String> = match find(kind::DIFFERENCE) {
            Some(e) => postcard::from_bytes(&b[e.range.clone()])
                .map_err(|source| IndexError::Decode { section: "difference", source })?,
            None => Vec::new(),
        };
        if let Some(unknown) = difference.iter().find(|o| meta.operation(o).is_none()) {
            return Err(IndexError::UnknownDifferenceOperation { operation: unknown.clone() });
        }
        let regions: Vec<OperationRegion> = match find(kind::REGION) {
            Some(e) => postcard::from_bytes(&b[e.range.clone()])
                .map_err(|source| IndexError::Decode { section: "region", source })?,
            None => Vec::new(),
        };
        for (i, r) in regions.iter().enumerate() {
            let bad = |why| IndexError::BadRegion { operation: r.operation.clone(), why };
            if meta.operation(&r.operation).is_none() {
                return Err(bad("names no operation of the meta section"));
            }
            if regions[..i].iter().any(|e| e.operation == r.operation) {
                return Err(bad("is given twice"));
            }
            r.region.check().map_err(bad)?;
        }
        let frame_vectors = match find(kind::FRAME_VECTORS) {
            Some(f) => Some(Self::frame_ranges(b, f.range.clone(), count, dim as u64 * element.size() as u64)?),
            None => None,
        };
        let vec_crc = vec_e.crc;
        let (vectors, norms) = (vec_e.range.clone(), norm_e.range.clone());
        let index = Self {
            path,
            map,
            meta,
            settings,
            compositor,
            difference,
            regions,
            records,
            element,
            dim: dim as usize,
            count: count as usize,
            minor,
            vectors,
            norms,
            thumbnails,
            frame_vectors,
            vec_crc,
            entry_operation,
            entry_rate,
            occupied,
        };
        // Sections are 64-byte aligned in a page-aligned mapping, so these casts cannot fail; checked anyway.
        let aligned = match index.element {
            ElementType::F32 => bytemuck::try_cast_slice::<u8, f32>(&index.map[index.vectors.clone()]).is_ok(),
            ElementType::F16 => bytemuck::try_cast_slice::<u8, half::f16>(&index.map[index.vectors.clone()]).is_ok(),
        };
        if !aligned || bytemuck::try_cast_slice::<u8, f32>(&index.map[index.norms.clone()]).is_err() {
            return Err(IndexError::Misaligned { section: "vectors", offset: index.vectors.start as u64 });
        }
        if let Some(entry) = index.norms().iter().position(|n| !n.is_finite()) {
            return Err(IndexError::BadNorm { entry });
        }
        // The stored norms are the writer's word; the elements themselves are checked too, so that no NaN distance
        // can come out of a file another writer (or a flipped bit behind a recomputed checksum) made.
        let dim = index.dim.max(1);
        let first_bad = match index.vectors() {
            Vectors::F32(v) => v.iter().position(|x| !x.is_finite()),
            Vectors::F16(v) => v.iter().position(|x| !x.is_finite()),
        };
        if let Some(at) = first_bad {
            return Err(IndexError::NonFiniteVector { entry: at / dim });
        }
        for entry in 0..index.count {
            let bad = match index.frame_vectors(entry) {
                Some(Vectors::F32(v)) => v.iter().any(|x| !x.is_finite()),
                Some(Vectors::F16(v)) => v.iter().any(|x| !x.is_finite()),
                None => false,
            };
            if bad {
                return Err(IndexError::NonFiniteVector { entry });
            }
        }
        Ok(index)
    }

    /// Validates the thumbnail table: count matches, offsets start at 0, never decrease, end inside the blob.
    fn thumbnail_ranges(
        b: &[u8],
        section: Range<usize>,
        count: u64,
    ) -> Result<(Range<usize>, Range<usize>), IndexError> {
        Self::offset_table(b, section, count, 1, |entry| IndexError::ThumbnailTable { entry })
    }

    /// Validates the frame-vectors table: count matches, offsets (in frames) start at 0 and never decrease, and the
    /// elements fill the rest of the section exactly.
    fn frame_ranges(
        b: &[u8],
        section: Range<usize>,
        count: u64,
        row_bytes: u64,
    ) -> Result<(Range<usize>, Range<usize>), IndexError> {
        Self::offset_table(b, section, count, row_bytes, |entry| IndexError::FrameTable { entry })
    }

    /// The layout both offset-table sections share: u64 count (= `count`), (count + 1) u64 offsets in units of
    /// `unit_bytes`, starting at 0, never decreasing, the last one ending the data that fills the rest of the section
    /// exactly. Returns the offsets' range and the data's.
    fn offset_table(
        b: &[u8],
        section: Range<usize>,
        count: u64,
        unit_bytes: u64,
        bad: impl Fn(usize) -> IndexError,
    ) -> Result<(Range<usize>, Range<usize>), IndexError> {
        let s = &b[section.clone()];
        if s.len() < 8 || u64_at(s, 0) != count {
            return Err(bad(0));
        }
        let table_len =
            count.checked_add(1).and_then(|n| n.checked_mul(8)).and_then(|n| n.checked_add(8)).ok_or(bad(0))?;
        if table_len > s.len() as u64 {
            return Err(bad(0));
        }
        let data_len = s.len() as u64 - table_len;
        let mut prev = 0u64;
        for i in 0..=count as usize {
            let off = u64_at(s, 8 + i * 8);
            let end = off.checked_mul(unit_bytes);
            if (i == 0 && off != 0) || off < prev || end.is_none_or(|e| e > data_len) {
                return Err(bad(i));
            }
            prev = off;
        }
        if prev.checked_mul(unit_bytes) != Some(data_len) {
            return Err(bad(count as usize));
        }
        let offsets = section.start + 8..section.start + table_len as usize;
        Ok((offsets, section.start + table_len as usize..section.end))
    }

    /// Whether the index holds per-frame embeddings (built for retrieval frame by frame).
    pub fn has_frame_vectors(&self) -> bool {
        self.frame_vectors.is_some()
    }

    /// How many frame embeddings entry `i` has (0 without the section, or for an entry made from a composed image).
    pub fn frame_count(&self, i: usize) -> usize {
        self.frame_span(i).map_or(0, |r| r.len())
    }

    fn frame_span(&self, i: usize) -> Option<Range<usize>> {
        let (offsets, _) = self.frame_vectors.as_ref()?;
        if i >= self.count {
            return None;
        }
        let o = &self.map[offsets.clone()];
        Some(u64_at(o, i * 8) as usize..u64_at(o, i * 8 + 8) as usize)
    }

    /// Entry `i`'s frame embeddings, row after row (frame_count(i) × dimension elements).
    pub fn frame_vectors(&self, i: usize) -> Option<Vectors<'_>> {
        let span = self.frame_span(i)?;
        let (_, data) = self.frame_vectors.as_ref()?;
        let bytes = &self.map[data.clone()];
        let rows = span.start.checked_mul(self.dim)?..span.end.checked_mul(self.dim)?;
        // The section is 64-byte aligned and its table a multiple of 8 bytes long, so the casts hold.
        match self.element {
            ElementType::F32 => bytemuck::try_cast_slice::<u8, f32>(bytes).ok()?.get(rows).map(Vectors::F32),
            ElementType::F16 => bytemuck::try_cast_slice::<u8, half::f16>(bytes).ok()?.get(rows).map(Vectors::F16),
        }
    }

    /// All vectors, row-major.
    pub fn vectors(&self) -> Vectors<'_> {
        // Validated in `from_map`; an empty slice is the impossible fallback, never a panic.
        let bytes = &self.map[self.vectors.clone()];
        match self.element {
            ElementType::F32 => Vectors::F32(bytemuck::try_cast_slice(bytes).unwrap_or(&[])),
            ElementType::F16 => Vectors::F16(bytemuck::try_cast_slice(bytes).unwrap_or(&[])),
        }
    }

    /// Entry `i`'s vector widened to f32.
    pub fn vector(&self, i: usize) -> Option<Vec<f32>> {
        let r = i.checked_mul(self.dim)?..(i + 1).checked_mul(self.dim)?;
        match self.vectors() {
            Vectors::F32(v) => v.get(r).map(<[f32]>::to_vec),
            Vectors::F16(v) => v.get(r).map(|s| s.iter().map(|h| h.to_f32()).collect()),
        }
    }

    /// The stored L2 norm of every vector.
    pub fn norms(&self) -> &[f32] {
        bytemuck::try_cast_slice(&self.map[self.norms.clone()]).unwrap_or(&[])
    }

    /// Entry `i`'s JPEG thumbnail, if the index has one for it.
    pub fn thumbnail(&self, i: usize) -> Option<&[u8]> {
        let (offsets, blob) = self.thumbnails.as_ref()?;
        let o = &self.map[offsets.clone()];
        if i >= self.count {
            return None;
        }
        let (start, end) = (u64_at(o, i * 8) as usize, u64_at(o, i * 8 + 8) as usize);
        let bytes = self.map.get(blob.start + start..blob.start + end)?;
        (!bytes.is_empty()).then_some(bytes)
    }

    pub fn has_thumbnails(&self) -> bool {
        self.thumbnails.is_some()
    }

    /// Refuses queries from another model than the one the index was built with.
    pub fn check_model(&self, query_sha256: &str) -> Result<(), IndexError> {
        if self.meta.model.sha256 != query_sha256 {
            return Err(IndexError::ModelMismatch {
                index_model: self.meta.model.name.clone(),
                index_sha256: self.meta.model.sha256.clone(),
                query_sha256: query_sha256.to_string(),
            });
        }
        Ok(())
    }

    pub fn meta(&self) -> &IndexMeta {
        &self.meta
    }
    /// The version of the compositor that composed the entries' images; `None` for a file that does not say (made
    /// before 1.2, whose writers used the agent's compositor version 1).
    pub fn compositor_version(&self) -> Option<u32> {
        self.compositor
    }

    /// The operations whose composites are each frame's difference from the window's first (the `difference`
    /// section; empty for a file without one).
    pub fn difference_operations(&self) -> &[String] {
        &self.difference
    }

    /// Whether `operation`'s windows are composed of frame differences.
    pub fn composes_difference(&self, operation: &str) -> bool {
        self.difference.iter().any(|o| o == operation)
    }

    /// The regions of interest per operation (the `region` section; empty for a file without one).
    pub fn regions(&self) -> &[OperationRegion] {
        &self.regions
    }

    /// The region `operation`'s frames were cropped to, if any.
    pub fn region_of(&self, operation: &str) -> Option<Region> {
        self.regions.iter().find(|r| r.operation == operation).map(|r| r.region)
    }

    /// The settings section (the defaults for a file without one).
    pub fn settings(&self) -> &IndexSettings {
        &self.settings
    }
    /// How queries must be prepared to be compared with the stored vectors.
    pub fn embeddings(&self) -> Embeddings {
        self.settings.embeddings
    }
    /// How windows of `operation` sampled at `rate_hz` are composed: the rate's own composition if the index has one,
    /// else the operation's.
    pub fn composition(&self, operation: &str, rate_hz: f32) -> Option<&CompositionSettings> {
        let per_rate = self
            .settings
            .rate_compositions
            .iter()
            .find(|rc| rc.operation == operation && same_rate(rc.rate_hz, rate_hz));
        per_rate.map(|rc| &rc.composition).or_else(|| self.meta.operation(operation).map(|o| &o.composition))
    }
    pub fn records(&self) -> &[EntryRecord] {
        &self.records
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
    pub fn element_type(&self) -> ElementType {
        self.element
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
