//! Frame sources: where the bridge gets pixels from.

use crate::synthetic::SyntheticScene;
use image::RgbImage;
use std::path::{Path, PathBuf};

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

/// Parses a source spec: `file:PATH`, `rtsp://…`, `http(s)://…`, `v4l2:/dev/videoN` (through ffmpeg), `dir:PATH` or
/// `synthetic:SEED`. `stop` ends a live source's reconnect waits.
pub fn open_source(
    spec: &str,
    looping: bool,
    ffmpeg: &crate::ffmpeg::FfmpegOptions,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> Result<Box<dyn FrameSource>, SourceError> {
    if let Some(input) = crate::ffmpeg::Input::parse(spec, looping) {
        return Ok(Box::new(crate::ffmpeg::FfmpegSource::open(input, ffmpeg.clone(), stop)?));
    }
    if let Some(path) = spec.strip_prefix("dir:") {
        return Ok(Box::new(DirSource::open(Path::new(path), looping)?));
    }
    if let Some(seed) = spec.strip_prefix("synthetic:") {
        let seed = seed.parse::<u64>().map_err(|_| SourceError::Seed(seed.to_string()))?;
        return Ok(Box::new(SyntheticSource { scene: SyntheticScene::new(seed), index: 0 }));
    }
    Err(SourceError::Unknown(spec.to_string()))
}

/// Image files of a directory, in byte order of their names ([`failrag_process::list_images`]).
fn list_images(dir: &Path) -> Result<Vec<PathBuf>, SourceError> {
    failrag_process::list_images(dir).map_err(|source| SourceError::Dir { path: dir.to_path_buf(), source })
}

/// Replays a folder of images in name order. All frames must have the size of the first decodable one; others are
/// skipped and counted (the frame service's slice size is fixed when the publisher is created).
pub struct DirSource {
    dir: PathBuf,
    files: Vec<PathBuf>,
    next: usize,
    looping: bool,
    size: Option<(u32, u32)>,
    skipped: u64,
    delivered_in_pass: u64,
}

impl DirSource {
    pub fn open(dir: &Path, looping: bool) -> Result<Self, SourceError> {
        let files = list_images(dir)?;
        if files.is_empty() {
            return Err(SourceError::EmptyDir(dir.to_path_buf()));
        }
        Ok(Self { dir: dir.to_path_buf(), files, next: 0, looping, size: None, skipped: 0, delivered_in_pass: 0 })
    }
}

impl FrameSource for DirSource {
    fn next(&mut self) -> Result<Next, SourceError> {
        loop {
            if self.next >= self.files.len() {
                if !self.looping {
                    return Ok(Next::End);
                }
                if self.delivered_in_pass == 0 {
                    return Err(SourceError::NothingDecodable(self.dir.clone()));
                }
                self.next = 0;
                self.delivered_in_pass = 0;
            }
            let path = &self.files[self.next];
            self.next += 1;
            let frame = match failrag_process::read_image(path) {
                Ok(img) => img,
                Err(e) => {
                    self.skipped += 1;
                    tracing::warn!(file = %path.display(), error = %e, "skipping undecodable frame");
                    continue;
                }
            };
            let size = frame.dimensions();
            match self.size {
                None => self.size = Some(size),
                Some(first) if first != size => {
                    self.skipped += 1;
                    tracing::warn!(file = %path.display(), width = size.0, height = size.1, expected_width = first.0,
                        expected_height = first.1, "skipping frame whose size differs from the first frame");
                    continue;
                }
                Some(_) => {}
            }
            self.delivered_in_pass += 1;
            return Ok(Next::Frame(frame));
        }
    }

    fn describe(&self) -> String {
        format!(
            "dir:{} ({} images{})",
            self.dir.display(),
            self.files.len(),
            if self.looping { ", looping" } else { "" }
        )
    }

    fn skipped(&self) -> u64 {
        self.skipped
    }
}

/// Deterministic moving shapes, endless.
pub struct SyntheticSource {
    scene: SyntheticScene,
    index: u64,
}

impl FrameSource for SyntheticSource {
    fn next(&mut self) -> Result<Next, SourceError> {
        let frame = self.scene.frame(self.index);
        self.index += 1;
        Ok(Next::Frame(frame))
    }

    fn describe(&self) -> String {
        format!("synthetic:{}", self.scene.seed())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dir_source_replays_in_name_order_and_skips_bad_files() {
        let dir = tempfile::tempdir().expect("tempdir");
        for (name, shade) in [("b.png", 20u8), ("a.png", 10), ("c.png", 30)] {
            RgbImage::from_pixel(4, 3, image::Rgb([shade, 0, 0])).save(dir.path().join(name)).expect("save");
        }
        std::fs::write(dir.path().join("broken.png"), b"not a png").expect("write");
        RgbImage::new(5, 5).save(dir.path().join("d-other-size.png")).expect("save");
        let mut src = DirSource::open(dir.path(), false).expect("open");
        let mut shades = Vec::new();
        while let Next::Frame(f) = src.next().expect("next") {
            shades.push(f.get_pixel(0, 0)[0]);
        }
        assert_eq!(shades, vec![10, 20, 30]);
        assert_eq!(src.skipped(), 2);
    }

    #[test]
    fn dir_source_loops() {
        let dir = tempfile::tempdir().expect("tempdir");
        RgbImage::new(2, 2).save(dir.path().join("a.png")).expect("save");
        let mut src = DirSource::open(dir.path(), true).expect("open");
        for _ in 0..5 {
            assert!(matches!(src.next().expect("next"), Next::Frame(_)));
        }
    }

    #[test]
    fn bad_specs_are_explained() {
        let open = |spec: &str| open_source(spec, false, &Default::default(), Default::default());
        assert!(matches!(open("webcam"), Err(SourceError::Unknown(_))));
        assert!(matches!(open("synthetic:abc"), Err(SourceError::Seed(_))));
        assert!(matches!(open("dir:/nonexistent/x"), Err(SourceError::Dir { .. })));
    }
}
