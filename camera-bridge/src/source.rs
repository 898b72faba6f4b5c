//! Frame sources: where the bridge gets pixels from.

use image::RgbImage;
use std::path::PathBuf;

/// One decoded frame, tightly packed RGB8.
pub type Frame = RgbImage;

/// What a source yields next.
pub enum Next {
    Frame(Frame),
    /// The source has no more frames (a replay that does not loop).
    End,
}

/// Errors that stop a source for good. Errors on single frames (an undecodable file) are logged and skipped by the
/// source itself.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error(
        "unknown source {0:?}; expected file:PATH, rtsp://…, http(s)://…, v4l2:/dev/videoN, dir:PATH or synthetic:SEED"
    )]
    Unknown(String),
    #[error("{0}")]
    Ffmpeg(String),
    /// A failure of one kind of source, typed by that source (ffmpeg's: `ProbeError`, `UrlFileError`).
    #[error(transparent)]
    Backend(Box<dyn std::error::Error + Send + Sync + 'static>),
    #[error("cannot read directory {path}: {source}")]
    Dir { path: PathBuf, source: std::io::Error },
    #[error("directory {0} holds no .png/.jpg/.jpeg frames")]
    EmptyDir(PathBuf),
    #[error("no frame in {0} could be decoded")]
    NothingDecodable(PathBuf),
    #[error("invalid synthetic seed {0:?}; expected an unsigned integer")]
    Seed(String),
}

pub trait FrameSource: Send {
    /// The next frame; blocks as long as the source needs to produce it.
    fn next(&mut self) -> Result<Next, SourceError>;
    /// For logs.
    fn describe(&self) -> String;
    /// Frames the source had to skip (undecodable, wrong size).
    fn skipped(&self) -> u64 {
        0
    }
    /// A live source delivers frames at its own rate (the publish loop then drops to the target rate instead of
    /// pacing); a replay is paced by the publish loop.
    fn is_live(&self) -> bool {
        false
    }
    /// Times the source reconnected after its stream stopped.
    fn reconnects(&self) -> u64 {
        0
    }
    /// Frames the source dropped because the publish loop was still busy with earlier ones.
    fn dropped(&self) -> u64 {
        0
    }
}
