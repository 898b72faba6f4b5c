//! A camera URL's credentials: the password put into the URL and the URL kept out of ffmpeg's command line (a file
//! only the service reads), and passwords redacted from whatever a log line shows.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

/// Why a password cannot go into a camera's URL.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PasswordError {
    #[error("the camera password is empty or holds one of @ / ? # or a space, which a URL cannot carry")]
    Unusable,
    #[error("the source is not a URL")]
    NotAUrl,
    #[error("the source URL names no user ({scheme}://USER@{authority}/…); the password needs one")]
    NoUser { scheme: String, authority: String },
    #[error("the source URL carries a password already; give it in one place only")]
    AlreadyGiven,
}

/// Why a camera's URL file cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum UrlFileError {
    #[error(transparent)]
    Password(#[from] PasswordError),
    #[error("cannot write the camera's URL file {}: {source}", path.display())]
    Write { path: PathBuf, source: std::io::Error },
}

/// A network camera's URL with its password, handed to ffmpeg and ffprobe in a file instead of on their command
/// lines: `/proc/PID/cmdline` is readable by every user of the machine, a file of mode 0600 in the service's runtime
/// directory only by the service. The file is an ffconcat script of one entry (ffmpeg's concat demuxer opens the URL
/// as its only input, with the input's options as `option` lines); it is removed when the source is dropped.
#[derive(Debug)]
pub struct HiddenUrl {
    pub(crate) path: std::path::PathBuf,
}

impl HiddenUrl {
    /// What goes before the file's path in place of the input's own options and URL.
    pub(crate) const DEMUXER_ARGS: [&'static str; 6] = [
        "-f",
        "concat",
        "-safe",
        "0",
        "-protocol_whitelist",
        "file,rtsp,rtsps,rtp,srtp,udp,tcp,tls,http,https,httpproxy,crypto",
    ];

    /// For a network camera's `url`: the URL with `password` put in, or the URL as given if it carries a password
    /// itself (so that at least ffmpeg's command line does not show it). `None` when there is no password.
    pub fn for_network(
        url: &str,
        password: Option<&str>,
        rtsp_transport: Option<&str>,
    ) -> Result<Option<Self>, UrlFileError> {
        let full = match password {
            Some(pw) => with_password(url, pw)?,
            None if redact_url(url) != url => url.to_string(),
            None => return Ok(None),
        };
        let mut script = format!("ffconcat version 1.0\nfile '{}'\n", full.replace('\'', "'\\''"));
        if url.starts_with("rtsp") {
            script.push_str("option timeout 5000000\n");
            if let Some(t) = rtsp_transport {
                script.push_str(&format!("option rtsp_transport {t}\n"));
            }
        } else {
            script.push_str("option rw_timeout 5000000\n");
        }
        let dir = std::env::var_os("RUNTIME_DIRECTORY")
            .and_then(|d| std::env::split_paths(&d).next())
            .unwrap_or_else(std::env::temp_dir);
        remove_stale_url_files(&dir);
        static COUNT: AtomicU64 = AtomicU64::new(0);
        let n = COUNT.fetch_add(1, Ordering::Relaxed);
        let path = dir.join(format!("failrag-source-{}-{n}.ffconcat", std::process::id()));
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&path)
            .map_err(|source| UrlFileError::Write { path: path.clone(), source })?;
        file.write_all(script.as_bytes()).map_err(|source| UrlFileError::Write { path: path.clone(), source })?;
        Ok(Some(Self { path }))
    }
}

/// Removes the URL files of bridges that are gone (killed with SIGKILL, they could not remove their own): a file
/// whose process id is no longer running. Other cameras' bridges share the directory, so only dead ones' go.
fn remove_stale_url_files(dir: &std::path::Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name.strip_prefix("failrag-source-").and_then(|r| r.split('-').next()) else { continue };
        if pid.parse::<u32>().is_ok() && !std::path::Path::new("/proc").join(pid).exists() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

impl Drop for HiddenUrl {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// `scheme://user@host/…` with `:password` put after the user. The password is taken as it is (no percent-encoding),
/// so characters that would end the user part are refused.
pub fn with_password(url: &str, password: &str) -> Result<String, PasswordError> {
    if password.is_empty() || password.chars().any(|c| matches!(c, '@' | '/' | '?' | '#') || c.is_whitespace()) {
        return Err(PasswordError::Unusable);
    }
    let (scheme, rest) = url.split_once("://").ok_or(PasswordError::NotAUrl)?;
    let authority_end = rest.find(['/', '?', '#']).unwrap_or(rest.len());
    let (authority, path) = rest.split_at(authority_end);
    let Some((user, host)) = authority.rsplit_once('@') else {
        return Err(PasswordError::NoUser { scheme: scheme.to_string(), authority: authority.to_string() });
    };
    if user.contains(':') {
        return Err(PasswordError::AlreadyGiven);
    }
    Ok(format!("{scheme}://{user}:{password}@{host}{path}"))
}

/// `scheme://user:password@host/…` with the password replaced by `***`; anything else unchanged. ffmpeg and ffprobe
/// also print the URL they were given in their errors, so their lines pass through here too.
pub fn redact_url(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(i) = rest.find("://") {
        let (head, tail) = rest.split_at(i + 3);
        out.push_str(head);
        let authority_end = tail.find(['/', '?', '#', ' ', '\'', '"']).unwrap_or(tail.len());
        let authority = &tail[..authority_end];
        match authority.rfind('@') {
            Some(at) => {
                let userinfo = &authority[..at];
                match userinfo.find(':') {
                    Some(colon) => {
                        out.push_str(&userinfo[..colon]);
                        out.push_str(":***");
                    }
                    None => out.push_str(userinfo),
                }
                out.push_str(&authority[at..]);
            }
            None => out.push_str(authority),
        }
        rest = &tail[authority_end..];
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_password_goes_into_the_url_and_the_url_into_a_private_file() {
        assert_eq!(with_password("rtsp://viewer@cam:554/s1", "pw").expect("ok"), "rtsp://viewer:pw@cam:554/s1");
        let no_user = with_password("rtsp://cam/s1", "pw").expect_err("no user");
        assert!(matches!(no_user, PasswordError::NoUser { .. }) && no_user.to_string().contains("names no user"));
        assert_eq!(with_password("rtsp://v:x@cam/s1", "pw"), Err(PasswordError::AlreadyGiven));
        assert_eq!(with_password("rtsp://v@cam/s1", "a@b"), Err(PasswordError::Unusable));
        assert_eq!(with_password("cam/s1", "pw"), Err(PasswordError::NotAUrl));
        let url = "rtsp://viewer@cam/s1";
        let hidden = HiddenUrl::for_network(url, Some("it's"), Some("tcp")).expect("written").expect("a password");
        let text = std::fs::read_to_string(&hidden.path).expect("read");
        assert!(text.starts_with("ffconcat version 1.0\nfile 'rtsp://viewer:it'\\''s@cam/s1'\n"), "{text}");
        assert!(text.contains("option rtsp_transport tcp"), "{text}");
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&hidden.path).expect("meta").permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "only the service reads it");
        let path = hidden.path.clone();
        drop(hidden);
        assert!(!path.exists(), "removed with the source");
        // A file left by a bridge that was killed is removed by the next one; a live bridge's is kept.
        let dir = std::env::temp_dir();
        let dead = dir.join("failrag-source-4194300-0.ffconcat");
        let alive = dir.join(format!("failrag-source-{}-999.ffconcat", std::process::id()));
        std::fs::write(&dead, "x").expect("write");
        std::fs::write(&alive, "x").expect("write");
        let again = HiddenUrl::for_network(url, Some("it's"), Some("tcp")).expect("written").expect("a password");
        assert!(!dead.exists() && alive.exists());
        drop(again);
        let _ = std::fs::remove_file(&alive);
        assert!(HiddenUrl::for_network(url, None, None).expect("ok").is_none(), "no password, no file");
    }

    #[test]
    fn passwords_in_urls_are_redacted_wherever_they_appear() {
        assert_eq!(redact_url("rtsp://admin:s3cr:et@10.0.0.21:554/stream1"), "rtsp://admin:***@10.0.0.21:554/stream1");
        assert_eq!(redact_url("rtsp://10.0.0.21/stream"), "rtsp://10.0.0.21/stream");
        assert_eq!(redact_url("http://user@cam/x"), "http://user@cam/x");
        assert_eq!(
            redact_url("rtsp://a:b@h/1: Connection refused, then 'rtsp://c:d@h2'"),
            "rtsp://a:***@h/1: Connection refused, then 'rtsp://c:***@h2'"
        );
        assert_eq!(redact_url("/dev/video0"), "/dev/video0");
    }
}
