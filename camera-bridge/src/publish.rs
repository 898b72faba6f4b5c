//! The publish loop: paces a source to the target frame rate and publishes each frame zero-copy.

use crate::source::{FrameSource, Next};
use anyhow::Result;
use failrag_ipc::{clock, event, limits, services, FixedStr, FrameGeometry, FrameHeader};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use std::path::Path;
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
    /// Where the loop leaves a copy of its counters after every frame, for the metrics endpoint (`--metrics`).
    pub shared_counters: Option<std::sync::Arc<std::sync::Mutex<Counters>>>,
}

/// What the loop did.
#[derive(Debug, Default, Clone)]
pub struct Counters {
    /// Frames the source delivered.
    pub received: u64,
    pub published: u64,
    /// Live frames dropped to hold the target rate.
    pub dropped_rate: u64,
    /// Live frames the source dropped because the loop was busy (see [`FrameSource::dropped`]).
    pub dropped_backlog: u64,
    pub reconnects: u64,
    pub skipped_by_source: u64,
    /// `send` reached no subscriber (nobody listening yet).
    pub unheard: u64,
    pub send_errors: u64,
    /// Wall clock (ns since the epoch) of the last frame published; 0 before the first.
    pub last_published_wall_ns: u64,
}

/// Sleeps until `deadline` in slices, returning early (false) when `stop` is set.
fn sleep_until(deadline: Instant, stop: &AtomicBool) -> bool {
    loop {
        // The publish loop is alive while it paces: that is what the systemd watchdog vouches for.
        failrag_process::sd_notify::watchdog_ping();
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

/// When a frame was captured, as the header carries it.
#[derive(Debug, Clone, Copy)]
struct Captured {
    at: Instant,
    wall_ns: u64,
    mono_ns: u64,
}

impl Captured {
    fn now() -> Self {
        Self { at: Instant::now(), wall_ns: clock::wall_ns(), mono_ns: clock::monotonic_ns() }
    }
}

/// Loans, fills, sends and announces one frame.
fn publish_one(
    publisher: &iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>,
    notifier: &iceoryx2::port::notifier::Notifier<ipc::Service>,
    header: FrameHeader,
    geometry: FrameGeometry,
    frame: &crate::source::Frame,
    counters: &mut Counters,
) {
    let sequence = header.sequence;
    match publisher.loan_slice_uninit(geometry.payload_len()) {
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
            counters.last_published_wall_ns = clock::wall_ns();
        }
        Err(e) => {
            counters.send_errors += 1;
            tracing::warn!(error = ?e, sequence, "frame loan failed");
        }
    }
}

/// Refuses to start when the shared-memory filesystem cannot hold the frame publisher's segment: iceoryx2 maps the
/// segment sparsely, so a `/dev/shm` that is too small would not fail at creation but with SIGBUS at the first
/// frame that touches a missing page — hours later, in the middle of a shift.
pub fn check_shm_budget(dir: &Path, budget: usize, width: u32, height: u32) -> Result<()> {
    let free = free_bytes(dir)?;
    // iceoryx2's management segments and the verdict services need a little more than the frames.
    let need = budget as u64 + (budget as u64) / 10 + (4 << 20);
    if free < need {
        anyhow::bail!(
            "{} has {:.1} MB free; frames of {width}x{height} need {:.1} MB of shared memory ({} frames in flight): \
             enlarge it (e.g. `mount -o remount,size=512M /dev/shm`, or `--shm-size` for a container) or publish a \
             smaller frame with --resize-width",
            dir.display(),
            free as f64 / 1e6,
            need as f64 / 1e6,
            limits::frame_segment_samples()
        );
    }
    Ok(())
}

/// Free bytes of the filesystem holding `dir`.
pub fn free_bytes(dir: &Path) -> Result<u64> {
    let st = rustix::fs::statvfs(dir).map_err(|e| anyhow::anyhow!("statvfs {}: {e}", dir.display()))?;
    Ok(st.f_bavail.saturating_mul(st.f_frsize))
}

/// Publishes frames from `source` until it ends, `max_frames` is reached or `stop` is set.
pub fn run(source: &mut dyn FrameSource, opts: &PublishOptions, stop: &AtomicBool) -> Result<Counters> {
    failrag_ipc::names::validate_camera_id(&opts.camera)?;
    anyhow::ensure!(
        opts.fps.is_finite() && opts.fps > 0.0 && opts.fps <= 240.0,
        "--fps must be in (0, 240], got {}",
        opts.fps
    );
    let camera_id = FixedStr::<32>::new(&opts.camera).map_err(|e| anyhow::anyhow!("camera id: {e}"))?;
    let mut counters = Counters::default();

    let mut frame = match source.next()? {
        Next::Frame(f) => f,
        Next::End => anyhow::bail!("source {} yielded no frame", source.describe()),
    };
    // A live frame is stamped when it arrives, not when it is published: the first one waits for the setup below,
    // and stamping it late would put it closer to the second than one period, so a rate gate (ours below, the
    // agent's) would drop the second.
    let mut arrived = Captured::now();
    let geometry = FrameGeometry::rgb8(frame.width(), frame.height());
    let frame_bytes = geometry.payload_len();

    counters.received += 1;
    let budget = limits::frame_segment_bytes(frame_bytes);
    check_shm_budget(Path::new("/dev/shm"), budget, geometry.width, geometry.height)?;
    let config = services::ipc_config(opts.ipc_prefix.as_deref())?;
    let node = services::create_node(&config, &format!("failrag-camera-bridge-{}", opts.camera))?;
    let service = services::frame_service(&node, &opts.camera)?;
    let events =
        services::event_service(&node, &failrag_ipc::names::frame_service(&opts.camera), limits::FRAME_MAX_NODES)?;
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
        shm_budget_bytes = budget,
        shm_budget_frames = limits::frame_segment_samples(),
        service = %failrag_ipc::names::frame_service(&opts.camera),
        "{}",
        failrag_process::log_events::PUBLISHING_FRAMES
    );

    if let Some(limit) = opts.wait_for_subscriber {
        let until = Instant::now() + limit;
        while service.dynamic_config().number_of_subscribers() == 0 && Instant::now() < until {
            if stop.load(Ordering::Relaxed) {
                return Ok(counters);
            }
            failrag_process::sd_notify::watchdog_ping();
            std::thread::sleep(Duration::from_millis(20));
        }
        let n = service.dynamic_config().number_of_subscribers();
        if n == 0 {
            tracing::warn!(waited_s = limit.as_secs_f32(), "no subscriber connected; publishing anyway");
        }
        publisher.update_connections().map_err(|e| anyhow::anyhow!("update_connections: {e:?}"))?;
    }

    failrag_process::sd_notify::ready(&format!("publishing {} at {} fps", opts.camera, opts.fps));
    let period = Duration::from_secs_f64(1.0 / opts.fps);
    let live = source.is_live();
    let header = |sequence, c: Captured| FrameHeader::new(camera_id, sequence, geometry, c.wall_ns, c.mono_ns);
    let start = Instant::now();
    let mut next_due = arrived.at;
    let mut last_stats = Instant::now();
    let mut sequence: u64 = 0;
    loop {
        if live {
            // A live source sets its own pace: publish the first frame at or after each due time, drop the others.
            // Never duplicate a frame to fill a gap.
            failrag_process::sd_notify::watchdog_ping();
            if stop.load(Ordering::Relaxed) {
                break;
            }
            let now = arrived.at;
            // A quarter period of tolerance absorbs the source's jitter: at equal rates in and out, a frame that
            // comes a few ms early is not dropped. The schedule advances by whole periods, so the mean rate holds.
            if now + period / 4 < next_due {
                counters.dropped_rate += 1;
            } else {
                next_due += period;
                if next_due + period / 4 <= now {
                    // Behind by more than a period (the stream stalled): restart the schedule instead of bursting.
                    next_due = now + period;
                }
                publish_one(&publisher, &notifier, header(sequence, arrived), geometry, &frame, &mut counters);
                sequence += 1;
            }
        } else {
            // Pace a replay on an absolute schedule, so per-frame work does not make the rate drift.
            let deadline = start + period.mul_f64(sequence as f64);
            if !sleep_until(deadline, stop) {
                break;
            }
            // A replayed frame is captured when its slot comes.
            publish_one(&publisher, &notifier, header(sequence, Captured::now()), geometry, &frame, &mut counters);
            sequence += 1;
        }
        if last_stats.elapsed() >= opts.stats_every {
            last_stats = Instant::now();
            counters.reconnects = source.reconnects();
            counters.dropped_backlog = source.dropped();
            tracing::info!(camera = %opts.camera, received = counters.received, published = counters.published,
                dropped_rate = counters.dropped_rate, dropped_backlog = counters.dropped_backlog,
                reconnects = counters.reconnects, unheard = counters.unheard, skipped = source.skipped(),
                send_errors = counters.send_errors, "{}", failrag_process::log_events::BRIDGE_COUNTERS);
            failrag_process::sd_notify::status(&format!(
                "{}: {}x{} at {} fps; {} published, {} dropped, {} reconnects",
                opts.camera,
                geometry.width,
                geometry.height,
                opts.fps,
                counters.published,
                counters.dropped_rate + counters.dropped_backlog,
                counters.reconnects
            ));
        }
        if let Some(shared) = &opts.shared_counters {
            counters.reconnects = source.reconnects();
            counters.dropped_backlog = source.dropped();
            counters.skipped_by_source = source.skipped();
            if let Ok(mut copy) = shared.lock() {
                copy.clone_from(&counters);
            }
        }
        if opts.max_frames.is_some_and(|m| sequence >= m) {
            break;
        }
        frame = match source.next()? {
            Next::Frame(f) => f,
            Next::End => break,
        };
        arrived = Captured::now();
        counters.received += 1;
        if frame.dimensions() != (geometry.width, geometry.height) {
            anyhow::bail!("source changed frame size to {:?}", frame.dimensions());
        }
    }
    counters.reconnects = source.reconnects();
    counters.dropped_backlog = source.dropped();
    counters.skipped_by_source = source.skipped();
    drop(notifier);
    drop(publisher);
    node.try_cleanup_dead_nodes();
    Ok(counters)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shm_budget_is_checked_against_free_space() {
        let free = free_bytes(Path::new("/dev/shm")).expect("statvfs /dev/shm");
        assert!(free > 0);
        let full_hd = limits::frame_segment_bytes(1920 * 1080 * 3);
        assert!(check_shm_budget(Path::new("/dev/shm"), 1024, 16, 16).is_ok());
        let err = check_shm_budget(Path::new("/dev/shm"), free as usize * 2, 1920, 1080).expect_err("too small");
        let text = format!("{err}");
        assert!(
            text.contains("/dev/shm has") && text.contains("1920x1080") && text.contains("--resize-width"),
            "{text}"
        );
        assert!(full_hd < 50_000_000);
        assert!(free_bytes(Path::new("/nonexistent/dir")).is_err());
    }
}
