//! The view planner: which frames become part of a window, and when a window is complete.
//!
//! Sampling: one frame per `1/rate` seconds of *capture* time (the header's monotonic stamp), on a fixed schedule
//! so the effective rate does not drift when the camera's frame interval does not divide the period. A frame up
//! to a tenth of a period early still counts, which absorbs capture jitter when the camera runs at exactly the
//! sampling rate.
//!
//! Windows are tumbling by default: N kept frames make one window. With a stride S < N they overlap: a window
//! completes every S kept frames, made of the last N (the paper names the delay of waiting for N frames as its main
//! limitation; S = 1 gives a verdict per sampled frame). Each window holds its own frames. The window in progress
//! is discarded when
//! the stream breaks: a gap of more than 2.5 periods between kept frames (frames lost, bridge restarted) or a
//! sequence number that goes backwards (a new bridge process). A window is never stitched across a break.

use failrag_method::compose::MAX_FRAMES_PER_WINDOW;
use std::sync::Arc;

/// A frame copied out of shared memory.
#[derive(Debug, Clone)]
pub struct Frame {
    pub sequence: u64,
    pub capture_wall_ns: u64,
    pub capture_mono_ns: u64,
    /// The frame scaled to its tile of the window's composite (made by the intake from the shared-memory sample as
    /// the frame arrives; shared by the overlapping windows that hold the frame, each placing it in its own cell).
    pub tile: Arc<image::RgbImage>,
    /// The full-size frame, kept only when something needs it: frame-by-frame retrieval embeds it, the capture
    /// stores it. Otherwise `None`, and a window holds its tiles alone.
    pub image: Option<Arc<image::RgbImage>>,
    /// The frame's own embedding, when the camera retrieves frame by frame (set by the frame embedder).
    pub embedding: Option<Arc<Vec<f32>>>,
}

/// Decides from the header alone whether a frame is sampled, so unsampled frames are never copied.
#[derive(Debug, Clone)]
pub struct RateGate {
    period_ns: u64,
    next_due_ns: Option<u64>,
}

impl RateGate {
    pub fn new(rate_hz: f32) -> Self {
        Self { period_ns: (1e9 / rate_hz as f64).round() as u64, next_due_ns: None }
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// True if the frame captured at `mono_ns` is sampled.
    pub fn admit(&mut self, mono_ns: u64) -> bool {
        let tolerance = self.period_ns / 10;
        match self.next_due_ns {
            Some(due) if mono_ns.saturating_add(tolerance) < due => false,
            Some(due) => {
                // On schedule: the next slot is one period after this one. Far behind (a gap): resynchronise.
                let next = due + self.period_ns;
                self.next_due_ns = Some(if mono_ns >= next { mono_ns + self.period_ns } else { next });
                true
            }
            None => {
                self.next_due_ns = Some(mono_ns + self.period_ns);
                true
            }
        }
    }

    /// Forgets the schedule (after a stream break).
    pub fn reset(&mut self) {
        self.next_due_ns = None;
    }
}

/// A complete window: N frames in capture order.
#[derive(Debug, Clone)]
pub struct Window {
    pub id: u64,
    pub frames: heapless::Vec<Frame, MAX_FRAMES_PER_WINDOW>,
}

/// Why a partial window was thrown away.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Break {
    Gap,
    SequenceReset,
}

/// Groups sampled frames into windows.
#[derive(Debug)]
pub struct WindowAssembler {
    frames_per_window: usize,
    /// Frames dropped from the front after each window: N for tumbling windows, fewer for overlapping ones.
    stride: usize,
    max_gap_ns: u64,
    current: heapless::Vec<Frame, MAX_FRAMES_PER_WINDOW>,
    next_id: u64,
    pub discarded: u64,
}

impl WindowAssembler {
    pub fn new(frames_per_window: usize, period_ns: u64) -> Self {
        Self::with_stride(frames_per_window, frames_per_window, period_ns)
    }

    /// Windows of `frames_per_window` frames, one every `stride` frames (clamped to 1..=frames_per_window).
    pub fn with_stride(frames_per_window: usize, stride: usize, period_ns: u64) -> Self {
        let frames_per_window = frames_per_window.clamp(1, MAX_FRAMES_PER_WINDOW);
        Self {
            frames_per_window,
            stride: stride.clamp(1, frames_per_window),
            max_gap_ns: period_ns.saturating_mul(5) / 2,
            current: heapless::Vec::new(),
            next_id: 1,
            discarded: 0,
        }
    }

    /// Whether `frame` breaks the stream relative to the window in progress.
    pub fn breaks(&self, frame: &Frame) -> Option<Break> {
        let last = self.current.last()?;
        if frame.sequence <= last.sequence {
            Some(Break::SequenceReset)
        } else if frame.capture_mono_ns.saturating_sub(last.capture_mono_ns) > self.max_gap_ns {
            Some(Break::Gap)
        } else {
            None
        }
    }

    /// Adds a sampled frame; returns the window it completes, and the break it caused, if any.
    pub fn push(&mut self, frame: Frame) -> (Option<Window>, Option<Break>) {
        let brk = self.breaks(&frame);
        if brk.is_some() {
            self.current.clear();
            self.discarded += 1;
        }
        // Capacity is MAX_FRAMES_PER_WINDOW >= frames_per_window, and the window is emptied when full.
        let _ = self.current.push(frame);
        if self.current.len() < self.frames_per_window {
            return (None, brk);
        }
        let frames = if self.stride >= self.frames_per_window {
            std::mem::take(&mut self.current)
        } else {
            // The next window starts `stride` frames later and shares the rest of these (Arc'd images).
            let window = self.current.clone();
            self.current = self.current.iter().skip(self.stride).cloned().collect();
            window
        };
        let id = self.next_id;
        self.next_id += 1;
        (Some(Window { id, frames }), brk)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn frame(seq: u64, t_ms: u64) -> Frame {
        Frame {
            sequence: seq,
            capture_wall_ns: t_ms * MS,
            capture_mono_ns: t_ms * MS,
            tile: Arc::new(image::RgbImage::new(1, 1)),
            image: None,
            embedding: None,
        }
    }

    #[test]
    fn samples_at_the_rate_without_drift() {
        // 30 fps camera, 2 Hz sampling, frames 0..9967 ms: slots at 0, 500, …, 10000 ms (the last one 34 ms early,
        // inside the tolerance), so 21 frames, spaced ~500 ms.
        let mut gate = RateGate::new(2.0);
        let kept: Vec<u64> = (0..300u64).map(|i| i * 1000 / 30).filter(|t| gate.admit(t * MS)).collect();
        assert_eq!(kept.len(), 21, "{kept:?}");
        for w in kept.windows(2) {
            assert!((433..=567).contains(&(w[1] - w[0])), "{kept:?}");
        }
    }

    #[test]
    fn jittery_camera_at_the_sampling_rate_keeps_every_frame() {
        let mut gate = RateGate::new(10.0);
        let times = [0u64, 98, 203, 297, 401, 499, 602];
        assert!(times.iter().all(|t| gate.admit(t * MS)));
    }

    #[test]
    fn overlapping_windows_complete_every_stride_frames() {
        let seqs = |w: &Window| w.frames.iter().map(|f| f.sequence).collect::<Vec<_>>();
        let mut asm = WindowAssembler::with_stride(3, 1, 100 * MS);
        let windows: Vec<Window> = (0..6u64).filter_map(|i| asm.push(frame(i, i * 100)).0).collect();
        assert_eq!(windows.iter().map(seqs).collect::<Vec<_>>(), [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 5]]);
        assert_eq!(windows.iter().map(|w| w.id).collect::<Vec<_>>(), [1, 2, 3, 4]);
        let mut asm = WindowAssembler::with_stride(3, 2, 100 * MS);
        let windows: Vec<Window> = (0..7u64).filter_map(|i| asm.push(frame(i, i * 100)).0).collect();
        assert_eq!(windows.iter().map(seqs).collect::<Vec<_>>(), [[0, 1, 2], [2, 3, 4], [4, 5, 6]]);
        // A break throws away the overlap too: no window spans it.
        let mut asm = WindowAssembler::with_stride(3, 1, 100 * MS);
        (0..3u64).for_each(|i| {
            asm.push(frame(i, i * 100));
        });
        let (w, brk) = asm.push(frame(3, 900));
        assert!(w.is_none() && brk == Some(Break::Gap));
        let w: Vec<Window> = (4..6u64).filter_map(|i| asm.push(frame(i, 600 + i * 100)).0).collect();
        assert_eq!(w.iter().map(seqs).collect::<Vec<_>>(), [[3, 4, 5]]);
        // A stride beyond N is N: tumbling.
        let mut asm = WindowAssembler::with_stride(2, 9, 100 * MS);
        let w: Vec<Window> = (0..4u64).filter_map(|i| asm.push(frame(i, i * 100)).0).collect();
        assert_eq!(w.iter().map(seqs).collect::<Vec<_>>(), [[0, 1], [2, 3]]);
    }

    #[test]
    fn windows_of_n_and_breaks_discard() {
        let mut asm = WindowAssembler::new(3, 100 * MS);
        assert!(asm.push(frame(0, 0)).0.is_none());
        assert!(asm.push(frame(1, 100)).0.is_none());
        let (w, _) = asm.push(frame(2, 200));
        let w = w.expect("complete");
        assert_eq!(w.id, 1);
        assert_eq!(w.frames.iter().map(|f| f.sequence).collect::<Vec<_>>(), vec![0, 1, 2]);
        // gap: 300 ms > 250 ms
        asm.push(frame(3, 300));
        let (w, brk) = asm.push(frame(4, 600));
        assert!(w.is_none());
        assert_eq!(brk, Some(Break::Gap));
        // sequence reset (new bridge)
        let (_, brk) = asm.push(frame(0, 700));
        assert_eq!(brk, Some(Break::SequenceReset));
        assert_eq!(asm.discarded, 2);
        asm.push(frame(1, 800));
        let (w, _) = asm.push(frame(2, 900));
        assert_eq!(w.expect("complete").id, 2);
    }
}
