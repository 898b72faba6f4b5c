//! On-disk layout of format version 0.
//!
//! ```text
//! offset  size  field
//!      0     8  magic b"FAILRAGX"
//!      8     2  major version (u16 LE) = 0
//!     10     2  minor version (u16 LE)
//!     12     4  element type (u32 LE): 0 = f32
//!     16     4  dimension (u32 LE)
//!     20     4  reserved, 0
//!     24     8  entry count (u64 LE)
//!     32     8  meta section offset      40  8  meta section length
//!     48     8  vector section offset    56  8  vector section length
//!     64     4  CRC-32 of the meta section
//!     68     4  CRC-32 of the vector section
//!     72     4  CRC-32 of bytes 0..72
//!     76    52  zero
//!    128     …  meta section: postcard-encoded [`IndexMeta`]
//!      …     …  zero padding to a multiple of 64
//!      …     …  vector section: count × dimension f32 LE, row-major, 64-byte aligned
//! ```

use serde::{Deserialize, Serialize};

pub const MAGIC: &[u8; 8] = b"FAILRAGX";
pub const FORMAT_MAJOR: u16 = 0;
pub const FORMAT_MINOR: u16 = 1;
pub const HEADER_LEN: usize = 128;
pub const VECTOR_ALIGN: usize = 64;
pub const ELEMENT_F32: u32 = 0;

/// The embedding model the vectors came from. Queries must come from the same model: the agent compares the
/// digest of the model file it loads with this one and refuses a mismatch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelIdentity {
    /// File name of the model, for people.
    pub name: String,
    /// SHA-256 of the model file, lowercase hex.
    pub sha256: String,
    /// Square input side the model expects (224 for ViT-B/32).
    pub input_size: u32,
    pub embedding_dim: u32,
}

/// How the N frames of a window are tiled into one time-sequence image. Stored per operation in the index and
/// used unchanged for live windows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompositionSettings {
    /// N, frames per window.
    pub frames_per_window: u32,
    pub columns: u32,
    pub rows: u32,
    /// Every frame is resized to exactly this tile.
    pub tile_width: u32,
    pub tile_height: u32,
    /// The tiled grid is centred on a square canvas of this side, filled with `background`, so the encoder's
    /// centre crop keeps every frame.
    pub canvas_side: u32,
    pub background: [u8; 3],
}

/// Settings of one operation in the index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OperationSettings {
    pub name: String,
    /// The operation's answer template (failure objects and their fields), as JSON text.
    pub template_json: String,
    pub composition: CompositionSettings,
}

/// One labelled instance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EntryRecord {
    pub operation: String,
    pub scenario: String,
    /// Sampling rate the instance's frames were taken at.
    pub rate_hz: f32,
    pub instance: String,
    /// The scenario's ground truth, filled from the operation's answer template, as JSON text.
    pub ground_truth_json: String,
}

/// Everything in the meta section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexMeta {
    pub model: ModelIdentity,
    pub operations: Vec<OperationSettings>,
    /// One per vector, in vector order.
    pub entries: Vec<EntryRecord>,
}

impl IndexMeta {
    pub fn operation(&self, name: &str) -> Option<&OperationSettings> {
        self.operations.iter().find(|o| o.name == name)
    }
}

pub(crate) fn align_up(value: usize, align: usize) -> Option<usize> {
    value.checked_add(align - 1).map(|v| v / align * align)
}
