//! A fixed-capacity, NUL-padded UTF-8 string that can live in a `#[repr(C)]` shared-memory header.

use iceoryx2::prelude::ZeroCopySend;
use std::fmt;

/// Up to `N` bytes of UTF-8, padded with NUL. Reading never trusts the bytes: invalid UTF-8 from a foreign writer
/// is reported, not assumed away.
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct FixedStr<const N: usize> {
    bytes: [u8; N],
}

/// The text does not fit or contains NUL.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum FixedStrError {
    #[error("{len} bytes do not fit in a {cap}-byte field")]
    TooLong { len: usize, cap: usize },
    #[error("NUL byte inside the text")]
    ContainsNul,
}

impl<const N: usize> FixedStr<N> {
    pub const CAPACITY: usize = N;

    pub fn new(text: &str) -> Result<Self, FixedStrError> {
        if text.len() > N {
            return Err(FixedStrError::TooLong { len: text.len(), cap: N });
        }
        if text.as_bytes().contains(&0) {
            return Err(FixedStrError::ContainsNul);
        }
        let mut bytes = [0u8; N];
        bytes[..text.len()].copy_from_slice(text.as_bytes());
        Ok(Self { bytes })
    }

    /// Like [`FixedStr::new`] but cuts the text at the last character boundary that fits.
    pub fn truncated(text: &str) -> Self {
        let mut end = text.len().min(N);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let cut = &text[..end];
        let cut = cut.split('\0').next().unwrap_or("");
        let mut bytes = [0u8; N];
        bytes[..cut.len()].copy_from_slice(cut.as_bytes());
        Self { bytes }
    }

    /// The text up to the first NUL, or `None` if those bytes are not UTF-8.
    pub fn as_str(&self) -> Option<&str> {
        let end = self.bytes.iter().position(|&b| b == 0).unwrap_or(N);
        std::str::from_utf8(&self.bytes[..end]).ok()
    }

    /// The text, with invalid UTF-8 replaced, for logs and error messages.
    pub fn to_string_lossy(&self) -> String {
        let end = self.bytes.iter().position(|&b| b == 0).unwrap_or(N);
        String::from_utf8_lossy(&self.bytes[..end]).into_owned()
    }
}

impl<const N: usize> Default for FixedStr<N> {
    fn default() -> Self {
        Self { bytes: [0u8; N] }
    }
}

impl<const N: usize> fmt::Debug for FixedStr<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.to_string_lossy())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_rejects() {
        let s = FixedStr::<8>::new("cell-1").expect("fits");
        assert_eq!(s.as_str(), Some("cell-1"));
        assert_eq!(FixedStr::<4>::new("toolong"), Err(FixedStrError::TooLong { len: 7, cap: 4 }));
        assert_eq!(FixedStr::<8>::new("a\0b"), Err(FixedStrError::ContainsNul));
        assert_eq!(FixedStr::<8>::new("12345678").expect("exactly full").as_str(), Some("12345678"));
    }

    #[test]
    fn truncates_on_char_boundary() {
        // "é" is two bytes; cutting at 3 bytes must not split it.
        assert_eq!(FixedStr::<3>::truncated("aéé").as_str(), Some("aé"));
    }

    #[test]
    fn invalid_utf8_is_reported() {
        let s = FixedStr::<4> { bytes: [0xff, 0xfe, 0, 0] };
        assert_eq!(s.as_str(), None);
        assert_eq!(s.to_string_lossy(), "\u{fffd}\u{fffd}");
    }
}
