//! Writing an index, streaming: vectors go to disk as they are pushed (only records, norms and thumbnail offsets
//! stay in memory). The file is built under a temporary name in the target's directory, fsynced and renamed, so the
//! target path holds either the old index or the complete new one, never half of one. The same entries in the same
//! order give the same bytes.

use crate::format::*;
use crate::reader::{Index, Vectors};
use std::fs::{self, File};
use std::io::{self, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("vector of entry {entry} has {got} dimensions, the index has {expected}")]
    Dimension { entry: usize, got: usize, expected: usize },
    #[error("vector of entry {entry} contains a non-finite value")]
    NonFinite { entry: usize },
    #[error("entry {entry} names operation {operation:?}, which has no settings in the index")]
    UnknownOperation { entry: usize, operation: String },
    #[error("a per-rate composition names operation {0:?}, which has no settings in the index")]
    UnknownRateOperation(String),
    #[error("the difference section names operation {0:?}, which has no settings")]
    UnknownDifferenceOperation(String),
    #[error("{0} sections do not fit the table this writer reserves (a writer bug)")]
    TooManySections(usize),
    #[error("the region of operation {operation:?} {why}")]
    BadRegion { operation: String, why: String },
    #[error("operation {operation:?} has two compositions for {rate_hz} Hz")]
    DuplicateRate { operation: String, rate_hz: f32 },
    #[error("embedding dimension {0} is out of range 1..={MAX_DIMENSION}")]
    BadDimension(u32),
    #[error(
        "frame vector {frame} of entry {entry} has {got} dimensions or a non-finite value (the index has {expected})"
    )]
    FrameVector { entry: usize, frame: usize, got: usize, expected: usize },
    #[error("the index has no entries")]
    Empty,
    #[error("the source index has no entry {0}")]
    NoSuchEntry(usize),
    #[error("cannot encode a section: {0}")]
    Encode(#[from] postcard::Error),
    #[error("writing {path}: {source}")]
    Io { path: PathBuf, source: io::Error },
}

/// Where the vector section starts: after the header and a table with room for every section this writer emits
/// (vectors, norms, records, meta, settings, compositor, difference, region, thumbnails, frame vectors). `finish`
/// refuses to write more, so the table can never run into the vectors.
const WRITER_SECTIONS: usize = 10;
const VECTORS_OFFSET: u64 = {
    let end = (HEADER_LEN + WRITER_SECTIONS * SECTION_ENTRY_LEN) as u64;
    end.div_ceil(SECTION_ALIGN as u64) * SECTION_ALIGN as u64
};

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

struct Section {
    kind: u32,
    flags: u32,
    offset: u64,
    len: u64,
    crc: u32,
}

/// Streams entries into a new index file; [`IndexWriter::finish`] makes it appear at the target path.
pub struct IndexWriter {
    target: PathBuf,
    tmp: PathBuf,
    spool_path: PathBuf,
    file: HugeChunks,
    spool: BufWriter<File>,
    /// Frame vectors, spooled like the thumbnails: they can be 25 times the size of the entry vectors.
    frames_path: PathBuf,
    frames: Option<BufWriter<File>>,
    /// Per entry, the running total of frame vectors.
    frame_ends: Vec<u64>,
    meta: IndexMeta,
    settings: IndexSettings,
    compositor: Option<u32>,
    /// Operations whose composites are frame differences (the `difference` section).
    difference: Vec<String>,
    /// Regions of interest per operation (the `region` section), sorted by operation.
    regions: Vec<OperationRegion>,
    element: ElementType,
    dim: usize,
    records: Vec<EntryRecord>,
    norms: Vec<f32>,
    thumb_ends: Vec<u64>,
    vec_crc: crc32fast::Hasher,
    vec_len: u64,
    finished: bool,
}

/// The size and alignment of the writes to the index file: one huge page (2 MiB on x86-64).
const HUGE_CHUNK: usize = 2 << 20;

/// Buffers the index file and writes it in huge-page-sized writes at huge-page-aligned offsets. Why: Linux (ext4,
/// XFS) sizes page-cache folios by the writes that create them, and only a whole 2 MiB folio can be mapped by one
/// huge TLB entry. A search reads every vector, so 4 KiB pages cost it a TLB miss per page and stop the hardware
/// prefetcher at every page boundary; `bench/search_vs_faiss.py` measures the difference.
struct HugeChunks<W: Write = File> {
    file: W,
    buf: Vec<u8>,
}

impl<W: Write> HugeChunks<W> {
    fn new(file: W) -> Self {
        Self { file, buf: Vec::with_capacity(HUGE_CHUNK) }
    }
}

impl<W: Write> Write for HugeChunks<W> {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        let take = data.len().min(HUGE_CHUNK - self.buf.len());
        self.buf.extend_from_slice(&data[..take]);
        if self.buf.len() == HUGE_CHUNK {
            self.file.write_all(&self.buf)?;
            self.buf.clear();
        }
        Ok(take)
    }

    /// Writes what is buffered (the file's tail, shorter than a chunk).
    fn flush(&mut self) -> io::Result<()> {
        self.file.write_all(&self.buf)?;
        self.buf.clear();
        self.file.flush()
    }
}

fn io_at(path: &Path) -> impl Fn(io::Error) -> WriteError + '_ {
    move |source| WriteError::Io { path: path.to_path_buf(), source }
}

impl IndexWriter {
    /// Starts a new index that will replace `target` when finished.
    pub fn create(
        target: &Path,
        model: ModelIdentity,
        operations: Vec<OperationSettings>,
        element: ElementType,
    ) -> Result<Self, WriteError> {
        if model.embedding_dim == 0 || model.embedding_dim > MAX_DIMENSION {
            return Err(WriteError::BadDimension(model.embedding_dim));
        }
        let dir = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "index".into());
        let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let tmp = dir.join(format!(".{name}.tmp-{}-{n}", std::process::id()));
        let spool_path = dir.join(format!(".{name}.thumbs-{}-{n}", std::process::id()));
        let frames_path = dir.join(format!(".{name}.frames-{}-{n}", std::process::id()));
        let mut file = HugeChunks::new(File::create(&tmp).map_err(io_at(&tmp))?);
        file.write_all(&vec![0u8; VECTORS_OFFSET as usize]).map_err(io_at(&tmp))?;
        let spool = match File::create(&spool_path) {
            Ok(f) => BufWriter::new(f),
            Err(e) => {
                let _ = fs::remove_file(&tmp);
                return Err(WriteError::Io { path: spool_path, source: e });
            }
        };
        Ok(Self {
            target: target.to_path_buf(),
            tmp,
            spool_path,
            file,
            spool,
            frames_path,
            frames: None,
            frame_ends: Vec::new(),
            dim: model.embedding_dim as usize,
            meta: IndexMeta { model, operations },
            settings: IndexSettings::default(),
            compositor: None,
            difference: Vec::new(),
            regions: Vec::new(),
            element,
            records: Vec::new(),
            norms: Vec::new(),
            thumb_ends: Vec::new(),
            vec_crc: crc32fast::Hasher::new(),
            vec_len: 0,
            finished: false,
        })
    }

    /// Sets how the vectors were prepared and the compositions of rates that differ from their operation's. Entries
    /// pushed must be prepared as `settings.embeddings` says.
    pub fn with_settings(mut self, settings: IndexSettings) -> Result<Self, WriteError> {
        for (i, rc) in settings.rate_compositions.iter().enumerate() {
            if self.meta.operation(&rc.operation).is_none() {
                return Err(WriteError::UnknownRateOperation(rc.operation.clone()));
            }
            let earlier = &settings.rate_compositions[..i];
            if earlier.iter().any(|e| e.operation == rc.operation && same_rate(e.rate_hz, rc.rate_hz)) {
                return Err(WriteError::DuplicateRate { operation: rc.operation.clone(), rate_hz: rc.rate_hz });
            }
        }
        self.settings = settings;
        Ok(self)
    }

    /// Records that the composites of `operations` are each frame's difference from the window's first (the
    /// `difference` section); entries pushed for them must be composed so.
    pub fn with_difference(mut self, operations: &[String]) -> Result<Self, WriteError> {
        if let Some(unknown) = operations.iter().find(|o| self.meta.operation(o).is_none()) {
            return Err(WriteError::UnknownDifferenceOperation(unknown.clone()));
        }
        let mut ops = operations.to_vec();
        ops.sort();
        ops.dedup();
        self.difference = ops;
        Ok(self)
    }

    /// Records the region of interest each of these operations' frames were cropped to (the `region` section);
    /// entries pushed for them must be composed (and their frames embedded) from frames cropped so.
    pub fn with_regions(mut self, regions: &[OperationRegion]) -> Result<Self, WriteError> {
        let mut sorted = regions.to_vec();
        sorted.sort_by(|a, b| a.operation.cmp(&b.operation));
        for (i, r) in sorted.iter().enumerate() {
            let bad = |why: &str| WriteError::BadRegion { operation: r.operation.clone(), why: why.to_string() };
            if self.meta.operation(&r.operation).is_none() {
                return Err(bad("names an operation without settings"));
            }
            if i > 0 && sorted[i - 1].operation == r.operation {
                return Err(bad("is given twice"));
            }
            r.region.check().map_err(|why| bad(&format!("is impossible: {why}")))?;
        }
        self.regions = sorted;
        Ok(self)
    }

    /// Records the version of the compositor that composed the entries' images (the `compositor` section).
    pub fn with_compositor(mut self, version: u32) -> Self {
        self.compositor = Some(version);
        self
    }

    /// A new index for `target` with `source`'s model, operations, settings, compositor version and element type:
    /// the start of a copy with entries added or taken out (`failrag-agent index add | remove`).
    pub fn like(source: &Index, target: &Path) -> Result<Self, WriteError> {
        let meta = source.meta();
        let mut w = Self::create(target, meta.model.clone(), meta.operations.clone(), source.element_type())?
            .with_settings(source.settings().clone())?;
        w.compositor = source.compositor_version();
        w.difference = source.difference_operations().to_vec();
        w.regions = source.regions().to_vec();
        Ok(w)
    }

    /// Appends entry `i` of `source` as it is stored there: record, vector, frame vectors and thumbnail, nothing
    /// re-embedded. f16 values widen to f32 and round back to the same f16, so the copy is bit-exact.
    pub fn copy_entry(&mut self, source: &Index, i: usize) -> Result<(), WriteError> {
        let record = source.records().get(i).cloned().ok_or(WriteError::NoSuchEntry(i))?;
        let vector = source.vector(i).ok_or(WriteError::NoSuchEntry(i))?;
        let frames: Vec<Vec<f32>> = match source.frame_vectors(i) {
            Some(v) => {
                let widened: Vec<f32> = match v {
                    Vectors::F32(v) => v.to_vec(),
                    Vectors::F16(v) => v.iter().map(|h| h.to_f32()).collect(),
                };
                widened.chunks(source.dimension().max(1)).map(<[f32]>::to_vec).collect()
            }
            None => Vec::new(),
        };
        self.push_with_frames(record, &vector, &frames, source.thumbnail(i))
    }

    pub fn dimension(&self) -> usize {
        self.dim
    }

    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// Appends one entry: its record, its vector (stored as given in the writer's element type, prepared by the
    /// caller as the settings' [`Embeddings`] say), and optionally a JPEG thumbnail.
    pub fn push(&mut self, record: EntryRecord, vector: &[f32], thumbnail: Option<&[u8]>) -> Result<(), WriteError> {
        self.push_with_frames(record, vector, &[], thumbnail)
    }

    /// [`push`](Self::push) with the entry's per-frame embeddings (time order, prepared like `vector`), for
    /// retrieval frame by frame. An index holds the frame-vectors section when any entry has frames.
    pub fn push_with_frames(
        &mut self,
        record: EntryRecord,
        vector: &[f32],
        frames: &[Vec<f32>],
        thumbnail: Option<&[u8]>,
    ) -> Result<(), WriteError> {
        let entry = self.records.len();
        for (frame, f) in frames.iter().enumerate() {
            if f.len() != self.dim || f.iter().any(|v| !v.is_finite()) {
                return Err(WriteError::FrameVector { entry, frame, got: f.len(), expected: self.dim });
            }
        }
        if vector.len() != self.dim {
            return Err(WriteError::Dimension { entry, got: vector.len(), expected: self.dim });
        }
        if vector.iter().any(|v| !v.is_finite()) {
            return Err(WriteError::NonFinite { entry });
        }
        if self.meta.operation(&record.operation).is_none() {
            return Err(WriteError::UnknownOperation { entry, operation: record.operation });
        }
        let bytes = element_bytes(self.element, vector, entry)?;
        // The norm of the values as stored (after f16 rounding), which is what the search divides by.
        let stored = |v: f32| match self.element {
            ElementType::F32 => v,
            ElementType::F16 => half::f16::from_f32(v).to_f32(),
        };
        let norm2: f64 = vector.iter().map(|v| (stored(*v) as f64).powi(2)).sum();
        self.file.write_all(&bytes).map_err(io_at(&self.tmp))?;
        self.vec_crc.update(&bytes);
        self.vec_len += bytes.len() as u64;
        self.norms.push(norm2.sqrt() as f32);
        let thumb = thumbnail.unwrap_or(&[]);
        self.spool.write_all(thumb).map_err(io_at(&self.spool_path))?;
        let prev = self.thumb_ends.last().copied().unwrap_or(0);
        self.thumb_ends.push(prev + thumb.len() as u64);
        if !frames.is_empty() && self.frames.is_none() {
            let f = File::create(&self.frames_path).map_err(io_at(&self.frames_path))?;
            self.frames = Some(BufWriter::new(f));
        }
        if let Some(out) = self.frames.as_mut() {
            for f in frames {
                let bytes = element_bytes(self.element, f, entry)?;
                out.write_all(&bytes).map_err(io_at(&self.frames_path))?;
            }
        }
        let before = self.frame_ends.last().copied().unwrap_or(0);
        self.frame_ends.push(before + frames.len() as u64);
        self.records.push(record);
        Ok(())
    }

    fn pad_to_alignment(&mut self, pos: &mut u64) -> Result<(), WriteError> {
        let aligned = align_up(*pos).unwrap_or(*pos);
        self.file.write_all(&vec![0u8; (aligned - *pos) as usize]).map_err(io_at(&self.tmp))?;
        *pos = aligned;
        Ok(())
    }

    fn section(&mut self, pos: &mut u64, kind: u32, flags: u32, bytes: &[u8]) -> Result<Section, WriteError> {
        self.pad_to_alignment(pos)?;
        self.file.write_all(bytes).map_err(io_at(&self.tmp))?;
        let s = Section { kind, flags, offset: *pos, len: bytes.len() as u64, crc: crc32fast::hash(bytes) };
        *pos += bytes.len() as u64;
        Ok(s)
    }

    /// Writes the remaining sections, the table and the header, then atomically replaces the target.
    pub fn finish(mut self) -> Result<(), WriteError> {
        if self.records.is_empty() {
            return Err(WriteError::Empty);
        }
        let mut sections = vec![Section {
            kind: kind::VECTORS,
            flags: FLAG_REQUIRED,
            offset: VECTORS_OFFSET,
            len: self.vec_len,
            crc: std::mem::take(&mut self.vec_crc).finalize(),
        }];
        let mut pos = VECTORS_OFFSET + self.vec_len;
        let norms: Vec<u8> = self.norms.iter().flat_map(|n| n.to_le_bytes()).collect();
        sections.push(self.section(&mut pos, kind::NORMS, FLAG_REQUIRED, &norms)?);
        let records = postcard::to_allocvec(&self.records)?;
        sections.push(self.section(&mut pos, kind::RECORDS, FLAG_REQUIRED, &records)?);
        let meta = postcard::to_allocvec(&self.meta)?;
        sections.push(self.section(&mut pos, kind::META, FLAG_REQUIRED, &meta)?);
        let settings = postcard::to_allocvec(&self.settings)?;
        let flags = if self.settings.is_default() { 0 } else { FLAG_REQUIRED };
        sections.push(self.section(&mut pos, kind::SETTINGS, flags, &settings)?);
        if let Some(version) = self.compositor {
            let bytes = postcard::to_allocvec(&version)?;
            sections.push(self.section(&mut pos, kind::COMPOSITOR, FLAG_REQUIRED, &bytes)?);
        }
        if !self.difference.is_empty() {
            let bytes = postcard::to_allocvec(&self.difference)?;
            sections.push(self.section(&mut pos, kind::DIFFERENCE, FLAG_REQUIRED, &bytes)?);
        }
        if !self.regions.is_empty() {
            let bytes = postcard::to_allocvec(&self.regions)?;
            sections.push(self.section(&mut pos, kind::REGION, FLAG_REQUIRED, &bytes)?);
        }
        if self.thumb_ends.last().copied().unwrap_or(0) > 0 {
            sections.push(self.thumbnail_section(&mut pos)?);
        }
        if self.frames.is_some() {
            sections.push(self.frame_vectors_section(&mut pos)?);
        }

        if sections.len() > WRITER_SECTIONS {
            return Err(WriteError::TooManySections(sections.len()));
        }
        let mut table = Vec::with_capacity(sections.len() * SECTION_ENTRY_LEN);
        for s in &sections {
            table.extend_from_slice(&s.kind.to_le_bytes());
            table.extend_from_slice(&s.flags.to_le_bytes());
            table.extend_from_slice(&s.offset.to_le_bytes());
            table.extend_from_slice(&s.len.to_le_bytes());
            table.extend_from_slice(&s.crc.to_le_bytes());
            table.extend_from_slice(&0u32.to_le_bytes());
        }
        let mut header = [0u8; HEADER_LEN];
        header[0..8].copy_from_slice(MAGIC);
        header[at::MAJOR..at::MAJOR + 2].copy_from_slice(&FORMAT_MAJOR.to_le_bytes());
        header[at::MINOR..at::MINOR + 2].copy_from_slice(&FORMAT_MINOR.to_le_bytes());
        header[at::ELEMENT..at::ELEMENT + 4].copy_from_slice(&self.element.code().to_le_bytes());
        header[at::DIMENSION..at::DIMENSION + 4].copy_from_slice(&(self.dim as u32).to_le_bytes());
        header[at::SECTIONS..at::SECTIONS + 4].copy_from_slice(&(sections.len() as u32).to_le_bytes());
        header[at::COUNT..at::COUNT + 8].copy_from_slice(&(self.records.len() as u64).to_le_bytes());
        header[at::TABLE_OFFSET..at::TABLE_OFFSET + 8].copy_from_slice(&(HEADER_LEN as u64).to_le_bytes());
        header[at::TABLE_CRC..at::TABLE_CRC + 4].copy_from_slice(&crc32fast::hash(&table).to_le_bytes());
        let crc = crc32fast::hash(&header[..at::HEADER_CRC]);
        header[at::HEADER_CRC..].copy_from_slice(&crc.to_le_bytes());

        let tmp = self.tmp.clone();
        let result = (|| -> io::Result<()> {
            self.file.flush()?;
            let file = &mut self.file.file;
            file.seek(SeekFrom::Start(0))?;
            file.write_all(&header)?;
            file.write_all(&table)?;
            file.sync_all()?;
            fs::rename(&tmp, &self.target)?;
            let dir = match self.target.parent() {
                Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
                _ => PathBuf::from("."),
            };
            // Make the rename itself durable.
            File::open(dir)?.sync_all()
        })();
        result.map_err(io_at(&tmp))?;
        self.finished = true;
        Ok(())
    }

    /// Thumbnails: u64 count, (count + 1) u64 offsets into the blob, the blob (JPEG bytes, entry after entry).
    fn thumbnail_section(&mut self, pos: &mut u64) -> Result<Section, WriteError> {
        self.spool.flush().map_err(io_at(&self.spool_path))?;
        let (ends, spool) = (std::mem::take(&mut self.thumb_ends), self.spool_path.clone());
        self.spooled_section(pos, kind::THUMBNAILS, &ends, &spool)
    }

    /// Frame vectors: u64 entry count, (count + 1) u64 offsets in frames, then the frames' elements row after row.
    fn frame_vectors_section(&mut self, pos: &mut u64) -> Result<Section, WriteError> {
        if let Some(f) = self.frames.as_mut() {
            f.flush().map_err(io_at(&self.frames_path))?;
        }
        let (ends, spool) = (std::mem::take(&mut self.frame_ends), self.frames_path.clone());
        self.spooled_section(pos, kind::FRAME_VECTORS, &ends, &spool)
    }

    /// An optional section of the shape both spooled sections share: u64 entry count, (count + 1) u64 offsets from
    /// 0 to the running `ends`, then the spool file's bytes copied in.
    fn spooled_section(&mut self, pos: &mut u64, kind: u32, ends: &[u64], spool: &Path) -> Result<Section, WriteError> {
        let mut head = Vec::with_capacity(8 * (ends.len() + 2));
        head.extend_from_slice(&(ends.len() as u64).to_le_bytes());
        head.extend_from_slice(&0u64.to_le_bytes());
        for end in ends {
            head.extend_from_slice(&end.to_le_bytes());
        }
        self.pad_to_alignment(pos)?;
        let offset = *pos;
        let mut crc = crc32fast::Hasher::new();
        self.file.write_all(&head).map_err(io_at(&self.tmp))?;
        crc.update(&head);
        let mut from = File::open(spool).map_err(io_at(spool))?;
        let mut buf = vec![0u8; 1 << 16];
        let mut copied = 0u64;
        loop {
            let n = from.read(&mut buf).map_err(io_at(spool))?;
            if n == 0 {
                break;
            }
            self.file.write_all(&buf[..n]).map_err(io_at(&self.tmp))?;
            crc.update(&buf[..n]);
            copied += n as u64;
        }
        let len = head.len() as u64 + copied;
        *pos += len;
        Ok(Section { kind, flags: 0, offset, len, crc: crc.finalize() })
    }
}

/// `vector` in the file's element type, little-endian.
fn element_bytes(element: ElementType, vector: &[f32], entry: usize) -> Result<Vec<u8>, WriteError> {
    let mut bytes = Vec::with_capacity(vector.len() * element.size());
    for v in vector {
        match element {
            ElementType::F32 => bytes.extend_from_slice(&v.to_le_bytes()),
            ElementType::F16 => {
                let h = half::f16::from_f32(*v);
                if !h.is_finite() {
                    return Err(WriteError::NonFinite { entry });
                }
                bytes.extend_from_slice(&h.to_le_bytes());
            }
        }
    }
    Ok(bytes)
}

impl Drop for IndexWriter {
    fn drop(&mut self) {
        // An unfinished writer leaves nothing behind; the target is untouched.
        if !self.finished {
            let _ = fs::remove_file(&self.tmp);
        }
        let _ = fs::remove_file(&self.spool_path);
        let _ = fs::remove_file(&self.frames_path);
    }
}

#[cfg(test)]
mod huge_chunk_tests {
    use super::*;

    /// Records the length of every write it receives.
    #[derive(Default)]
    struct Recorder {
        bytes: Vec<u8>,
        writes: Vec<usize>,
    }

    impl Write for Recorder {
        fn write(&mut self, data: &[u8]) -> io::Result<usize> {
            self.bytes.extend_from_slice(data);
            self.writes.push(data.len());
            Ok(data.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn every_write_but_the_last_is_one_aligned_huge_chunk() {
        let mut w = HugeChunks::new(Recorder::default());
        let mut expected = Vec::new();
        // Pieces of awkward sizes, one larger than a chunk, so writes straddle chunk boundaries.
        for (i, len) in [4096usize, 2048, 3 * HUGE_CHUNK + 17, 1, 65_536, 999].into_iter().enumerate() {
            let piece: Vec<u8> = (0..len).map(|j| (i * 31 + j) as u8).collect();
            w.write_all(&piece).unwrap();
            expected.extend_from_slice(&piece);
        }
        w.flush().unwrap();
        let rec = w.file;
        assert_eq!(rec.bytes, expected, "bytes pass through unchanged and in order");
        let (last, full) = rec.writes.split_last().unwrap();
        assert!(full.iter().all(|&n| n == HUGE_CHUNK), "writes before the tail: {full:?}");
        assert_eq!(*last, expected.len() % HUGE_CHUNK);
    }
}
