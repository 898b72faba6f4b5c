//! What every stage of a camera's pipeline shares: the items passed between stages, the counters, the state shared
//! with the other cameras, the fatal-error record and the one way a stage thread is started. It knows no stage: the
//! stages import it, and `pipeline` (the wiring) imports both.

use super::reload::IndexSlot;
use super::window::Window;
use anyhow::{Context, Result};
use failrag_ipc::Verdict;
use failrag_method::embedder::Embedder;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

/// A composed window on its way through the later stages.
pub(crate) struct Composed {
    pub(crate) window: Window,
    /// The window as a person (and the VLM) sees it: its frames' tiles.
    pub(crate) image: image::RgbImage,
    /// What the encoder sees instead, where the index composes the operation's windows of frame differences.
    pub(crate) encoded: Option<image::RgbImage>,
    pub(crate) compose_ms: f32,
}

impl Composed {
    /// The image the encoder embeds (and the capture store keeps, for teaching it again as it was seen).
    pub(crate) fn encoder_image(&self) -> &image::RgbImage {
        self.encoded.as_ref().unwrap_or(&self.image)
    }
}

pub(crate) struct Embedded {
    pub(crate) composed: Composed,
    pub(crate) embedding: Vec<f32>,
    pub(crate) embed_ms: f32,
}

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
    /// For the sampled frames (each is tiled): the time spent tiling them (and copying the full frame where it is
    /// kept), and the sum of each one's lag from its capture by the bridge to its tile being ready (the bridge's
    /// copy into shared memory, the notification, the tile).
    pub tile_ns: AtomicU64,
    pub capture_to_tile_ns: AtomicU64,
}

/// Counters of one camera pipeline.
#[derive(Debug, Default)]
pub struct PipelineCounters {
    pub intake: Arc<IntakeCounters>,
    pub windows: AtomicU64,
    pub windows_discarded: AtomicU64,
    pub verdicts: AtomicU64,
    pub stage_errors: AtomicU64,
    pub dropped_frames: Arc<AtomicU64>,
    pub dropped_windows: Arc<AtomicU64>,
    pub dropped_images: Arc<AtomicU64>,
    pub dropped_embeddings: Arc<AtomicU64>,
    pub dropped_verdicts: Arc<AtomicU64>,
    /// The last verdict published, in a few words (for systemd's STATUS line).
    pub last_verdict: std::sync::Mutex<String>,
    /// Which stage is on an item since when (the watchdog's view).
    pub stages: super::stage_clock::StageClocks,
}

/// Everything a pipeline shares with others.
pub struct Shared {
    pub embedder: Arc<dyn Embedder>,
    /// The frames of the cameras retrieved frame by frame go through this to the encoder, several per pass (config
    /// `embed_batch` > 1 and a model with batch plans); `None`: each frame embedder calls the encoder itself.
    pub frame_batcher: Option<Arc<super::frame_batcher::FrameBatcher>>,
    pub index: Arc<IndexSlot>,
    pub ipc: iceoryx2::config::Config,
    pub stop: Arc<AtomicBool>,
    /// Where a stage that cannot go on records why; `run` exits with it.
    pub fatal: Arc<Fatal>,
    /// The VLM host and its settings, when the config has a `[vlm]` section.
    pub vlm: Option<VlmShared>,
    /// The capture store's sink, when the config has a `[capture]` section.
    pub capture: Option<Arc<crate::operator::capture::CaptureSink>>,
    /// What the publisher records of each verdict for Prometheus, when the config has a `[metrics]` section.
    pub metrics: Option<Arc<super::metrics::VerdictMetrics>>,
}

/// The first fatal error of any stage. Recording one stops the agent, and `run` then exits with it, non-zero, so that
/// systemd sees a failure and restarts the service (a clean exit 0 would be taken as a deliberate stop).
pub struct Fatal {
    stop: Arc<AtomicBool>,
    first: std::sync::Mutex<Option<String>>,
}

impl Fatal {
    pub fn new(stop: Arc<AtomicBool>) -> Self {
        Self { stop, first: std::sync::Mutex::new(None) }
    }

    /// Logs `why`, keeps it if it is the first, and stops the agent.
    pub fn fail(&self, camera: &str, why: String) {
        tracing::error!(camera, "{why}; stopping the agent");
        if let Ok(mut first) = self.first.lock() {
            first.get_or_insert_with(|| format!("camera {camera}: {why}"));
        }
        self.stop.store(true, Ordering::Relaxed);
    }

    /// The first fatal error recorded, if any.
    pub fn first(&self) -> Option<String> {
        self.first.lock().ok().and_then(|f| f.clone())
    }
}

/// What every camera's VLM stage shares.
#[derive(Clone)]
pub struct VlmShared {
    pub host: Arc<failrag_vlm::host::VlmHost>,
    pub config: failrag_method::config::VlmConfig,
}

/// `first` and whatever is already queued behind it in `queue`, up to `most` items in all; never waits for more.
pub(crate) fn with_queued<T>(first: T, queue: &crossbeam_channel::Receiver<T>, most: usize) -> Vec<T> {
    let mut items = vec![first];
    while items.len() < most {
        match queue.try_recv() {
            Ok(item) => items.push(item),
            Err(_) => break,
        }
    }
    items
}

/// Starts one stage thread. A panic in it (a bug: input errors are handled where they occur) is a fatal error of the
/// agent, never a silently missing stage.
pub(crate) fn spawn(
    name: &'static str,
    camera: &str,
    fatal: &Arc<Fatal>,
    f: impl FnOnce() + Send + 'static,
) -> Result<(&'static str, JoinHandle<()>)> {
    let (fatal, cam) = (Arc::clone(fatal), camera.to_string());
    let handle = std::thread::Builder::new()
        .name(format!("{name}-{camera}"))
        .spawn(move || {
            if std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).is_err() {
                fatal.fail(&cam, format!("the {name} stage panicked"));
            }
        })
        .with_context(|| format!("spawning the {name} thread"))?;
    Ok((name, handle))
}

pub(crate) fn ms_since(t: Instant) -> f32 {
    t.elapsed().as_secs_f32() * 1000.0
}

/// A verdict on its way to the publisher, with the capture time of its window's last frame (total latency runs from
/// there to the publish call).
pub(crate) type Outgoing = (Verdict, u64);

pub(crate) type Stage = (&'static str, JoinHandle<()>);

/// A revision 1 of window `window_id` of camera `cell1`, retrieval-only and normal, for the stages' tests.
#[cfg(test)]
pub(crate) fn test_verdict(window_id: u64) -> Verdict {
    Verdict {
        schema_version: failrag_ipc::verdict::VERDICT_SCHEMA_VERSION,
        window_id,
        camera: "cell1".into(),
        operation: "pick_place".into(),
        revision: 1,
        mode: failrag_ipc::Mode::RetrievalOnly,
        overall_status: failrag_ipc::Status::Normal,
        objects: Default::default(),
        references: vec![],
        window: Default::default(),
        latency: Default::default(),
        model: Default::default(),
        index: Default::default(),
        is_final: true,
        retrieval: None,
        vlm: None,
    }
}
