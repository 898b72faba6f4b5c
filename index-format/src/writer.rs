//! Writing an index: deterministic bytes for the same input, and atomic (temporary file in the target's directory,
//! fsync, rename), so the target path holds either the old index or the complete new one, never half of one.

use crate::format::*;
use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("vector of entry {entry} has {got} dimensions, the index has {expected}")]
    Dimension { entry: usize, got: usize, expected: usize },
    #[error("vector of entry {entry} contains a non-finite value")]
    NonFinite { entry: usize },
    #[error("entry {entry} names operation {operation:?}, which has no settings in the index")]
    UnknownOperation { entry: usize, operation: String },
    #[error("the index has no entries")]
    Empty,
    #[error("cannot encode the meta section: {0}")]
    Encode(#[from] postcard::Error),
    #[error("writing {path}: {source}")]
    Io { path: PathBuf, source: io::Error },
}

/// Collects entries, then writes the file in one go.
pub struct IndexWriter {
    model: ModelIdentity,
    operations: Vec<OperationSettings>,
    entries: Vec<EntryRecord>,
    vectors: Vec<f32>,
}

impl IndexWriter {
    pub fn new(model: ModelIdentity, operations: Vec<OperationSettings>) -> Self {
        Self { model, operations, entries: Vec::new(), vectors: Vec::new() }
    }

    pub fn dimension(&self) -> usize {
        self.model.embedding_dim as usize
    }

    /// Adds one entry. The vector is stored as given; callers store L2-normalised embeddings.
    pub fn push(&mut self, record: EntryRecord, vector: &[f32]) -> Result<(), WriteError> {
        let entry = self.entries.len();
        if vector.len() != self.dimension() {
            return Err(WriteError::Dimension { entry, got: vector.len(), expected: self.dimension() });
        }
        if vector.iter().any(|v| !v.is_finite()) {
            return Err(WriteError::NonFinite { entry });
        }
        if !self.operations.iter().any(|o| o.name == record.operation) {
            return Err(WriteError::UnknownOperation { entry, operation: record.operation });
        }
        self.entries.push(record);
        self.vectors.extend_from_slice(vector);
        Ok(())
    }

    /// The complete file contents.
    pub fn to_bytes(&self) -> Result<Vec<u8>, WriteError> {
        if self.entries.is_empty() {
            return Err(WriteError::Empty);
        }
        let meta = IndexMeta { model: self.model.clone(), operations: self.operations.clone(), entries: self.entries.clone() };
        let meta_bytes = postcard::to_allocvec(&meta)?;
        let meta_offset = HEADER_LEN;
        let vec_offset = align_up(meta_offset + meta_bytes.len(), VECTOR_ALIGN).unwrap_or(usize::MAX);
        let vec_len = self.vectors.len() * 4;

        let mut out = vec![0u8; vec_offset + vec_len];
        out[meta_offset..meta_offset + meta_bytes.len()].copy_from_slice(&meta_bytes);
        for (chunk, v) in out[vec_offset..].chunks_exact_mut(4).zip(&self.vectors) {
            chunk.copy_from_slice(&v.to_le_bytes());
        }
        let meta_crc = crc32fast::hash(&meta_bytes);
        let vec_crc = crc32fast::hash(&out[vec_offset..]);

        let h = &mut out[..HEADER_LEN];
        h[0..8].copy_from_slice(MAGIC);
        h[8..10].copy_from_slice(&FORMAT_MAJOR.to_le_bytes());
        h[10..12].copy_from_slice(&FORMAT_MINOR.to_le_bytes());
        h[12..16].copy_from_slice(&ELEMENT_F32.to_le_bytes());
        h[16..20].copy_from_slice(&(self.dimension() as u32).to_le_bytes());
        h[24..32].copy_from_slice(&(self.entries.len() as u64).to_le_bytes());
        h[32..40].copy_from_slice(&(meta_offset as u64).to_le_bytes());
        h[40..48].copy_from_slice(&(meta_bytes.len() as u64).to_le_bytes());
        h[48..56].copy_from_slice(&(vec_offset as u64).to_le_bytes());
        h[56..64].copy_from_slice(&(vec_len as u64).to_le_bytes());
        h[64..68].copy_from_slice(&meta_crc.to_le_bytes());
        h[68..72].copy_from_slice(&vec_crc.to_le_bytes());
        let header_crc = crc32fast::hash(&h[0..72]);
        h[72..76].copy_from_slice(&header_crc.to_le_bytes());
        Ok(out)
    }

    /// Writes the index to `path` atomically.
    pub fn write(&self, path: &Path) -> Result<(), WriteError> {
        let bytes = self.to_bytes()?;
        let io_err = |source| WriteError::Io { path: path.to_path_buf(), source };
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let file_name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "index".into());
        let tmp = dir.join(format!(".{file_name}.tmp-{}", std::process::id()));
        let result = (|| {
            let mut file = File::create(&tmp)?;
            file.write_all(&bytes)?;
            file.sync_all()?;
            drop(file);
            fs::rename(&tmp, path)?;
            // Make the rename itself durable.
            File::open(&dir)?.sync_all()
        })();
        if result.is_err() {
            let _ = fs::remove_file(&tmp);
        }
        result.map_err(io_err)
    }
}
