//! From a source spec (`--source`) to the source that reads it: ffmpeg's inputs, a folder, or a synthetic scene.

use crate::dir::DirSource;
use crate::ffmpeg::{FfmpegOptions, FfmpegSource, Input};
use crate::source::{FrameSource, SourceError};
use crate::synthetic::SyntheticSource;
use std::path::Path;

/// Parses a source spec: `file:PATH`, `rtsp://…`, `http(s)://…`, `v4l2:/dev/videoN` (through ffmpeg), `dir:PATH` or
/// `synthetic:SEED`. `stop` ends a live source's reconnect waits.
pub fn open_source(
    spec: &str,
    looping: bool,
    ffmpeg: &FfmpegOptions,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> Result<Box<dyn FrameSource>, SourceError> {
    if let Some(input) = Input::parse(spec, looping) {
        return Ok(Box::new(FfmpegSource::open(input, ffmpeg.clone(), stop)?));
    }
    if let Some(path) = spec.strip_prefix("dir:") {
        return Ok(Box::new(DirSource::open(Path::new(path), looping)?));
    }
    if let Some(seed) = spec.strip_prefix("synthetic:") {
        let seed = seed.parse::<u64>().map_err(|_| SourceError::Seed(seed.to_string()))?;
        return Ok(Box::new(SyntheticSource::new(seed)));
    }
    Err(SourceError::Unknown(spec.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_specs_are_explained() {
        let open = |spec: &str| open_source(spec, false, &Default::default(), Default::default());
        assert!(matches!(open("webcam"), Err(SourceError::Unknown(_))));
        assert!(matches!(open("synthetic:abc"), Err(SourceError::Seed(_))));
        assert!(matches!(open("dir:/nonexistent/x"), Err(SourceError::Dir { .. })));
    }
}
