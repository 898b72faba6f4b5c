//! `failrag-agent model fetch` and `index fetch`: download a file by digest (an image-encoder ONNX file, an index
//! from a central store), resumably, check its SHA-256 (and, for an index, that it is a sound one), and move it into
//! place atomically. The file at the target path is either the old one or the complete, verified new one, never a
//! partial download.
//!
//! The download goes to `<target>.part`. An interrupted transfer leaves it there; the next attempt (automatic, up to
//! `retries`, or the next run) asks the server for the rest with an HTTP `Range` request and hashes the bytes already
//! on disk first. A server that ignores `Range` (answers 200) restarts the download from zero.

use anyhow::{bail, Context, Result};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// What to fetch.
#[derive(Debug, Clone)]
pub struct FetchRequest {
    pub url: String,
    /// Lower-case hex SHA-256 of the complete file.
    pub sha256: String,
    pub target: PathBuf,
    /// Further attempts after an interrupted transfer, each resuming where the last stopped.
    pub retries: u32,
    pub show_progress: bool,
}

/// What happened.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Fetched {
    /// The target already holds the file with this checksum; nothing was downloaded.
    AlreadyPresent,
    Downloaded {
        bytes: u64,
        resumed_from: u64,
        attempts: u32,
    },
}

use failrag_method::config::normalise_sha256;

fn part_path(target: &Path) -> PathBuf {
    let mut name = target.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".part");
    target.with_file_name(name)
}

/// Downloads `req.url` to `req.target` (see the module docs).
pub fn fetch(req: &FetchRequest) -> Result<Fetched> {
    fetch_checked(req, &|_| Ok(()))
}

/// [`fetch`], with `check` run on the complete download after its checksum and before it replaces the target: a
/// file that fails it is deleted and the target is left as it was.
pub fn fetch_checked(req: &FetchRequest, check: &dyn Fn(&Path) -> Result<()>) -> Result<Fetched> {
    let want = normalise_sha256(&req.sha256)?;
    if req.target.is_file()
        && failrag_clip::sha256_file(&req.target).with_context(|| format!("reading {}", req.target.display()))? == want
    {
        return Ok(Fetched::AlreadyPresent);
    }
    if let Some(dir) = req.target.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let part = part_path(&req.target);
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_connect(Some(Duration::from_secs(10)))
        // A stalled transfer fails (and is resumed) instead of hanging.
        .timeout_per_read(Some(Duration::from_secs(30)))
        .user_agent(concat!("failrag-agent/", env!("CARGO_PKG_VERSION")))
        .build()
        .into();
    let mut first_offset = None;
    let mut last_error = None;
    for attempt in 1..=req.retries + 1 {
        match attempt_once(&agent, req, &part) {
            Ok((bytes, offset)) => {
                let resumed_from = first_offset.unwrap_or(offset);
                let got = failrag_clip::sha256_file(&part).with_context(|| format!("reading {}", part.display()))?;
                if got != want {
                    let _ = std::fs::remove_file(&part);
                    bail!(
                        "checksum mismatch for {}: expected {want}, got {got} ({bytes} bytes); the download was deleted \
                         and {} is unchanged",
                        req.url,
                        req.target.display()
                    );
                }
                if let Err(e) = check(&part) {
                    let _ = std::fs::remove_file(&part);
                    bail!(
                        "{} has the expected checksum but is refused: {e:#}; the download was deleted and {} is unchanged",
                        req.url,
                        req.target.display()
                    );
                }
                // Atomic replacement: rename within the directory, then make the rename durable.
                std::fs::rename(&part, &req.target)
                    .with_context(|| format!("moving {} to {}", part.display(), req.target.display()))?;
                if let Some(dir) = req.target.parent().filter(|d| !d.as_os_str().is_empty()) {
                    if let Ok(d) = std::fs::File::open(dir) {
                        let _ = d.sync_all();
                    }
                }
                return Ok(Fetched::Downloaded { bytes, resumed_from, attempts: attempt });
            }
            Err(e) => {
                first_offset.get_or_insert(0);
                let kept = std::fs::metadata(&part).map(|m| m.len()).unwrap_or(0);
                tracing::warn!(attempt, kept_bytes = kept, "download interrupted: {e:#}");
                last_error = Some(e);
                if attempt <= req.retries {
                    std::thread::sleep(Duration::from_millis(500 * u64::from(attempt)));
                }
            }
        }
    }
    let kept = std::fs::metadata(&part).map(|m| m.len()).unwrap_or(0);
    Err(last_error.unwrap_or_else(|| anyhow::anyhow!("no attempt made")).context(format!(
        "downloading {} failed after {} attempts; {kept} bytes are kept in {} and the next run resumes from there",
        req.url,
        req.retries + 1,
        part.display()
    )))
}

/// One request: resumes from the partial file's length. Returns (total bytes on disk, offset resumed from).
fn attempt_once(agent: &ureq::Agent, req: &FetchRequest, part: &Path) -> Result<(u64, u64)> {
    let have = std::fs::metadata(part).map(|m| m.len()).unwrap_or(0);
    let mut request = agent.get(&req.url);
    if have > 0 {
        request = request.header("Range", format!("bytes={have}-"));
    }
    let resp = request.call().map_err(|e| anyhow::anyhow!("GET {}: {e}", req.url))?;
    let status = resp.status().as_u16();
    let (mut file, offset) = match status {
        206 if have > 0 => {
            let f = std::fs::OpenOptions::new()
                .append(true)
                .open(part)
                .with_context(|| format!("opening {}", part.display()))?;
            (f, have)
        }
        200 => {
            if have > 0 {
                tracing::info!("the server does not resume downloads; starting again from zero");
            }
            (std::fs::File::create(part).with_context(|| format!("creating {}", part.display()))?, 0)
        }
        // The partial file is already complete (or longer than the file): let the checksum decide.
        416 if have > 0 => return Ok((have, have)),
        other => bail!("GET {}: HTTP {other}", req.url),
    };
    let length: Option<u64> =
        resp.headers().get("content-length").and_then(|v| v.to_str().ok()).and_then(|v| v.parse().ok());
    let bar = if req.show_progress {
        let bar = indicatif::ProgressBar::new(length.map(|l| l + offset).unwrap_or(0));
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} {msg} [{bar:30}] {bytes}/{total_bytes} ({bytes_per_sec}, {eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        bar.set_message(req.target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default());
        bar.set_position(offset);
        Some(bar)
    } else {
        None
    };
    let mut body = resp.into_body();
    let mut reader = body.with_config().limit(u64::MAX).reader();
    let mut buf = vec![0u8; 1 << 16];
    let mut received = 0u64;
    loop {
        let n = reader.read(&mut buf).map_err(|e| anyhow::anyhow!("after {received} more bytes: {e}"))?;
        if n == 0 {
            break;
        }
        file.write_all(&buf[..n]).with_context(|| format!("writing {}", part.display()))?;
        received += n as u64;
        if let Some(b) = &bar {
            b.inc(n as u64);
        }
    }
    file.sync_all().with_context(|| format!("syncing {}", part.display()))?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    if let Some(l) = length {
        if received < l {
            bail!("the transfer ended after {received} of {l} bytes");
        }
    }
    Ok((offset + received, offset))
}

#[cfg(test)]
mod tests {
    use super::*;
    use sha2::{Digest, Sha256};

    #[test]
    fn sha256_spellings_and_part_names() {
        assert!(normalise_sha256(&"AB".repeat(32)).is_ok());
        assert!(normalise_sha256("abc").is_err());
        assert!(normalise_sha256(&"zz".repeat(32)).is_err());
        assert_eq!(part_path(Path::new("/m/clip.onnx")), PathBuf::from("/m/clip.onnx.part"));
        let empty: String = Sha256::digest(b"").iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(empty, "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
    }
}
