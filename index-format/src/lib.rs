//! `.fidx`: the memory-mapped binary embedding index of labelled failure scenarios.
//!
//! One file holds, for every labelled instance (operation / scenario / sampling rate / instance), its embedding
//! (f32 or f16; L2-normalised unless built raw), a record with its ground-truth JSON and optionally a JPEG thumbnail; plus the identity of
//! the embedding model that made the vectors and the exact composition settings of each operation, so that live
//! windows are composed and embedded exactly as the index entries were. Layout: `FORMAT.md` beside this crate.
//!
//! The reader validates every offset, length and checksum before it hands out a slice, and never panics on any
//! bytes: a corrupt file is an [`IndexError`], never a crash.

mod format;
mod kernels;
pub use kernels::search_kernel;
pub mod leftovers;
mod lock;
pub(crate) mod reader;
mod search;
mod writer;

#[cfg(test)]
mod tests;

pub use format::{
    kind, same_rate, CompositionSettings, ElementType, Embeddings, EntryRecord, IndexMeta, IndexSettings,
    ModelIdentity, OperationRegion, OperationSettings, RateComposition, Region, FLAG_REQUIRED, FORMAT_MAJOR,
    FORMAT_MINOR, MAGIC,
};
pub use lock::{LockError, WriteLock};
pub use reader::{Index, IndexError, Vectors};
pub use search::{FrameAlignment, Hit, Metric, SearchFilter};
pub use writer::{IndexWriter, WriteError};
