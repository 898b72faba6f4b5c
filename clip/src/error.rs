//! The engine's one error type: what went wrong, with the file it concerns, so a caller can branch on the kind and a
//! person reads one sentence.

use std::path::PathBuf;

/// Why loading, running or rewriting a model failed.
#[derive(Debug, thiserror::Error)]
pub enum ClipError {
    /// The file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file is not an ONNX model tract can parse, type or optimise.
    #[error("cannot load ONNX model {}: {detail}", path.display())]
    Onnx { path: PathBuf, detail: String },
    /// The file is a valid model, but not a CLIP image encoder this engine can serve (inputs, outputs, shapes).
    #[error("{}: {reason}", path.display())]
    Unsupported { path: PathBuf, reason: String },
    /// A tensor handed to the model has the wrong size.
    #[error("{0}")]
    Input(String),
    /// The forward pass failed, or produced NaN or infinite values.
    #[error("inference failed: {0}")]
    Inference(String),
    /// `quantize` cannot rewrite this file.
    #[error("cannot quantize {}: {reason}", path.display())]
    Quantize { path: PathBuf, reason: String },
    /// `spatial_grid_file` cannot pool this file's feature map on a grid.
    #[error("cannot make a spatial encoder of {}: {reason}", path.display())]
    Spatial { path: PathBuf, reason: String },
}

impl ClipError {
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| Self::Io { path, source }
    }

    /// A tract error (an `anyhow::Error` inside tract) for `path`, its whole chain in one line.
    pub(crate) fn onnx(path: impl Into<PathBuf>) -> impl FnOnce(tract_onnx::prelude::TractError) -> Self {
        let path = path.into();
        move |e| Self::Onnx { path, detail: format!("{e:#}") }
    }

    pub(crate) fn unsupported(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Self::Unsupported { path: path.into(), reason: reason.into() }
    }
}

pub type Result<T, E = ClipError> = std::result::Result<T, E>;
