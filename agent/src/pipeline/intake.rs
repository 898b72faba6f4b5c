//! Frame intake: subscribes to `failrag/<camera>/frames`, validates each frame, applies the view planner's rate
//! gate on the header, and scales each sampled frame to its tile straight from the shared-memory sample (then
//! releases the sample). The full-size frame is copied out only when the camera needs it (frame-by-frame
//! retrieval, capture): a window otherwise holds only its tiles, and a 4K frame is never copied.

use super::stage::{spawn, IntakeCounters, PipelineCounters, Shared, Stage};
use super::window::{Frame, RateGate};
use anyhow::Result;
use failrag_index::CompositionSettings;
use failrag_ipc::{limits, names, services, FrameError};
use failrag_method::channel::DropOldestSender;
use iceoryx2::config::Config;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// What the intake makes of each sampled frame before it releases the shared-memory sample.
#[derive(Debug, Clone)]
pub struct Preparation {
    /// The camera's composite layout, whose tile size every frame is scaled to.
    pub composition: CompositionSettings,
    /// Keep a copy of the full-size frame as well (frame-by-frame retrieval embeds it; the capture stores it).
    pub keep_frame: bool,
    /// The region of interest the tile is made of (the kept frame stays whole).
    pub region: Option<failrag_index::Region>,
}

impl Preparation {
    /// The tile of a validated RGB8 payload, and the full-size frame if it is to be kept; `None` if the payload
    /// does not hold the rows its geometry says.
    fn prepare(&self, payload: &[u8], width: u32, height: u32, stride: u32) -> Option<Prepared> {
        use failrag_method::compose::{crop, crop_rgb8, tile};
        let tight = stride as usize == width as usize * 3;
        if let (Some(region), false) = (&self.region, self.keep_frame) {
            // Only the region is copied out of shared memory.
            let cropped = crop_rgb8(payload, width, height, stride, region)?;
            return Some(Prepared { tile: tile(&cropped, &self.composition), image: None });
        }
        if tight && !self.keep_frame {
            let pixels = payload.get(..width as usize * height as usize * 3)?;
            let tile = failrag_method::compose::tile_rgb8(pixels, width, height, &self.composition)?;
            return Some(Prepared { tile, image: None });
        }
        // Padded rows (no bridge of ours writes them) or a frame to keep: one tight copy, tiled from there.
        let image = copy_frame(payload, width, height, stride)?;
        let tile = match &self.region {
            Some(region) => tile(&crop(&image, region), &self.composition),
            None => tile(&image, &self.composition),
        };
        Some(Prepared { tile, image: self.keep_frame.then_some(image) })
    }
}

struct Prepared {
    tile: image::RgbImage,
    image: Option<image::RgbImage>,
}

/// Copies a validated RGB8 payload into a tightly packed image.
fn copy_frame(payload: &[u8], width: u32, height: u32, stride: u32) -> Option<image::RgbImage> {
    let row = width as usize * 3;
    if stride as usize == row {
        return image::RgbImage::from_raw(width, height, payload.to_vec());
    }
    let mut data = Vec::with_capacity(row * height as usize);
    for y in 0..height as usize {
        data.extend_from_slice(payload.get(y * stride as usize..y * stride as usize + row)?);
    }
    image::RgbImage::from_raw(width, height, data)
}

/// Runs until `stop` is set. Must be called on its own thread (iceoryx2 `ipc::Service` ports are not `Send`).
pub fn run(
    camera: &str,
    config: &Config,
    rate_hz: f32,
    preparation: &Preparation,
    out: DropOldestSender<Frame>,
    stop: Arc<AtomicBool>,
    counters: Arc<IntakeCounters>,
) -> Result<()> {
    let node = services::create_node(config, &format!("failrag-agent-intake-{camera}"))?;
    let service = services::frame_service(&node, camera)?;
    let events = services::event_service(&node, &names::frame_service(camera), limits::FRAME_MAX_NODES)?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(limits::FRAME_SUBSCRIBER_BUFFER)
        .create()
        .map_err(|e| anyhow::anyhow!("frame subscriber for {camera}: {e:?}"))?;
    let listener = events.listener_builder().create().map_err(|e| anyhow::anyhow!("frame listener: {e:?}"))?;
    let mut gate = RateGate::new(rate_hz);
    let mut last_sequence: Option<u64> = None;
    // A broken or hostile producer can send thousands of bad frames a second: each is counted, but for each kind of
    // fault a line is logged only for the first and then once per interval, with how many were not logged, so
    // journald keeps up and a new kind of fault is still seen at once.
    let mut invalid_logs: HashMap<std::mem::Discriminant<FrameError>, RejectionLog> = HashMap::new();
    let mut camera_log = RejectionLog::default();
    tracing::info!(camera, service = %names::frame_service(camera), rate_hz, "subscribed to frames");

    while !stop.load(Ordering::Relaxed) {
        counters.heartbeat_mono_ns.store(failrag_ipc::clock::monotonic_ns(), Ordering::Relaxed);
        // Wake on the bridge's notification; the timeout only bounds how late a stop request is noticed.
        if let Err(e) = listener.timed_wait(|_| {}, Duration::from_millis(100)) {
            tracing::warn!(error = ?e, "frame listener wait failed");
            std::thread::sleep(Duration::from_millis(100));
        }
        loop {
            let sample = match subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    counters.receive_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(error = ?e, "frame receive failed");
                    break;
                }
            };
            counters.received.fetch_add(1, Ordering::Relaxed);
            let header = *sample.user_header();
            let payload = sample.payload();
            let geometry = match header.validate(payload.len()) {
                Ok(g) => g,
                Err(e) => {
                    counters.rejected_invalid.fetch_add(1, Ordering::Relaxed);
                    let log = invalid_logs.entry(std::mem::discriminant(&e)).or_default();
                    if let Some(suppressed) = log.admit(failrag_ipc::clock::monotonic_ns()) {
                        log_rejection(camera, header.sequence, &e, suppressed);
                    }
                    continue;
                }
            };
            if let Err(e) = header.check_times(failrag_ipc::clock::monotonic_ns()) {
                counters.rejected_invalid.fetch_add(1, Ordering::Relaxed);
                let log = invalid_logs.entry(std::mem::discriminant(&e)).or_default();
                if let Some(suppressed) = log.admit(failrag_ipc::clock::monotonic_ns()) {
                    log_rejection(camera, header.sequence, &e, suppressed);
                }
                continue;
            }
            if header.camera_id.as_str() != Some(camera) {
                counters.rejected_camera.fetch_add(1, Ordering::Relaxed);
                if let Some(suppressed) = camera_log.admit(failrag_ipc::clock::monotonic_ns()) {
                    tracing::warn!(camera, header_camera = %header.camera_id.to_string_lossy(), suppressed,
                        "frame names another camera; rejected");
                }
                continue;
            }
            // A new bridge process restarts its sequence: restart the sampling schedule with it.
            if last_sequence.is_some_and(|s| header.sequence <= s) {
                gate.reset();
            }
            last_sequence = Some(header.sequence);
            if !gate.admit(header.capture_mono_ns) {
                continue;
            }
            let started_ns = failrag_ipc::clock::monotonic_ns();
            let Some(prepared) = preparation.prepare(payload, geometry.width, geometry.height, geometry.stride) else {
                counters.rejected_invalid.fetch_add(1, Ordering::Relaxed);
                continue;
            };
            drop(sample);
            let now = failrag_ipc::clock::monotonic_ns();
            counters.tile_ns.fetch_add(now.saturating_sub(started_ns), Ordering::Relaxed);
            counters.capture_to_tile_ns.fetch_add(now.saturating_sub(header.capture_mono_ns), Ordering::Relaxed);
            counters.sampled.fetch_add(1, Ordering::Relaxed);
            out.send(Frame {
                sequence: header.sequence,
                capture_wall_ns: header.capture_wall_ns,
                capture_mono_ns: header.capture_mono_ns,
                tile: Arc::new(prepared.tile),
                image: prepared.image.map(Arc::new),
                embedding: None,
            });
        }
    }
    Ok(())
}

fn log_rejection(camera: &str, sequence: u64, e: &FrameError, suppressed: u64) {
    tracing::warn!(camera, sequence, error = %e, suppressed, "{}", failrag_process::log_events::FRAME_REJECTED);
}

/// How often one kind of rejected frame may be logged: the first at once, then one line per interval.
const REJECTION_LOG_INTERVAL_NS: u64 = 10_000_000_000;

/// The rate limit of one kind of rejection's log lines.
#[derive(Debug, Default)]
struct RejectionLog {
    /// CLOCK_MONOTONIC ns of the last line logged (`None`: none yet).
    last_ns: Option<u64>,
    /// Rejections since that line that were not logged.
    suppressed: u64,
}

impl RejectionLog {
    /// Whether this rejection, at `now_ns`, gets a line; if so, how many were not logged since the last one.
    fn admit(&mut self, now_ns: u64) -> Option<u64> {
        match self.last_ns {
            Some(last) if now_ns.saturating_sub(last) < REJECTION_LOG_INTERVAL_NS => {
                self.suppressed += 1;
                None
            }
            _ => {
                self.last_ns = Some(now_ns);
                Some(std::mem::take(&mut self.suppressed))
            }
        }
    }
}

/// Stage 1: frames out of shared memory, sampled at the camera's rate and tiled there. A failure stops the agent.
pub(super) fn spawn_intake(
    camera: &str,
    rate_hz: f32,
    preparation: Preparation,
    shared: &Shared,
    counters: &Arc<PipelineCounters>,
    frames_tx: DropOldestSender<Frame>,
) -> anyhow::Result<Stage> {
    let (cam, ipc, stop, c) = (camera.to_string(), shared.ipc.clone(), Arc::clone(&shared.stop), Arc::clone(counters));
    let fatal = Arc::clone(&shared.fatal);
    spawn("intake", camera, &shared.fatal, move || {
        if let Err(e) = run(&cam, &ipc, rate_hz, &preparation, frames_tx, Arc::clone(&stop), Arc::clone(&c.intake)) {
            fatal.fail(&cam, format!("frame intake failed: {e:#}"));
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A flood of bad frames gets its first line at once and then one per interval, each saying how many went
    /// unlogged; a rejection after a quiet interval is logged at once.
    #[test]
    fn rejections_are_logged_first_then_once_per_interval() {
        let mut log = RejectionLog::default();
        let t0 = 5 * REJECTION_LOG_INTERVAL_NS;
        assert_eq!(log.admit(t0), Some(0));
        let logged = (1..=1000u64).filter_map(|i| log.admit(t0 + i * 1_000_000)).count();
        assert_eq!(logged, 0, "1000 rejections in one second: no line after the first");
        assert_eq!(log.admit(t0 + REJECTION_LOG_INTERVAL_NS), Some(1000));
        assert_eq!(log.admit(t0 + REJECTION_LOG_INTERVAL_NS + 1), None);
        assert_eq!(log.admit(t0 + 5 * REJECTION_LOG_INTERVAL_NS), Some(1));
    }

    #[test]
    fn copies_padded_rows_tightly() {
        // 2x2 RGB with 2 bytes of row padding
        let payload = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0];
        let img = copy_frame(&payload, 2, 2, 8).expect("fits");
        assert_eq!(img.as_raw(), &vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
        assert!(copy_frame(&payload[..10], 2, 2, 8).is_none());
    }

    /// A frame tiled in place, tiled from its copy, and tiled from padded rows: the same tile, which is the tile the
    /// index builder's `compose` makes of the decoded frame; the full frame is kept only when asked for.
    #[test]
    fn tiles_in_place_as_from_a_copy_and_keeps_the_frame_only_when_asked() {
        let (w, h) = (97u32, 61u32);
        let frame = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 5 % 256) as u8, (y * 3 % 256) as u8, 77]));
        let composition = failrag_method::compose::plan_composition(5, w, h, 64);
        let expected = failrag_method::compose::tile(&frame, &composition);
        let tight = Preparation { composition: composition.clone(), keep_frame: false, region: None };
        let keeping = Preparation { composition: composition.clone(), keep_frame: true, region: None };

        let in_place = tight.prepare(frame.as_raw(), w, h, w * 3).expect("tight");
        assert!(in_place.tile == expected && in_place.image.is_none());
        let kept = keeping.prepare(frame.as_raw(), w, h, w * 3).expect("kept");
        assert!(kept.tile == expected && kept.image.as_ref() == Some(&frame));

        let stride = w * 3 + 5;
        let mut padded = vec![0xAB; (stride * h) as usize];
        for y in 0..h as usize {
            padded[y * stride as usize..][..w as usize * 3]
                .copy_from_slice(&frame.as_raw()[y * w as usize * 3..][..w as usize * 3]);
        }
        let from_padded = tight.prepare(&padded, w, h, stride).expect("padded");
        assert!(from_padded.tile == expected && from_padded.image.is_none());
        // A payload short of its rows is refused, not read past.
        assert!(tight.prepare(&frame.as_raw()[..100], w, h, w * 3).is_none());
        assert!(keeping.prepare(&padded[..200], w, h, stride).is_none());

        // With a region of interest the tile is the tile of the cropped frame — the index builder's crop, then its
        // tile — from shared memory or from padded rows; a kept frame stays whole (the capture store shows the region
        // on it).
        let region = failrag_index::Region { x: 0.1, y: 0.2, width: 0.5, height: 0.6 };
        let expected = failrag_method::compose::tile(&failrag_method::compose::crop(&frame, &region), &composition);
        assert!(expected != tight.prepare(frame.as_raw(), w, h, w * 3).expect("tight").tile, "the region changes it");
        for keep_frame in [false, true] {
            let cropping = Preparation { composition: composition.clone(), keep_frame, region: Some(region) };
            let p = cropping.prepare(frame.as_raw(), w, h, w * 3).expect("tight");
            assert!(p.tile == expected, "keep_frame {keep_frame}");
            assert_eq!(p.image.as_ref(), keep_frame.then_some(&frame));
            assert!(cropping.prepare(&padded, w, h, stride).expect("padded").tile == expected);
            assert!(cropping.prepare(&padded[..200], w, h, stride).is_none(), "rows missing");
        }
    }
}
