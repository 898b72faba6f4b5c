//! Files shared by the dataset, the capture store and teaching: names, the one atomic write, and the images the
//! index stores and the VLM is sent (JPEG, thumbnails).

use image::RgbImage;
use std::io::Write;
use std::path::Path;

/// The last component of `p` as text (lossy), empty when it has none.
pub fn name_of(p: &Path) -> String {
    p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Parses a rate folder name (`2hz`, `0.5Hz`).
pub fn parse_rate(name: &str) -> Option<f32> {
    let lower = name.to_ascii_lowercase();
    let number = lower.strip_suffix("hz")?;
    number.parse::<f32>().ok().filter(|r| r.is_finite() && *r > 0.0)
}

/// Side of the JPEG thumbnail stored per entry (the example image the VLM stage sends).
pub const THUMBNAIL_SIDE: u32 = 336;

/// The composed image as a JPEG thumbnail.
pub fn thumbnail_jpeg(img: &RgbImage) -> Result<Vec<u8>, image::ImageError> {
    let small = image::imageops::resize(img, THUMBNAIL_SIDE, THUMBNAIL_SIDE, image::imageops::FilterType::Triangle);
    encode_jpeg(&small, 85)
}

/// An image as JPEG file bytes (what the index stores and the VLM is sent).
pub fn encode_jpeg(image: &RgbImage, quality: u8) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality).encode_image(image)?;
    Ok(out)
}

/// Writes `bytes` to `path` so that a reader finds the old file or the whole new one, never part of it: into a
/// temporary name beside it (`.tmp-<name>.<pid>`), its data synced, then renamed into place; the temporary file is
/// removed when a step fails. (A whole window is written the same way as a folder, in the capture store.)
pub fn write_file_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "file".into());
    let tmp = path.with_file_name(format!(".tmp-{name}.{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_data()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Removes from `dir` the temporary files of [`write_file_atomically`] (`.tmp-<name>.<pid>`) whose writer is gone (a
/// process killed between its write and its rename); another process's write still under way keeps its file.
/// Returns how many went.
pub fn remove_atomic_leftovers(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    let mut removed = 0;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name.strip_prefix(".tmp-").and_then(|t| t.rsplit_once('.')).and_then(|(_, p)| p.parse().ok())
        else {
            continue;
        };
        let is_file = e.file_type().is_ok_and(|t| t.is_file());
        if is_file
            && pid != std::process::id()
            && failrag_index::leftovers::process_is_gone(pid)
            && std::fs::remove_file(e.path()).is_ok()
        {
            removed += 1;
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_killed_writers_temporary_file_goes_and_a_living_ones_stays() {
        let dir = tempfile::tempdir().expect("tmp");
        let gone = dir.path().join(".tmp-verdict-2.json.9999999");
        let living = dir.path().join(format!(".tmp-label.json.{}", std::os::unix::process::parent_id()));
        let kept = ["verdict-1.json", ".tmp-odd"].map(|n| dir.path().join(n));
        for f in [&gone, &living].into_iter().chain(&kept) {
            std::fs::write(f, b"x").expect("write");
        }
        assert_eq!(remove_atomic_leftovers(dir.path()), 1);
        assert!(!gone.exists() && living.exists() && kept.iter().all(|f| f.exists()));
    }

    #[test]
    fn a_file_written_atomically_replaces_the_old_one_whole_and_leaves_no_temporary_name() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("label.json");
        write_file_atomically(&path, b"first").expect("writes");
        write_file_atomically(&path, b"second, longer").expect("replaces");
        assert_eq!(std::fs::read(&path).expect("reads"), b"second, longer");
        let names: Vec<String> =
            std::fs::read_dir(dir.path()).expect("dir").map(|e| name_of(&e.expect("entry").path())).collect();
        assert_eq!(names, ["label.json"]);
        // A folder that is not there: an error, and nothing written anywhere.
        let missing = dir.path().join("gone").join("label.json");
        assert!(write_file_atomically(&missing, b"x").is_err());
        assert!(!dir.path().join("gone").exists());
    }

    #[test]
    fn rate_folder_names_parse_as_hertz() {
        assert_eq!(parse_rate("2hz"), Some(2.0));
        assert_eq!(parse_rate("0.05Hz"), Some(0.05));
        assert_eq!(parse_rate("fast"), None);
        assert_eq!(parse_rate("0hz"), None);
    }
}
