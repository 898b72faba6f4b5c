//! One camera's pipeline: six threads joined by drop-oldest channels.
//!
//! ```text
//! intake ─frames→ planner ─windows→ compositor ─images→ embedder ─embeddings→ retriever ─verdicts→ publisher
//! ```
//!
//! Shutdown flows downstream: when `stop` is set the intake returns, dropping its sender; each later stage drains
//! what it holds, then returns when its input closes. Windows already in flight are finished and published.

use crate::channel::drop_oldest;
use crate::compose::compose;
use crate::config::CameraConfig;
use crate::embed::Embedder;
use crate::intake::{self, IntakeCounters};
use crate::planner::{Frame, Window, WindowAssembler};
use crate::publish::VerdictPublisher;
use crate::reload::IndexSlot;
use crate::retrieve::{nearest_ground_truth, retrieve};
use crate::template::overall_status;
use anyhow::{bail, Context, Result};
use failrag_index::{CompositionSettings, Index};
use failrag_ipc::verdict::VERDICT_SCHEMA_VERSION;
use failrag_ipc::{clock, IndexIdentity, Mode, StageLatencies, Status, Verdict, WindowSpan};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

/// A composed window on its way through the later stages.
struct Composed {
    window: Window,
    image: image::RgbImage,
    compose_ms: f32,
}

struct Embedded {
    composed: Composed,
    embedding: Vec<f32>,
    embed_ms: f32,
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
}

/// A running pipeline.
pub struct CameraPipeline {
    pub camera: String,
    pub counters: Arc<PipelineCounters>,
    threads: Vec<(&'static str, JoinHandle<()>)>,
}

impl CameraPipeline {
    /// Waits for every stage to return.
    pub fn join(self) {
        for (name, handle) in self.threads {
            if handle.join().is_err() {
                tracing::error!(camera = %self.camera, stage = name, "stage thread panicked");
            }
        }
    }

    /// Whether the pipeline makes progress: the intake loop turned within `limit`, and no window has waited longer
    /// than `limit` for its verdict (a wedged stage stops verdicts while windows keep arriving). `last_verdicts` is
    /// the caller's memory of (verdict count, when it last changed).
    pub fn healthy(&self, limit: std::time::Duration, last_verdicts: &mut (u64, Instant)) -> bool {
        let c = &self.counters;
        let r = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let beat = r(&c.intake.heartbeat_mono_ns);
        let intake_alive = beat == 0 || clock::monotonic_ns().saturating_sub(beat) <= limit.as_nanos() as u64;
        let done = r(&c.verdicts)
            + r(&c.stage_errors)
            + r(&c.dropped_windows)
            + r(&c.dropped_images)
            + r(&c.dropped_embeddings)
            + r(&c.dropped_verdicts);
        if done != last_verdicts.0 {
            *last_verdicts = (done, Instant::now());
        }
        let pending = r(&c.windows).saturating_sub(done);
        intake_alive && (pending == 0 || last_verdicts.1.elapsed() <= limit)
    }

    /// One line for systemd's STATUS: frames/s is over the whole run.
    pub fn status_line(&self, since: Instant) -> String {
        let c = &self.counters;
        let r = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let fps = r(&c.intake.received) as f64 / since.elapsed().as_secs_f64().max(1e-3);
        format!("{}: {fps:.1} frames/s, {} windows, {} verdicts", self.camera, r(&c.windows), r(&c.verdicts))
    }

    pub fn log_counters(&self) {
        let c = &self.counters;
        let r = |a: &AtomicU64| a.load(Ordering::Relaxed);
        tracing::info!(
            camera = %self.camera,
            frames_received = r(&c.intake.received),
            frames_sampled = r(&c.intake.sampled),
            frames_rejected = r(&c.intake.rejected_invalid) + r(&c.intake.rejected_camera),
            windows = r(&c.windows),
            windows_discarded = r(&c.windows_discarded),
            verdicts = r(&c.verdicts),
            dropped_frames = r(&c.dropped_frames),
            dropped_windows = r(&c.dropped_windows) + r(&c.dropped_images) + r(&c.dropped_embeddings) + r(&c.dropped_verdicts),
            stage_errors = r(&c.stage_errors),
            "pipeline counters"
        );
    }
}

/// Everything a pipeline shares with others.
pub struct Shared {
    pub embedder: Arc<dyn Embedder>,
    pub index: Arc<IndexSlot>,
    pub ipc: iceoryx2::config::Config,
    pub stop: Arc<AtomicBool>,
}

fn spawn(name: &'static str, camera: &str, f: impl FnOnce() + Send + 'static) -> Result<(&'static str, JoinHandle<()>)> {
    let handle = std::thread::Builder::new()
        .name(format!("{name}-{camera}"))
        .spawn(f)
        .with_context(|| format!("spawning the {name} thread"))?;
    Ok((name, handle))
}

fn ms_since(t: Instant) -> f32 {
    t.elapsed().as_secs_f32() * 1000.0
}

/// Checks that the index can serve `camera` and returns the operation's composition.
pub fn composition_for(index: &Index, camera: &CameraConfig) -> Result<CompositionSettings> {
    let op = index.meta().operation(&camera.operation).with_context(|| {
        let known: Vec<&str> = index.meta().operations.iter().map(|o| o.name.as_str()).collect();
        format!("camera {}: operation {:?} is not in the index (it has: {})", camera.name, camera.operation, known.join(", "))
    })?;
    let rates: Vec<f32> = index
        .records()
        .iter()
        .filter(|e| e.operation == camera.operation)
        .map(|e| e.rate_hz)
        .collect();
    if !rates.iter().any(|r| (r - camera.rate_hz).abs() <= 1e-4 * r.max(1.0)) {
        bail!("camera {}: the index has no {:?} entries at {} Hz (it has {:?})", camera.name, camera.operation, camera.rate_hz, rates);
    }
    Ok(op.composition.clone())
}

/// Starts the six stage threads of one camera.
pub fn start(camera: CameraConfig, shared: &Shared) -> Result<CameraPipeline> {
    let composition = composition_for(&shared.index.current(), &camera)?;
    let n = composition.frames_per_window as usize;
    let (frames_tx, frames_rx, dropped_frames) = drop_oldest::<Frame>(2 * n);
    let (windows_tx, windows_rx, dropped_windows) = drop_oldest::<Window>(1);
    let (images_tx, images_rx, dropped_images) = drop_oldest::<Composed>(1);
    let (emb_tx, emb_rx, dropped_embeddings) = drop_oldest::<Embedded>(2);
    let (verdicts_tx, verdicts_rx, dropped_verdicts) = drop_oldest::<(Verdict, u64)>(4);
    let counters = Arc::new(PipelineCounters {
        dropped_frames,
        dropped_windows,
        dropped_images,
        dropped_embeddings,
        dropped_verdicts,
        ..Default::default()
    });
    let mut threads = Vec::new();
    let name = camera.name.clone();

    // 1. intake
    {
        let (cam, ipc, stop, c) = (name.clone(), shared.ipc.clone(), Arc::clone(&shared.stop), Arc::clone(&counters));
        let rate = camera.rate_hz;
        threads.push(spawn("intake", &name, move || {
            if let Err(e) = intake::run(&cam, &ipc, rate, frames_tx, Arc::clone(&stop), Arc::clone(&c.intake)) {
                tracing::error!(camera = %cam, "frame intake failed: {e:#}");
                stop.store(true, Ordering::Relaxed);
            }
        })?);
    }
    // 2. planner
    {
        let c = Arc::clone(&counters);
        let cam = name.clone();
        let period_ns = crate::planner::RateGate::new(camera.rate_hz).period_ns();
        threads.push(spawn("planner", &name, move || {
            let mut asm = WindowAssembler::new(n, period_ns);
            for frame in frames_rx.iter() {
                let (window, brk) = asm.push(frame);
                if let Some(b) = brk {
                    c.windows_discarded.fetch_add(1, Ordering::Relaxed);
                    tracing::info!(camera = %cam, reason = ?b, "stream break: window in progress discarded");
                }
                if let Some(w) = window {
                    c.windows.fetch_add(1, Ordering::Relaxed);
                    windows_tx.send(w);
                }
            }
        })?);
    }
    // 3. compositor
    {
        let settings = composition.clone();
        threads.push(spawn("compositor", &name, move || {
            for window in windows_rx.iter() {
                let t = Instant::now();
                let frames: Vec<&image::RgbImage> = window.frames.iter().map(|f| f.image.as_ref()).collect();
                let image = compose(&frames, &settings);
                images_tx.send(Composed { window, image, compose_ms: ms_since(t) });
            }
        })?);
    }
    // 4. embedder
    {
        let (embedder, c, cam) = (Arc::clone(&shared.embedder), Arc::clone(&counters), name.clone());
        threads.push(spawn("embedder", &name, move || {
            for composed in images_rx.iter() {
                let t = Instant::now();
                match embedder.embed(&composed.image) {
                    Ok(embedding) => emb_tx.send(Embedded { composed, embedding, embed_ms: ms_since(t) }),
                    Err(e) => {
                        c.stage_errors.fetch_add(1, Ordering::Relaxed);
                        tracing::error!(camera = %cam, window = composed.window.id, "embedding failed: {e:#}");
                    }
                }
            }
        })?);
    }
    // 5. retriever and retrieval-only verdict
    {
        let (index, c, cam) = (Arc::clone(&shared.index), Arc::clone(&counters), camera.clone());
        let model = shared.embedder.identity().clone();
        threads.push(spawn("retriever", &name, move || {
            for embedded in emb_rx.iter() {
                // One index per window: a replacement takes effect between windows, never inside one.
                let index = index.current();
                let t = Instant::now();
                let references = retrieve(&index, &embedded.embedding, &cam.operation, cam.rate_hz, cam.top_k, cam.metric);
                let retrieve_ms = ms_since(t);
                let last_capture_mono_ns = embedded.composed.window.frames.last().map(|f| f.capture_mono_ns).unwrap_or(0);
                match retrieval_verdict(&index, &cam, &model, embedded, references, retrieve_ms) {
                    Ok(verdict) => verdicts_tx.send((verdict, last_capture_mono_ns)),
                    Err(e) => {
                        c.stage_errors.fetch_add(1, Ordering::Relaxed);
                        tracing::error!(camera = %cam.name, "building verdict failed: {e:#}");
                    }
                }
            }
        })?);
    }
    // 6. verdict publisher
    {
        let (ipc, c, cam, stop) = (shared.ipc.clone(), Arc::clone(&counters), name.clone(), Arc::clone(&shared.stop));
        threads.push(spawn("publisher", &name, move || {
            // The ports live on this thread: iceoryx2 ipc::Service ports cannot move between threads.
            let publisher = match VerdictPublisher::open(&ipc, &cam) {
                Ok(p) => p,
                Err(e) => {
                    tracing::error!(camera = %cam, "cannot publish verdicts: {e:#}");
                    stop.store(true, Ordering::Relaxed);
                    return;
                }
            };
            for (mut verdict, last_capture_mono_ns) in verdicts_rx.iter() {
                // Total latency runs from the last frame's capture to the publish call, so it is taken here, last.
                verdict.latency.total_ms = clock::monotonic_ns().saturating_sub(last_capture_mono_ns) as f32 / 1e6;
                match publisher.publish(&verdict) {
                    Ok(_) => {
                        c.verdicts.fetch_add(1, Ordering::Relaxed);
                        tracing::info!(camera = %cam, window = verdict.window_id, status = ?verdict.overall_status,
                            nearest = verdict.references.first().map(|r| r.scenario.as_str()).unwrap_or("-"),
                            distance = verdict.references.first().map(|r| r.distance).unwrap_or(f32::NAN),
                            total_ms = verdict.latency.total_ms, "verdict");
                    }
                    Err(e) => {
                        c.stage_errors.fetch_add(1, Ordering::Relaxed);
                        tracing::error!(camera = %cam, "publishing verdict failed: {e:#}");
                    }
                }
            }
        })?);
    }
    tracing::info!(camera = %name, operation = %camera.operation, rate_hz = camera.rate_hz,
        frames_per_window = n, grid = %format!("{}x{}", composition.columns, composition.rows), "pipeline started");
    Ok(CameraPipeline { camera: name, counters, threads })
}

fn retrieval_verdict(
    index: &Index,
    cam: &CameraConfig,
    model: &failrag_index::ModelIdentity,
    embedded: Embedded,
    references: Vec<failrag_ipc::Reference>,
    retrieve_ms: f32,
) -> Result<Verdict> {
    let window = &embedded.composed.window;
    let (first, last) = match (window.frames.first(), window.frames.last()) {
        (Some(f), Some(l)) => (f, l),
        _ => bail!("empty window"),
    };
    let objects = nearest_ground_truth(index, &references)?.unwrap_or_default();
    let overall = if objects.is_empty() { Status::Unknown } else { overall_status(&objects) };
    Ok(Verdict {
        schema_version: VERDICT_SCHEMA_VERSION,
        window_id: window.id,
        camera: cam.name.clone(),
        operation: cam.operation.clone(),
        revision: 1,
        mode: Mode::RetrievalOnly,
        overall_status: overall,
        objects,
        references,
        window: WindowSpan {
            start_wall_ns: first.capture_wall_ns,
            end_wall_ns: last.capture_wall_ns,
            first_sequence: first.sequence,
            last_sequence: last.sequence,
            frames: window.frames.len() as u32,
            rate_hz: cam.rate_hz,
        },
        latency: StageLatencies {
            compose_ms: embedded.composed.compose_ms,
            embed_ms: embedded.embed_ms,
            retrieve_ms,
            vlm_ms: None,
            total_ms: 0.0,
        },
        model: model.clone(),
        index: IndexIdentity {
            path: index.path().display().to_string(),
            content_id: index.content_id(),
            entries: index.len() as u32,
            metric: cam.metric.name().to_string(),
        },
    })
}
