//! Bearer tokens (the VLM host's, the review page's): read from a file or a systemd credential, never from the command line, never logged.

use std::path::{Path, PathBuf};

/// Why a token cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum SecretError {
    #[error("reading the token file {}: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    #[error("the token file {} is empty", .0.display())]
    Empty(PathBuf),
    #[error("the token in {} contains spaces or control characters", .0.display())]
    Characters(PathBuf),
}

/// A secret whose `Debug` and `Display` print `***`.
#[derive(Clone)]
pub struct Secret(String);

impl Secret {
    /// Reads the first line of `path` (surrounding whitespace removed).
    pub fn from_file(path: &Path) -> Result<Self, SecretError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| SecretError::Read { path: path.to_path_buf(), source })?;
        let token = text.lines().next().unwrap_or("").trim().to_string();
        if token.is_empty() {
            return Err(SecretError::Empty(path.to_path_buf()));
        }
        if token.bytes().any(|b| b.is_ascii_control() || b == b' ') {
            return Err(SecretError::Characters(path.to_path_buf()));
        }
        Ok(Self(token))
    }

    /// The token of systemd's `LoadCredential=ollama-token:…`, if the unit passes one.
    pub fn from_credentials() -> Option<Result<Self, SecretError>> {
        Self::from_credential("ollama-token")
    }

    /// The systemd credential `name` (`LoadCredential=name:…`), if the unit passes one.
    pub fn from_credential(name: &str) -> Option<Result<Self, SecretError>> {
        let dir = std::env::var_os("CREDENTIALS_DIRECTORY")?;
        let path = Path::new(&dir).join(name);
        path.is_file().then(|| Self::from_file(&path))
    }

    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("***")
    }
}

impl std::fmt::Display for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("***")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn never_printed_and_read_from_the_first_line() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("token");
        std::fs::write(&p, "s3cret-token\n").expect("write");
        let s = Secret::from_file(&p).expect("token");
        assert_eq!(s.expose(), "s3cret-token");
        assert_eq!(format!("{s:?} {s}"), "*** ***");
        std::fs::write(&p, "\n").expect("write");
        assert!(matches!(Secret::from_file(&p), Err(SecretError::Empty(_))));
        std::fs::write(&p, "two words\n").expect("write");
        assert!(matches!(Secret::from_file(&p), Err(SecretError::Characters(_))));
        let missing = dir.path().join("absent");
        let error = Secret::from_file(&missing).expect_err("absent");
        assert!(error.to_string().contains("reading the token file"), "{error}");
    }
}
