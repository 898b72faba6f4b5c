//! One camera's pipeline: six threads joined by drop-oldest channels, and a seventh for the VLM when configured.
//!
//! ```text
//! intake ─frames→ planner ─windows→ compositor ─images→ embedder ─embeddings→ retriever ─verdicts (rev 1)→ publisher
//!                                                                                 └─jobs→ VLM stage ─rev 2→ ┘
//! ```
//!
//! Shutdown flows downstream: when `stop` is set the intake returns, dropping its sender; each later stage drains
//! what it holds, then returns when its input closes. Windows already in flight are finished and published.

pub mod intake;
pub mod planner;
pub mod publish;
pub mod reload;
pub mod stage_clock;
pub mod vlm_stage;

use crate::pipeline::planner::{Frame, Window, WindowAssembler};
use crate::pipeline::publish::VerdictPublisher;
use crate::pipeline::reload::IndexSlot;
use crate::pipeline::vlm_stage::{CameraVlm, VlmJob};
use anyhow::{bail, Context, Result};
use crossbeam_channel::Receiver as DropOldestReceiver;
use failrag_index::{CompositionSettings, Embeddings, Index};
use failrag_ipc::verdict::VERDICT_SCHEMA_VERSION;
use failrag_ipc::{clock, IndexIdentity, Mode, StageLatencies, Status, Verdict, VlmOutcome, VlmState, WindowSpan};
use failrag_method::channel::{drop_oldest, DropOldestSender};
use failrag_method::compose::compose_tiles;
use failrag_method::config::CameraConfig;
use failrag_method::embedder::{verdict_identity, Embedder};
use failrag_method::preflight::{answer_template, check_retrieval, composition_for};
use failrag_method::retrieve::{retrieve_window, vote, RetrievalMode, WindowQuery};
use failrag_vlm::overall_status;
use failrag_vlm::prompt::ReferenceExample;
use intake::IntakeCounters;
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
    /// The last verdict published, in a few words (for systemd's STATUS line).
    pub last_verdict: std::sync::Mutex<String>,
    /// Which stage is on an item since when (the watchdog's view).
    pub stages: crate::pipeline::stage_clock::StageClocks,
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

    /// Whether the pipeline makes progress, or why not: the intake loop turned within `limit`, and no stage has been
    /// on one item for longer than `limit` (plus its allowance). Waiting for input is progress: a quiet camera is not
    /// a wedged agent.
    pub fn health(&self, limit: std::time::Duration) -> Result<(), String> {
        let beat = self.counters.intake.heartbeat_mono_ns.load(Ordering::Relaxed);
        let since = clock::monotonic_ns().saturating_sub(beat);
        if beat != 0 && since > limit.as_nanos() as u64 {
            return Err(format!("the frame intake has not turned for {:.1} s", since as f64 / 1e9));
        }
        match self.counters.stages.wedged(limit) {
            Some(why) => Err(why),
            None => Ok(()),
        }
    }

    /// One line for systemd's STATUS: frames/s is over the whole run.
    pub fn status_line(&self, since: Instant) -> String {
        let c = &self.counters;
        let r = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let fps = r(&c.intake.received) as f64 / since.elapsed().as_secs_f64().max(1e-3);
        let last = c.last_verdict.lock().map(|l| l.clone()).unwrap_or_default();
        let last = if last.is_empty() { String::new() } else { format!(", last: {last}") };
        format!("{}: {fps:.1} frames/s, {} windows, {} verdicts{last}", self.camera, r(&c.windows), r(&c.verdicts))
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
            tile_ms_per_frame = r(&c.intake.tile_ns) as f64 / 1e6 / r(&c.intake.sampled).max(1) as f64,
            capture_to_tile_ms_per_frame =
                r(&c.intake.capture_to_tile_ns) as f64 / 1e6 / r(&c.intake.sampled).max(1) as f64,
            stage_errors = r(&c.stage_errors),
            "{}",
            failrag_process::log_events::PIPELINE_COUNTERS
        );
    }
}

/// Everything a pipeline shares with others.
pub struct Shared {
    pub embedder: Arc<dyn Embedder>,
    pub index: Arc<IndexSlot>,
    pub ipc: iceoryx2::config::Config,
    pub stop: Arc<AtomicBool>,
    /// Where a stage that cannot go on records why; `run` exits with it.
    pub fatal: Arc<Fatal>,
    /// The VLM host and its settings, when the config has a `[vlm]` section.
    pub vlm: Option<VlmShared>,
    /// Per operation, its retrieval mode and frames' weight (operations not listed: composite).
    pub retrieval: std::collections::BTreeMap<String, (RetrievalMode, f32)>,
    /// The capture store's sink, when the config has a `[capture]` section.
    pub capture: Option<Arc<crate::operator::capture::CaptureSink>>,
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
    pub operations: std::collections::BTreeMap<String, failrag_method::config::OperationConfig>,
}

/// This camera's VLM stage settings, if the VLM is configured and enabled for it.
fn camera_vlm(shared: &Shared, index: &Index, camera: &CameraConfig) -> Result<Option<CameraVlm>> {
    let Some(v) = shared.vlm.as_ref().filter(|_| camera.vlm) else { return Ok(None) };
    let op = v.operations.get(&camera.operation);
    Ok(Some(CameraVlm {
        host: Arc::clone(&v.host),
        template: answer_template(index, &camera.operation, op)?,
        prompt: op.map(|o| o.prompt.clone()).unwrap_or_default(),
        with_context: v.config.with_context,
        deadline: std::time::Duration::from_secs_f64(v.config.deadline_s),
        options: failrag_vlm::client::ChatOptions {
            temperature: v.config.temperature,
            num_ctx: 0,
            num_predict: v.config.num_predict,
            keep_alive: v.config.keep_alive.clone(),
        },
        jpeg_quality: v.config.jpeg_quality,
    }))
}

/// Starts one stage thread. A panic in it (a bug: input errors are handled where they occur) is a fatal error of the
/// agent, never a silently missing stage.
fn spawn(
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

fn ms_since(t: Instant) -> f32 {
    t.elapsed().as_secs_f32() * 1000.0
}

/// A verdict on its way to the publisher, with the capture time of its window's last frame (total latency runs from
/// there to the publish call).
type Outgoing = (Verdict, u64);

/// Starts the stage threads of one camera, upstream last so that no stage sends into a channel nobody reads yet.
pub fn start(camera: CameraConfig, shared: &Shared) -> Result<CameraPipeline> {
    let index = shared.index.current();
    let composition = composition_for(&index, &camera)?;
    let (mode, frames_weight) =
        shared.retrieval.get(&camera.operation).copied().unwrap_or((RetrievalMode::Composite, 0.5));
    check_retrieval(&index, &camera, mode)?;
    let embeddings = index.embeddings();
    let vlm = camera_vlm(shared, &index, &camera)?;
    drop(index);
    let n = composition.frames_per_window as usize;
    let stride = failrag_method::preflight::stride_for(&camera, &composition)?;
    // Each sampled frame comes out of the intake already scaled to its tile, so a window's pixels are ready when it
    // closes.
    let (frames_tx, frames_rx, dropped_frames) = drop_oldest::<Frame>(2 * n);
    // Frame by frame, each sampled frame is embedded on arrival, between intake and planner.
    let (embedded_frames_tx, embedded_frames_rx, _) = drop_oldest::<Frame>(2 * n);
    let (windows_tx, windows_rx, dropped_windows) = drop_oldest::<Window>(1);
    let (images_tx, images_rx, dropped_images) = drop_oldest::<Composed>(1);
    let (emb_tx, emb_rx, dropped_embeddings) = drop_oldest::<Embedded>(2);
    let (verdicts_tx, verdicts_rx, dropped_verdicts) = drop_oldest::<Outgoing>(4);
    let verdicts_tx = Arc::new(verdicts_tx);
    // The VLM stage takes each job at once and keeps one waiting window itself; this bound is only reached when the
    // stage is wedged, and then the window is closed as superseded.
    let (jobs_tx, jobs_rx) = crossbeam_channel::bounded::<VlmJob>(2);
    let counters = Arc::new(PipelineCounters {
        dropped_frames,
        dropped_windows,
        dropped_images,
        dropped_embeddings,
        dropped_verdicts,
        ..Default::default()
    });
    let name = camera.name.clone();
    let capture = shared.capture.as_ref().filter(|c| c.wants(&name)).map(Arc::clone);
    let preparation =
        intake::Preparation { composition: composition.clone(), keep_frame: mode.needs_frames() || capture.is_some() };
    let mut threads = vec![spawn_publisher(&name, shared, &counters, verdicts_rx, capture.clone())?];
    if let Some(vlm) = vlm.clone() {
        threads.push(spawn_vlm(&name, shared, vlm, &counters, jobs_rx, Arc::clone(&verdicts_tx))?);
    } else {
        drop(jobs_rx);
    }
    let retriever = Retriever {
        camera: camera.clone(),
        model: verdict_identity(&shared.embedder.identity()),
        grid: (composition.columns, composition.rows),
        vlm,
        mode,
        frames_weight,
        composition: composition.clone(),
        capture,
    };
    threads.push(spawn_retriever(retriever, shared, &counters, emb_rx, verdicts_tx, jobs_tx)?);
    let composite = mode != RetrievalMode::Frames;
    threads.push(spawn_embedder(&name, shared, embeddings, composite, &counters, images_rx, emb_tx)?);
    threads.push(spawn_compositor(&name, &shared.fatal, composition.clone(), &counters, windows_rx, images_tx)?);
    // Frame by frame, the planner takes its frames from the frame embedder, which sits between it and the intake.
    let (planner_rx, frame_embedder) = if mode.needs_frames() {
        (embedded_frames_rx, Some((frames_rx, embedded_frames_tx)))
    } else {
        drop((embedded_frames_tx, embedded_frames_rx));
        (frames_rx, None)
    };
    threads.push(spawn_planner(&name, &shared.fatal, (n, stride), camera.rate_hz, &counters, planner_rx, windows_tx)?);
    if let Some((rx, tx)) = frame_embedder {
        threads.push(spawn_frame_embedder(&name, shared, embeddings, &counters, rx, tx)?);
    }
    threads.push(spawn_intake(&name, camera.rate_hz, preparation, shared, &counters, frames_tx)?);
    tracing::info!(camera = %name, operation = %camera.operation, rate_hz = camera.rate_hz,
        frames_per_window = n, stride, embeddings = embeddings.name(), retrieval = mode.name(), grid = %format!("{}x{}", composition.columns, composition.rows), "pipeline started");
    Ok(CameraPipeline { camera: name, counters, threads })
}

type Stage = (&'static str, JoinHandle<()>);

/// Stage 1: frames out of shared memory, sampled at the camera's rate and tiled there. A failure stops the agent.
fn spawn_intake(
    camera: &str,
    rate_hz: f32,
    preparation: intake::Preparation,
    shared: &Shared,
    counters: &Arc<PipelineCounters>,
    frames_tx: DropOldestSender<Frame>,
) -> Result<Stage> {
    let (cam, ipc, stop, c) = (camera.to_string(), shared.ipc.clone(), Arc::clone(&shared.stop), Arc::clone(counters));
    let fatal = Arc::clone(&shared.fatal);
    spawn("intake", camera, &shared.fatal, move || {
        if let Err(e) =
            intake::run(&cam, &ipc, rate_hz, &preparation, frames_tx, Arc::clone(&stop), Arc::clone(&c.intake))
        {
            fatal.fail(&cam, format!("frame intake failed: {e:#}"));
        }
    })
}

/// Stage 2: sampled frames into tumbling windows of `n`; a stream break discards the window in progress.
fn spawn_planner(
    camera: &str,
    fatal: &Arc<Fatal>,
    (n, stride): (usize, usize),
    rate_hz: f32,
    counters: &Arc<PipelineCounters>,
    frames_rx: DropOldestReceiver<Frame>,
    windows_tx: DropOldestSender<Window>,
) -> Result<Stage> {
    let (c, cam) = (Arc::clone(counters), camera.to_string());
    let period_ns = crate::pipeline::planner::RateGate::new(rate_hz).period_ns();
    spawn("planner", camera, fatal, move || {
        let mut asm = WindowAssembler::with_stride(n, stride, period_ns);
        for frame in frames_rx.iter() {
            let _busy = c.stages.planner.enter();
            let (window, brk) = asm.push(frame);
            if let Some(b) = brk {
                c.windows_discarded.fetch_add(1, Ordering::Relaxed);
                tracing::info!(camera = %cam, reason = ?b, "{}", failrag_process::log_events::STREAM_BREAK);
            }
            if let Some(w) = window {
                c.windows.fetch_add(1, Ordering::Relaxed);
                windows_tx.send(w);
            }
        }
    })
}

/// Stage 3: a window's frames tiled into the time-sequence image.
fn spawn_compositor(
    camera: &str,
    fatal: &Arc<Fatal>,
    settings: CompositionSettings,
    counters: &Arc<PipelineCounters>,
    windows_rx: DropOldestReceiver<Window>,
    images_tx: DropOldestSender<Composed>,
) -> Result<Stage> {
    let c = Arc::clone(counters);
    spawn("compositor", camera, fatal, move || {
        for window in windows_rx.iter() {
            let _busy = c.stages.compositor.enter();
            let t = Instant::now();
            // The tiles are ready (the intake made them as the frames came): only their placing is left.
            let tiles: Vec<&image::RgbImage> = window.frames.iter().map(|f| f.tile.as_ref()).collect();
            let image = compose_tiles(&tiles, &settings);
            images_tx.send(Composed { window, image, compose_ms: ms_since(t) });
        }
    })
}

/// Stage 4: the composed image through the encoder, prepared as the index's vectors are (the reloader refuses an
/// index prepared otherwise).
fn spawn_embedder(
    camera: &str,
    shared: &Shared,
    embeddings: Embeddings,
    composite: bool,
    counters: &Arc<PipelineCounters>,
    images_rx: DropOldestReceiver<Composed>,
    emb_tx: DropOldestSender<Embedded>,
) -> Result<Stage> {
    let (embedder, c, cam) = (Arc::clone(&shared.embedder), Arc::clone(counters), camera.to_string());
    let throttle = crate::pipeline::stage_clock::test_embed_delay();
    spawn("embedder", camera, &shared.fatal, move || {
        for composed in images_rx.iter() {
            if let Some(extra) = throttle {
                std::thread::sleep(extra);
            }
            let _busy = c.stages.embedder.enter();
            let t = Instant::now();
            if !composite {
                // Frame by frame only: the frames were embedded as they arrived; the composite is for the VLM.
                emb_tx.send(Embedded { composed, embedding: Vec::new(), embed_ms: 0.0 });
                continue;
            }
            match embedder.embed(&composed.image, embeddings) {
                Ok(embedding) => emb_tx.send(Embedded { composed, embedding, embed_ms: ms_since(t) }),
                Err(e) => {
                    c.stage_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::error!(camera = %cam, window = composed.window.id, "embedding failed: {e:#}");
                }
            }
        }
    })
}

/// Stage 1b (frame-by-frame retrieval): each sampled frame through the encoder as it arrives, so that at window close
/// only the last frame's embedding and the search remain. A frame that fails to embed travels on without one, and
/// its window is then not retrieved (counted as a stage error).
fn spawn_frame_embedder(
    camera: &str,
    shared: &Shared,
    embeddings: Embeddings,
    counters: &Arc<PipelineCounters>,
    frames_rx: DropOldestReceiver<Frame>,
    frames_tx: DropOldestSender<Frame>,
) -> Result<Stage> {
    let (embedder, c, cam) = (Arc::clone(&shared.embedder), Arc::clone(counters), camera.to_string());
    spawn("frame-embedder", camera, &shared.fatal, move || {
        for mut frame in frames_rx.iter() {
            let _busy = c.stages.frame_embedder.enter();
            // The intake keeps every frame of a camera retrieved frame by frame.
            let Some(image) = frame.image.as_deref() else {
                c.stage_errors.fetch_add(1, Ordering::Relaxed);
                tracing::error!(camera = %cam, sequence = frame.sequence, "frame embedding: the full frame was not kept");
                frames_tx.send(frame);
                continue;
            };
            match embedder.embed(image, embeddings) {
                Ok(v) => frame.embedding = Some(Arc::new(v)),
                Err(e) => {
                    c.stage_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::error!(camera = %cam, sequence = frame.sequence, "frame embedding failed: {e:#}");
                }
            }
            frames_tx.send(frame);
        }
    })
}

/// What the retriever of one camera needs besides its channels.
struct Retriever {
    camera: CameraConfig,
    model: failrag_ipc::ModelIdentity,
    grid: (u32, u32),
    vlm: Option<CameraVlm>,
    mode: RetrievalMode,
    frames_weight: f32,
    composition: CompositionSettings,
    /// Where the window's images go for review, if this camera's windows are captured.
    capture: Option<Arc<crate::operator::capture::CaptureSink>>,
}

/// Stage 5: the nearest references, the retrieval-only verdict (revision 1), and with a VLM the job for stage 5b.
fn spawn_retriever(
    r: Retriever,
    shared: &Shared,
    counters: &Arc<PipelineCounters>,
    emb_rx: DropOldestReceiver<Embedded>,
    verdicts_tx: Arc<DropOldestSender<Outgoing>>,
    jobs_tx: crossbeam_channel::Sender<VlmJob>,
) -> Result<Stage> {
    let (index, c) = (Arc::clone(&shared.index), Arc::clone(counters));
    let name = r.camera.name.clone();
    spawn("retriever", &name, &shared.fatal, move || {
        let cam = &r.camera;
        for embedded in emb_rx.iter() {
            let _busy = c.stages.retriever.enter();
            // One index per window: a replacement takes effect between windows, never inside one.
            let index = index.current();
            let t = Instant::now();
            let frames: Vec<Vec<f32>> = if r.mode.needs_frames() {
                let window = &embedded.composed.window;
                let got: Vec<Vec<f32>> =
                    window.frames.iter().filter_map(|f| f.embedding.as_ref().map(|e| e.to_vec())).collect();
                if got.len() != window.frames.len() {
                    c.stage_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::error!(camera = %cam.name, window = window.id, "a frame of the window has no embedding");
                    continue;
                }
                got
            } else {
                Vec::new()
            };
            let query = WindowQuery { composite: &embedded.embedding, frames: &frames };
            let references = retrieve_window(
                &index,
                &query,
                r.mode,
                r.frames_weight,
                &cam.operation,
                cam.rate_hz,
                cam.top_k,
                cam.metric,
            );
            let retrieve_ms = ms_since(t);
            let last_capture_mono_ns = embedded.composed.window.frames.last().map(|f| f.capture_mono_ns).unwrap_or(0);
            let mut verdict = match retrieval_verdict(&index, cam, &r.model, &embedded, references, retrieve_ms) {
                Ok(mut v) => {
                    if let Some(vote) = v.retrieval.as_mut() {
                        vote.mode = r.mode.name().to_string();
                    }
                    v
                }
                Err(e) => {
                    c.stage_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::error!(camera = %cam.name, "building verdict failed: {e:#}");
                    continue;
                }
            };
            if let Some(sink) = &r.capture {
                // Before the verdict is sent: the store then knows the window when its first revision comes.
                sink.send(capture_event(&r, &index, &embedded, &verdict));
            }
            let Some(vlm) = r.vlm.as_ref() else {
                verdicts_tx.send((verdict, last_capture_mono_ns));
                continue;
            };
            let model_name = vlm.host.model.clone();
            let outcome = |state: VlmState, detail: String| VlmOutcome {
                state,
                detail,
                model: model_name.clone(),
                with_context: vlm.with_context,
                requests: 0,
            };
            if let Err((state, detail)) = vlm.host.admit() {
                // The circuit is open: this window's retrieval-only verdict is final, no call is made.
                verdict.vlm = Some(outcome(state, detail));
                verdicts_tx.send((verdict, last_capture_mono_ns));
                continue;
            }
            verdict.is_final = false;
            verdict.vlm = Some(outcome(VlmState::Pending, String::new()));
            let job = VlmJob {
                verdict: verdict.clone(),
                image: embedded.composed.image,
                grid: r.grid,
                references: reference_examples(&index, &verdict.references),
                deadline: t + vlm.deadline,
                started: t,
                last_capture_mono_ns,
            };
            verdicts_tx.send((verdict, last_capture_mono_ns));
            if let Err(
                crossbeam_channel::TrySendError::Full(job) | crossbeam_channel::TrySendError::Disconnected(job),
            ) = jobs_tx.try_send(job)
            {
                let mut closing = job.verdict;
                closing.revision = 2;
                closing.is_final = true;
                closing.vlm = Some(outcome(VlmState::Superseded, "the VLM stage is not taking windows".into()));
                verdicts_tx.send((closing, last_capture_mono_ns));
            }
        }
    })
}

/// Stage 5b: the VLM's answer (revision 2) by the window's deadline.
fn spawn_vlm(
    camera: &str,
    shared: &Shared,
    vlm: CameraVlm,
    counters: &Arc<PipelineCounters>,
    jobs_rx: crossbeam_channel::Receiver<VlmJob>,
    verdicts_tx: Arc<DropOldestSender<Outgoing>>,
) -> Result<Stage> {
    let (cam, stop, c) = (camera.to_string(), Arc::clone(&shared.stop), Arc::clone(counters));
    // A window's call ends by its deadline; the slack covers the repair request's JSON work and the publish.
    c.stages.vlm.set_allowance(vlm.deadline + std::time::Duration::from_secs(2));
    spawn("vlm", camera, &shared.fatal, move || {
        let publish = Box::new(move |v, mono| verdicts_tx.send((v, mono)));
        crate::pipeline::vlm_stage::run(&cam, &vlm, jobs_rx, publish, stop, &c.stages.vlm);
    })
}

/// Stage 6: every revision into shared memory. Its iceoryx2 ports live on this thread: they cannot move between
/// threads.
fn spawn_publisher(
    camera: &str,
    shared: &Shared,
    counters: &Arc<PipelineCounters>,
    verdicts_rx: DropOldestReceiver<Outgoing>,
    capture: Option<Arc<crate::operator::capture::CaptureSink>>,
) -> Result<Stage> {
    let (ipc, c, cam) = (shared.ipc.clone(), Arc::clone(counters), camera.to_string());
    let fatal = Arc::clone(&shared.fatal);
    spawn("publisher", camera, &shared.fatal, move || {
        let publisher = match VerdictPublisher::open(&ipc, &cam) {
            Ok(p) => p,
            Err(e) => {
                fatal.fail(&cam, format!("cannot publish verdicts: {e:#}"));
                return;
            }
        };
        for (mut verdict, last_capture_mono_ns) in verdicts_rx.iter() {
            let _busy = c.stages.publisher.enter();
            // Total latency runs from the last frame's capture to the publish call, so it is taken here, last.
            verdict.latency.total_ms = clock::monotonic_ns().saturating_sub(last_capture_mono_ns) as f32 / 1e6;
            match publisher.publish(&verdict) {
                Ok(_) => {
                    c.verdicts.fetch_add(1, Ordering::Relaxed);
                    let nearest = verdict.references.first().map(|r| r.scenario.as_str()).unwrap_or("-");
                    if let Ok(mut last) = c.last_verdict.lock() {
                        *last = format!(
                            "window {} {:?} ({nearest}, {:?})",
                            verdict.window_id, verdict.overall_status, verdict.mode
                        )
                        .to_lowercase();
                    }
                    let vlm = verdict.vlm.as_ref().map(|o| o.state.name()).unwrap_or("-");
                    tracing::info!(camera = %cam, window = verdict.window_id, revision = verdict.revision,
                        mode = ?verdict.mode, status = ?verdict.overall_status, vlm, nearest,
                        distance = verdict.references.first().map(|r| r.distance).unwrap_or(f32::NAN),
                        total_ms = verdict.latency.total_ms, "{}", failrag_process::log_events::VERDICT);
                    if let Some(sink) = &capture {
                        sink.send(crate::operator::capture::CaptureEvent::Revision(Box::new(verdict)));
                    }
                }
                Err(e) => {
                    c.stage_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::error!(camera = %cam, "publishing verdict failed: {e:#}");
                }
            }
        }
    })
}

/// A window's images and identity for the capture store (the frames are shared, the composite copied: the VLM stage
/// takes the original).
fn capture_event(
    r: &Retriever,
    index: &Index,
    embedded: &Embedded,
    verdict: &Verdict,
) -> crate::operator::capture::CaptureEvent {
    use crate::operator::capture::{CaptureEvent, CapturedFrame, CapturedMeta, WindowCapture};
    let window = &embedded.composed.window;
    let meta = CapturedMeta {
        camera: r.camera.name.clone(),
        operation: r.camera.operation.clone(),
        rate_hz: r.camera.rate_hz,
        window_id: window.id,
        start_wall_ns: verdict.window.start_wall_ns,
        end_wall_ns: verdict.window.end_wall_ns,
        frames: window
            .frames
            .iter()
            .map(|f| CapturedFrame { sequence: f.sequence, capture_wall_ns: f.capture_wall_ns })
            .collect(),
        composition: r.composition.clone(),
        model_sha256: r.model.sha256.clone(),
        index_content_id: index.content_id(),
    };
    CaptureEvent::Window(Box::new(WindowCapture {
        meta,
        composite: embedded.composed.image.clone(),
        // The intake keeps every frame of a captured camera.
        frames: window.frames.iter().filter_map(|f| f.image.clone()).collect(),
    }))
}

/// The references' thumbnails and answers, copied out of the index so that a replaced index cannot change them
/// under a VLM call.
fn reference_examples(index: &Index, references: &[failrag_ipc::Reference]) -> Vec<ReferenceExample> {
    references
        .iter()
        .filter_map(|r| {
            let rec = index.records().get(r.entry as usize)?;
            Some(ReferenceExample {
                scenario: r.scenario.clone(),
                distance: r.distance,
                ground_truth_json: rec.ground_truth_json.clone(),
                thumbnail: index.thumbnail(r.entry as usize).map(<[u8]>::to_vec),
            })
        })
        .collect()
}

fn retrieval_verdict(
    index: &Index,
    cam: &CameraConfig,
    model: &failrag_ipc::ModelIdentity,
    embedded: &Embedded,
    references: Vec<failrag_ipc::Reference>,
    retrieve_ms: f32,
) -> Result<Verdict> {
    let window = &embedded.composed.window;
    let (first, last) = match (window.frames.first(), window.frames.last()) {
        (Some(f), Some(l)) => (f, l),
        _ => bail!("empty window"),
    };
    let (objects, retrieval) = vote(index, &references, cam.unknown_margin)?;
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
        is_final: true,
        retrieval,
        vlm: Some(VlmOutcome {
            state: VlmState::Disabled,
            detail: String::new(),
            model: String::new(),
            with_context: false,
            requests: 0,
        }),
    })
}
