//! Frame intake: subscribes to `failrag/<camera>/frames`, validates each frame, applies the view planner's rate
//! gate on the header, and copies only sampled frames out of shared memory (then releases the sample at once).

use crate::channel::DropOldestSender;
use crate::planner::{Frame, RateGate};
use anyhow::Result;
use failrag_ipc::{limits, names, services, FrameError};
use iceoryx2::config::Config;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Frame counters of one camera, readable from any thread.
#[derive(Debug, Default)]
pub struct IntakeCounters {
    pub received: AtomicU64,
    pub sampled: AtomicU64,
    /// Header disagrees with itself or its payload.
    pub rejected_invalid: AtomicU64,
    /// Header names another camera.
    pub rejected_camera: AtomicU64,
    pub receive_errors: AtomicU64,
    /// CLOCK_MONOTONIC ns of the intake loop's last turn (at least every 100 ms while it runs).
    pub heartbeat_mono_ns: AtomicU64,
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
                    log_rejection(camera, header.sequence, &e);
                    continue;
                }
            };
            if let Err(e) = header.check_times(failrag_ipc::clock::monotonic_ns()) {
                counters.rejected_invalid.fetch_add(1, Ordering::Relaxed);
                log_rejection(camera, header.sequence, &e);
                continue;
            }
            if header.camera_id.as_str() != Some(camera) {
                counters.rejected_camera.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(camera, header_camera = %header.camera_id.to_string_lossy(), "frame names another camera; rejected");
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
            let Some(image) = copy_frame(payload, geometry.width, geometry.height, geometry.stride) else {
                counters.rejected_invalid.fetch_add(1, Ordering::Relaxed);
                continue;
            };
            drop(sample);
            counters.sampled.fetch_add(1, Ordering::Relaxed);
            out.send(Frame {
                sequence: header.sequence,
                capture_wall_ns: header.capture_wall_ns,
                capture_mono_ns: header.capture_mono_ns,
                image: Arc::new(image),
                embedding: None,
                tile: None,
            });
        }
    }
    Ok(())
}

fn log_rejection(camera: &str, sequence: u64, e: &FrameError) {
    tracing::warn!(camera, sequence, error = %e, "{}", failrag_process::log_events::FRAME_REJECTED);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn copies_padded_rows_tightly() {
        // 2x2 RGB with 2 bytes of row padding
        let payload = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0];
        let img = copy_frame(&payload, 2, 2, 8).expect("fits");
        assert_eq!(img.as_raw(), &vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
        assert!(copy_frame(&payload[..10], 2, 2, 8).is_none());
    }
}
