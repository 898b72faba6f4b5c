//! The frame service's per-sample header and its validation.

use crate::fixed_str::FixedStr;
use iceoryx2::prelude::ZeroCopySend;

/// Bumped on any change of [`FrameHeader`]'s layout or meaning. Also part of the iceoryx2 type name, so a bridge and
/// an agent built from different layouts refuse to connect instead of misreading each other.
pub const FRAME_LAYOUT_VERSION: u32 = 1;

/// Largest accepted width or height. Bounds the allocation a hostile or corrupt header can ask for.
pub const MAX_FRAME_DIMENSION: u32 = 8192;

/// Pixel layouts a frame can carry. Stored in the header as a `u32` code, because an out-of-range enum read from
/// shared memory would be undefined behaviour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PixelFormat {
    /// 3 bytes per pixel, R, G, B, rows top to bottom.
    Rgb8 = 1,
}

impl PixelFormat {
    pub const fn code(self) -> u32 {
        self as u32
    }

    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::Rgb8),
            _ => None,
        }
    }

    pub const fn bytes_per_pixel(self) -> u32 {
        match self {
            Self::Rgb8 => 3,
        }
    }
}

/// Header of one frame sample; the payload is `[u8]` of exactly `stride * height` bytes.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("failrag::FrameHeader/v1")]
#[repr(C)]
pub struct FrameHeader {
    /// [`FRAME_LAYOUT_VERSION`] of the writer.
    pub layout_version: u32,
    /// [`PixelFormat`] code.
    pub pixel_format: u32,
    /// Per-bridge-process counter, starting at 0; gaps mean dropped frames upstream.
    pub sequence: u64,
    /// Capture time, ns since the Unix epoch.
    pub capture_wall_ns: u64,
    /// Capture time, ns of CLOCK_MONOTONIC.
    pub capture_mono_ns: u64,
    pub width: u32,
    pub height: u32,
    /// Bytes from the start of one row to the next, `>= width * bytes_per_pixel`.
    pub stride: u32,
    pub _reserved: u32,
    /// The camera id the bridge publishes under (NUL-padded UTF-8).
    pub camera_id: FixedStr<32>,
}

/// What a validated header promises about its payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameGeometry {
    pub width: u32,
    pub height: u32,
    pub stride: u32,
    pub format: PixelFormat,
}

impl FrameGeometry {
    pub fn rgb8(width: u32, height: u32) -> Self {
        Self { width, height, stride: width * 3, format: PixelFormat::Rgb8 }
    }

    /// `stride * height`, the exact payload length.
    pub fn payload_len(&self) -> usize {
        self.stride as usize * self.height as usize
    }
}

/// Why a frame was rejected. Each reason is counted separately by the consumer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("frame layout version {found}, this build reads {FRAME_LAYOUT_VERSION}")]
    LayoutVersion { found: u32 },
    #[error("unknown pixel format code {0}")]
    PixelFormat(u32),
    #[error("frame size {width}x{height} outside 1..={MAX_FRAME_DIMENSION}")]
    Dimensions { width: u32, height: u32 },
    #[error("stride {stride} is less than width {width} x {bpp} bytes per pixel")]
    Stride { stride: u32, width: u32, bpp: u32 },
    #[error("payload of {actual} bytes, header says stride {stride} x height {height} = {expected}")]
    PayloadSize { actual: usize, expected: usize, stride: u32, height: u32 },
    #[error("capture time {capture_mono_ns} ns is {ahead_ms} ms ahead of this machine's monotonic clock")]
    FromTheFuture { capture_mono_ns: u64, ahead_ms: u64 },
    #[error("capture wall time {capture_wall_ns} ns is beyond what a signed 64-bit timestamp holds (year 2262)")]
    WallTimeOutOfRange { capture_wall_ns: u64 },
}

/// How far a frame's monotonic capture time may be ahead of the reader's clock: the bridge and the agent read the same
/// CLOCK_MONOTONIC, so anything ahead is a bug or a forged header; a little slack covers the two reads' order.
pub const MAX_CLOCK_AHEAD_NS: u64 = 1_000_000_000;

impl FrameHeader {
    /// Header for a frame captured now.
    pub fn new(camera_id: FixedStr<32>, sequence: u64, geometry: FrameGeometry, wall_ns: u64, mono_ns: u64) -> Self {
        Self {
            layout_version: FRAME_LAYOUT_VERSION,
            pixel_format: geometry.format.code(),
            sequence,
            capture_wall_ns: wall_ns,
            capture_mono_ns: mono_ns,
            width: geometry.width,
            height: geometry.height,
            stride: geometry.stride,
            _reserved: 0,
            camera_id,
        }
    }

    /// Checks the header against itself and against the payload it came with. A frame that fails is never used.
    /// Checks the capture times against the reader's monotonic clock `now_mono_ns`: the same clock as the bridge's, so
    /// a frame from the future (or one near the integer limit, where sums of periods overflow) is refused.
    pub fn check_times(&self, now_mono_ns: u64) -> Result<(), FrameError> {
        let ahead = self.capture_mono_ns.saturating_sub(now_mono_ns);
        if ahead > MAX_CLOCK_AHEAD_NS {
            return Err(FrameError::FromTheFuture {
                capture_mono_ns: self.capture_mono_ns,
                ahead_ms: ahead / 1_000_000,
            });
        }
        if self.capture_wall_ns > i64::MAX as u64 {
            return Err(FrameError::WallTimeOutOfRange { capture_wall_ns: self.capture_wall_ns });
        }
        Ok(())
    }

    pub fn validate(&self, payload_len: usize) -> Result<FrameGeometry, FrameError> {
        if self.layout_version != FRAME_LAYOUT_VERSION {
            return Err(FrameError::LayoutVersion { found: self.layout_version });
        }
        let format = PixelFormat::from_code(self.pixel_format).ok_or(FrameError::PixelFormat(self.pixel_format))?;
        let (width, height) = (self.width, self.height);
        if width == 0 || height == 0 || width > MAX_FRAME_DIMENSION || height > MAX_FRAME_DIMENSION {
            return Err(FrameError::Dimensions { width, height });
        }
        let bpp = format.bytes_per_pixel();
        // width <= 8192 and bpp <= 4, so this cannot overflow a u32.
        if self.stride < width * bpp {
            return Err(FrameError::Stride { stride: self.stride, width, bpp });
        }
        let expected = self.stride as usize * height as usize;
        if payload_len != expected {
            return Err(FrameError::PayloadSize { actual: payload_len, expected, stride: self.stride, height });
        }
        Ok(FrameGeometry { width, height, stride: self.stride, format })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(w: u32, h: u32, stride: u32) -> FrameHeader {
        let mut hd = FrameHeader::new(FixedStr::new("cam").expect("fits"), 7, FrameGeometry::rgb8(w, h), 1, 2);
        hd.stride = stride;
        hd
    }

    #[test]
    fn frames_from_the_future_or_near_the_integer_limit_are_refused() {
        let mut h = header(4, 2, 12);
        let now = 5_000_000_000;
        h.capture_mono_ns = now + MAX_CLOCK_AHEAD_NS / 2;
        assert!(h.check_times(now).is_ok(), "within the slack");
        h.capture_mono_ns = now - 1;
        assert!(h.check_times(now).is_ok());
        h.capture_mono_ns = now + 3_000_000_000;
        assert!(matches!(h.check_times(now), Err(FrameError::FromTheFuture { ahead_ms: 3000, .. })));
        h.capture_mono_ns = u64::MAX - 5;
        assert!(matches!(h.check_times(now), Err(FrameError::FromTheFuture { .. })));
        h.capture_mono_ns = now;
        h.capture_wall_ns = u64::MAX;
        assert!(matches!(h.check_times(now), Err(FrameError::WallTimeOutOfRange { .. })));
    }

    #[test]
    fn accepts_consistent_frames() {
        let g = header(4, 2, 12).validate(24).expect("valid");
        assert_eq!(g, FrameGeometry::rgb8(4, 2));
        // padded rows are fine when the payload matches the stride
        assert_eq!(header(4, 2, 16).validate(32).expect("valid").stride, 16);
    }

    #[test]
    fn rejects_inconsistent_frames() {
        assert!(matches!(header(4, 2, 12).validate(23), Err(FrameError::PayloadSize { .. })));
        assert!(matches!(header(4, 2, 11).validate(22), Err(FrameError::Stride { .. })));
        assert!(matches!(header(0, 2, 0).validate(0), Err(FrameError::Dimensions { .. })));
        assert!(matches!(header(9000, 2, 27000).validate(54000), Err(FrameError::Dimensions { .. })));
        let mut bad = header(4, 2, 12);
        bad.pixel_format = 99;
        assert_eq!(bad.validate(24), Err(FrameError::PixelFormat(99)));
        bad = header(4, 2, 12);
        bad.layout_version = 2;
        assert_eq!(bad.validate(24), Err(FrameError::LayoutVersion { found: 2 }));
    }

    #[test]
    fn layout_is_stable() {
        // Clients in other languages mirror this layout; a change must bump FRAME_LAYOUT_VERSION.
        assert_eq!(std::mem::size_of::<FrameHeader>(), 80);
        assert_eq!(std::mem::offset_of!(FrameHeader, sequence), 8);
        assert_eq!(std::mem::offset_of!(FrameHeader, capture_mono_ns), 24);
        assert_eq!(std::mem::offset_of!(FrameHeader, stride), 40);
        assert_eq!(std::mem::offset_of!(FrameHeader, camera_id), 48);
    }
}
