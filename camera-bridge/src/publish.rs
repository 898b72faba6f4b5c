//! The publish loop: paces a source to the target frame rate and publishes each frame zero-copy.

use crate::source::{FrameSource, Next};
use anyhow::Result;
use failrag_ipc::{clock, event, limits, services, FixedStr, FrameGeometry, FrameHeader};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How the bridge publishes.
#[derive(Debug, Clone)]
pub struct PublishOptions {
    pub camera: String,
    pub fps: f64,
    /// Stop after this many frames.
    pub max_frames: Option<u64>,
    /// Before the first frame, wait up to this long until a subscriber (the agent) is connected, so a replay is not
    /// lost to a consumer that is still starting.
    pub wait_for_subscriber: Option<Duration>,
    pub ipc_prefix: Option<String>,
    /// How often counters are logged.
    pub stats_every: Duration,
}

/// What the loop did.
#[derive(Debug, Default, Clone)]
pub struct Counters {
    pub published: u64,
    pub skipped_by_source: u64,
    /// `send` reached no subscriber (nobody listening yet).
    pub unheard: u64,
    pub send_errors: u64,
}

/// Sleeps until `deadline` in slices, returning early (false) when `stop` is set.
fn sleep_until(deadline: Instant, stop: &AtomicBool) -> bool {
    loop {
        // The publish loop is alive while it paces: that is what the systemd watchdog vouches for.
        crate::process::sd_notify::watchdog_ping();
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        let now = Instant::now();
        if now >= deadline {
            return true;
        }
        std::thread::sleep((deadline - now).min(Duration::from_millis(50)));
    }
}

/// Publishes frames from `source` until it ends, `max_frames` is reached or `stop` is set.
pub fn run(source: &mut dyn FrameSource, opts: &PublishOptions, stop: &AtomicBool) -> Result<Counters> {
    failrag_ipc::names::validate_camera_id(&opts.camera).map_err(anyhow::Error::msg)?;
    anyhow::ensure!(opts.fps.is_finite() && opts.fps > 0.0 && opts.fps <= 240.0, "--fps must be in (0, 240], got {}", opts.fps);
    let camera_id = FixedStr::<32>::new(&opts.camera).map_err(|e| anyhow::anyhow!("camera id: {e}"))?;
    let mut counters = Counters::default();

    let mut frame = match source.next()? {
        Next::Frame(f) => f,
        Next::End => anyhow::bail!("source {} yielded no frame", source.describe()),
    };
    let geometry = FrameGeometry::rgb8(frame.width(), frame.height());
    let frame_bytes = geometry.payload_len();

    let config = services::ipc_config(opts.ipc_prefix.as_deref())?;
    let node = services::create_node(&config, &format!("failrag-camera-bridge-{}", opts.camera))?;
    let service = services::frame_service(&node, &opts.camera)?;
    let events = services::event_service(&node, &failrag_ipc::names::frame_service(&opts.camera), limits::FRAME_MAX_NODES)?;
    let publisher = services::frame_publisher(&service, frame_bytes)?;
    let notifier = events.notifier_builder().create().map_err(|e| anyhow::anyhow!("frame notifier: {e:?}"))?;
    // Connect to subscribers that already exist, so the first frame reaches them.
    publisher.update_connections().map_err(|e| anyhow::anyhow!("update_connections: {e:?}"))?;

    tracing::info!(
        camera = %opts.camera,
        source = %source.describe(),
        width = geometry.width,
        height = geometry.height,
        fps = opts.fps,
        shm_budget_bytes = limits::frame_segment_bytes(frame_bytes),
        shm_budget_frames = limits::frame_segment_samples(),
        service = %failrag_ipc::names::frame_service(&opts.camera),
        "publishing frames"
    );

    if let Some(limit) = opts.wait_for_subscriber {
        let until = Instant::now() + limit;
        while service.dynamic_config().number_of_subscribers() == 0 && Instant::now() < until {
            if stop.load(Ordering::Relaxed) {
                return Ok(counters);
            }
            crate::process::sd_notify::watchdog_ping();
            std::thread::sleep(Duration::from_millis(20));
        }
        let n = service.dynamic_config().number_of_subscribers();
        if n == 0 {
            tracing::warn!(waited_s = limit.as_secs_f32(), "no subscriber connected; publishing anyway");
        }
        publisher.update_connections().map_err(|e| anyhow::anyhow!("update_connections: {e:?}"))?;
    }

    crate::process::sd_notify::notify(&format!("READY=1\nSTATUS=publishing {} at {} fps", opts.camera, opts.fps));
    let period = Duration::from_secs_f64(1.0 / opts.fps);
    let start = Instant::now();
    let mut last_stats = Instant::now();
    let mut sequence: u64 = 0;
    loop {
        // Pace on an absolute schedule, so per-frame work does not make the rate drift.
        let deadline = start + period.mul_f64(sequence as f64);
        if !sleep_until(deadline, stop) {
            break;
        }
        let header = FrameHeader::new(camera_id, sequence, geometry, clock::wall_ns(), clock::monotonic_ns());
        match publisher.loan_slice_uninit(frame_bytes) {
            Ok(mut sample) => {
                *sample.user_header_mut() = header;
                let sample = sample.write_from_slice(frame.as_raw());
                match sample.send() {
                    Ok(0) => counters.unheard += 1,
                    Ok(_) => {}
                    Err(e) => {
                        counters.send_errors += 1;
                        tracing::warn!(error = ?e, sequence, "frame send failed");
                    }
                }
                if let Err(e) = notifier.notify_with_custom_event_id(EventId::new(event::FRAME)) {
                    tracing::warn!(error = ?e, "frame notify failed");
                }
                counters.published += 1;
            }
            Err(e) => {
                counters.send_errors += 1;
                tracing::warn!(error = ?e, sequence, "frame loan failed");
            }
        }
        sequence += 1;
        if last_stats.elapsed() >= opts.stats_every {
            last_stats = Instant::now();
            tracing::info!(published = counters.published, unheard = counters.unheard, skipped = source.skipped(),
                send_errors = counters.send_errors, "bridge counters");
        }
        if opts.max_frames.is_some_and(|m| sequence >= m) {
            break;
        }
        frame = match source.next()? {
            Next::Frame(f) => f,
            Next::End => break,
        };
        if frame.dimensions() != (geometry.width, geometry.height) {
            anyhow::bail!("source changed frame size to {:?}", frame.dimensions());
        }
    }
    counters.skipped_by_source = source.skipped();
    drop(notifier);
    drop(publisher);
    node.try_cleanup_dead_nodes();
    Ok(counters)
}
