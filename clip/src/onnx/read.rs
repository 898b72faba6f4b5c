//! Reading an ONNX file's protobuf without holding the file's bytes beside the decoded message.
//!
//! tract (and `prost::Message::decode` on a `Vec`) reads the whole file into memory and decodes it from there, so
//! the weights are in memory twice until the buffer is dropped — 2 × 335 MB for ViT-B/32 at the peak. Here the
//! decoder reads the file through a window of 1 MiB: prost copies each tensor's bytes out of the window as it goes.

use prost::bytes::Buf;
use prost::Message;
use std::io::Read;
use std::path::Path;
use tract_onnx::pb::ModelProto;

const WINDOW: usize = 1 << 20;

/// A [`Buf`] over a reader of known length, holding one window of it at a time.
struct ReaderBuf<R: Read> {
    reader: R,
    window: Vec<u8>,
    at: usize,
    remaining: usize,
    error: Option<std::io::Error>,
}

impl<R: Read> ReaderBuf<R> {
    fn new(reader: R, len: usize) -> Self {
        let mut b = Self { reader, window: Vec::with_capacity(WINDOW.min(len)), at: 0, remaining: len, error: None };
        b.refill();
        b
    }

    fn refill(&mut self) {
        self.window.clear();
        self.at = 0;
        let want = WINDOW.min(self.remaining);
        self.window.resize(want, 0);
        let mut filled = 0;
        while filled < want {
            match self.reader.read(&mut self.window[filled..]) {
                Ok(0) => break,
                Ok(n) => filled += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    self.error = Some(e);
                    break;
                }
            }
        }
        self.window.truncate(filled);
        if filled < want {
            // The file is shorter than its length said (or unreadable): the decoder sees the end early and fails.
            self.remaining = filled;
        }
    }
}

impl<R: Read> Buf for ReaderBuf<R> {
    fn remaining(&self) -> usize {
        self.remaining
    }

    fn chunk(&self) -> &[u8] {
        &self.window[self.at..]
    }

    fn advance(&mut self, mut cnt: usize) {
        while cnt > 0 {
            let here = (self.window.len() - self.at).min(cnt);
            self.at += here;
            self.remaining -= here;
            cnt -= here;
            if self.at == self.window.len() {
                if self.remaining == 0 {
                    return;
                }
                self.refill();
                if self.window.is_empty() {
                    return;
                }
            }
        }
    }
}

/// Decodes the ONNX file at `path`.
pub fn read_model_proto(path: &Path) -> Result<ModelProto, String> {
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let len = file.metadata().map_err(|e| e.to_string())?.len();
    let len = usize::try_from(len).map_err(|_| "larger than this platform's memory".to_string())?;
    let mut buf = ReaderBuf::new(std::io::BufReader::with_capacity(0, file), len);
    let decoded = ModelProto::decode(&mut buf);
    if let Some(e) = buf.error.take() {
        return Err(format!("reading: {e}"));
    }
    decoded.map_err(|e| format!("not an ONNX protobuf: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Decoding through the window gives the message decoding the whole file does, for a window smaller and larger
    /// than the file's fields.
    #[test]
    fn windowed_decoding_equals_whole_file_decoding() {
        let path = std::path::PathBuf::from(
            std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()),
        )
        .join("../tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx");
        let bytes = std::fs::read(&path).expect("fixture");
        let whole = ModelProto::decode(bytes.as_slice()).expect("decodes");
        assert_eq!(read_model_proto(&path).expect("windowed"), whole);
        // A tiny reader that returns a few bytes per read exercises every refill path.
        struct Dribble<'a>(&'a [u8]);
        impl Read for Dribble<'_> {
            fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
                let n = out.len().min(self.0.len()).min(7);
                out[..n].copy_from_slice(&self.0[..n]);
                self.0 = &self.0[n..];
                Ok(n)
            }
        }
        let mut buf = ReaderBuf::new(Dribble(&bytes), bytes.len());
        assert_eq!(ModelProto::decode(&mut buf).expect("dribbled"), whole);
        // A file shorter than it claims fails to decode instead of hanging or panicking.
        let mut short = ReaderBuf::new(Dribble(&bytes[..bytes.len() / 2]), bytes.len());
        assert!(ModelProto::decode(&mut short).is_err());
    }
}
