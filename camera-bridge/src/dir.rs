//! `dir:PATH`: a folder of images replayed in name order.

use crate::source::{FrameSource, Next, SourceError};

use std::path::{Path, PathBuf};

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

#[cfg(test)]
mod tests {
    use super::*;
    use image::RgbImage;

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
}
