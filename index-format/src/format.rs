//! On-disk layout of format version 1 (see `FORMAT.md` beside this crate for the full specification).

use serde::{Deserialize, Serialize};

pub const MAGIC: &[u8; 8] = b"FAILRAGX";
pub const FORMAT_MAJOR: u16 = 1;
/// 1: the optional settings section (raw embeddings, per-rate compositions). 2: the compositor section. 3: the
/// difference section. 4: the region section.
pub const FORMAT_MINOR: u16 = 4;
/// Fixed header; the section table follows at [`HEADER_LEN`].
pub const HEADER_LEN: usize = 64;
pub const SECTION_ENTRY_LEN: usize = 32;
pub const MAX_SECTIONS: u32 = 64;
/// Every section starts at a multiple of this.
pub const SECTION_ALIGN: usize = 64;
pub const MAX_DIMENSION: u32 = 65_536;

/// Header field offsets.
pub(crate) mod at {
    pub const MAJOR: usize = 8;
    pub const MINOR: usize = 10;
    pub const ELEMENT: usize = 12;
    pub const DIMENSION: usize = 16;
    pub const SECTIONS: usize = 20;
    pub const COUNT: usize = 24;
    pub const TABLE_OFFSET: usize = 32;
    pub const TABLE_CRC: usize = 40;
    pub const HEADER_CRC: usize = 60;
}

/// How vector components are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ElementType {
    F32,
    /// IEEE binary16: half the bytes; queries stay f32, entries are widened while scanning.
    F16,
}

impl ElementType {
    pub fn code(self) -> u32 {
        match self {
            Self::F32 => 0,
            Self::F16 => 1,
        }
    }
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            0 => Some(Self::F32),
            1 => Some(Self::F16),
            _ => None,
        }
    }
    pub fn size(self) -> usize {
        match self {
            Self::F32 => 4,
            Self::F16 => 2,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
        }
    }
}

/// Section kinds. Unknown kinds are skipped unless their entry carries [`FLAG_REQUIRED`].
pub mod kind {
    /// postcard [`super::IndexMeta`]: model identity and per-operation settings.
    pub const META: u32 = 1;
    /// postcard `Vec<EntryRecord>`, one per vector.
    pub const RECORDS: u32 = 2;
    /// count × dimension elements, row-major.
    pub const VECTORS: u32 = 3;
    /// count f32: the L2 norm of each stored vector (after f16 rounding, if any).
    pub const NORMS: u32 = 4;
    /// Optional: a JPEG thumbnail per entry, the examples the VLM stage sends.
    pub const THUMBNAILS: u32 = 5;
    /// postcard [`super::IndexSettings`] (since 1.1): how the vectors were prepared and the per-rate compositions.
    /// Absent means the defaults; marked required when its content is not the default, so a 1.0 reader refuses a
    /// file it would otherwise query wrongly.
    pub const SETTINGS: u32 = 6;
    /// Optional (since 1.1): each entry's per-frame embeddings, for retrieval frame by frame.
    pub const FRAME_VECTORS: u32 = 7;
    /// Since 1.2, required when present: postcard u32, the version of the compositor that composed the entries'
    /// images (its resampling). A reader that composes otherwise must refuse the file, so a 1.1 reader does.
    pub const COMPOSITOR: u32 = 8;
    /// Since 1.3, required when present: postcard `Vec<String>`, the operations whose entries' composites are made of
    /// each frame's difference from the window's first (what moved). A reader that composes those windows from the
    /// plain frames would compare unlike images, so a 1.2 reader refuses the file.
    pub const DIFFERENCE: u32 = 9;
    /// Since 1.4, required when present: postcard `Vec<OperationRegion>`, the region of interest every frame of an
    /// operation's entries was cropped to before it was tiled or embedded alone. A reader that does not crop live
    /// frames alike would compare whole frames with cropped ones, so a 1.3 reader refuses the file.
    pub const REGION: u32 = 10;

    pub fn name(kind: u32) -> &'static str {
        match kind {
            META => "meta",
            RECORDS => "records",
            VECTORS => "vectors",
            NORMS => "norms",
            THUMBNAILS => "thumbnails",
            SETTINGS => "settings",
            FRAME_VECTORS => "frame_vectors",
            COMPOSITOR => "compositor",
            DIFFERENCE => "difference",
            REGION => "region",
            _ => "unknown",
        }
    }
}

/// A section a reader must understand to use the file.
pub const FLAG_REQUIRED: u32 = 1;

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

/// The meta section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexMeta {
    pub model: ModelIdentity,
    pub operations: Vec<OperationSettings>,
}

/// How the stored vectors relate to the encoder's output. Queries must be prepared the same way.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Embeddings {
    /// Scaled to unit L2 norm (the default). On unit vectors cosine, L2 and dot rank identically (L2² = 2 − 2·cos).
    #[default]
    Unit,
    /// The encoder's output as it is: the metrics differ, as in the method's paper.
    Raw,
}

impl Embeddings {
    pub const ALL: [Self; 2] = [Self::Unit, Self::Raw];

    pub fn name(self) -> &'static str {
        match self {
            Self::Unit => "unit",
            Self::Raw => "raw",
        }
    }

    pub fn parse(text: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|e| e.name() == text.trim().to_ascii_lowercase())
    }

    /// The encoder's output `raw` as this index stores it and must be queried with. A zero vector stays zero.
    pub fn prepare(self, mut raw: Vec<f32>) -> Vec<f32> {
        if self == Self::Unit {
            let norm = raw.iter().map(|v| (*v as f64) * (*v as f64)).sum::<f64>().sqrt();
            if norm > 0.0 {
                raw.iter_mut().for_each(|v| *v = (*v as f64 / norm) as f32);
            }
        }
        raw
    }
}

/// The composition of one operation at one sampling rate, where it differs from the operation's own (the method's
/// paper uses more frames per window at higher rates).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RateComposition {
    pub operation: String,
    pub rate_hz: f32,
    pub composition: CompositionSettings,
}

/// The settings section.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct IndexSettings {
    pub embeddings: Embeddings,
    pub rate_compositions: Vec<RateComposition>,
}

impl IndexSettings {
    /// A reader that ignores this section would use such a file wrongly.
    pub fn is_default(&self) -> bool {
        self.embeddings == Embeddings::Unit && self.rate_compositions.is_empty()
    }
}

/// A region of interest: a rectangle of a frame in fractions of its width and height, so that it means the same
/// part of the view at any camera resolution. Every frame is cropped to it before it is tiled or embedded alone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Region {
    pub x: f32,
    pub y: f32,
    pub width: f32,
    pub height: f32,
}

impl Region {
    /// Why these four numbers are not a region inside the frame, if they are not.
    pub fn check(&self) -> Result<(), &'static str> {
        let Self { x, y, width, height } = *self;
        if ![x, y, width, height].iter().all(|v| v.is_finite()) {
            return Err("a number is not finite");
        }
        if x < 0.0 || y < 0.0 {
            return Err("x and y are fractions from the frame's left and top edge, 0 or more");
        }
        if width <= 0.0 || height <= 0.0 {
            return Err("width and height are fractions of the frame, more than 0");
        }
        // A little slack: 0.1 + 0.9 is not exactly 1 in binary.
        if x + width > 1.0 + 1e-4 || y + height > 1.0 + 1e-4 {
            return Err("the region reaches past the frame's right or bottom edge (x + width or y + height above 1)");
        }
        Ok(())
    }

    /// The region in pixels of a `width` x `height` frame: (left, top, width, height), at least one pixel each way
    /// and never past the frame (for any numbers, checked or not).
    pub fn pixels(&self, width: u32, height: u32) -> (u32, u32, u32, u32) {
        let at = |f: f32, of: u32| ((f.clamp(0.0, 1.0) * of as f32).round() as u32).min(of.saturating_sub(1));
        let (x0, y0) = (at(self.x, width), at(self.y, height));
        let span = |f: f32, of: u32, from: u32| {
            ((f.clamp(0.0, 1.0) * of as f32).round() as u32).clamp(1, of.saturating_sub(from).max(1))
        };
        (x0, y0, span(self.width, width, x0), span(self.height, height, y0))
    }

    /// `x,y,w,h` as a person writes it on a command line.
    pub fn parse(text: &str) -> Result<Self, String> {
        let numbers: Vec<f32> = text
            .split(',')
            .map(|v| v.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("{text:?}: X,Y,W,H are four numbers"))?;
        let [x, y, width, height] = numbers[..] else {
            return Err(format!("{text:?}: X,Y,W,H are four numbers, fractions of the frame"));
        };
        let region = Self { x, y, width, height };
        region.check().map_err(|why| format!("{text:?}: {why}"))?;
        Ok(region)
    }
}

impl std::fmt::Display for Region {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{},{},{},{}", self.x, self.y, self.width, self.height)
    }
}

/// The region of interest of one operation's entries (the `region` section).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OperationRegion {
    pub operation: String,
    pub region: Region,
}

/// Whether two sampling rates are the same rate (rates are written in folder names and configs as decimals).
pub fn same_rate(a: f32, b: f32) -> bool {
    (a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1.0)
}

impl IndexMeta {
    pub fn operation(&self, name: &str) -> Option<&OperationSettings> {
        self.operations.iter().find(|o| o.name == name)
    }
}

pub(crate) fn align_up(value: u64) -> Option<u64> {
    let a = SECTION_ALIGN as u64;
    value.checked_add(a - 1).map(|v| v / a * a)
}
