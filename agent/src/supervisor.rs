//! The agent's supervisor, what `failrag-agent run` is: it prepares everything a start needs (the model in tract, the
//! index, the cameras' plans, the encoder's time, the VLM host, the iceoryx2 settings; `config check` runs the same),
//! starts one pipeline per camera, the VLM host's monitor and the capture store's writer, and then keeps systemd
//! informed (READY, STATUS, the watchdog fed only while every pipeline makes progress) and the index current until a
//! stop; windows in flight are finished before it returns.

use crate::operator::capture::CaptureCounters;
use crate::pipeline::reload::{IndexReloader, IndexSlot};
use crate::pipeline::{self, CameraPipeline};
use anyhow::{Context, Result};
use failrag_clip::LoadOptions;
use failrag_index::Index;
use failrag_method::config::AgentConfig;
use failrag_method::embedder::load_encoder;
use failrag_method::plan::{plan_cameras, CameraPlan};
use failrag_method::preflight::{self, EncoderLoad};
use failrag_process::sd_notify;
use failrag_vlm::host::{self, HostSummary, VlmHost};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Times one embedding here (and a full batch, where frames are embedded in batches) and refuses a config the encoder cannot keep up with (every window's composite, every
/// sampled frame frame by frame).
fn check_encoder_time(
    plans: &[CameraPlan],
    embedder: &failrag_clip::ClipEncoder,
    policy: failrag_method::config::EncoderBudgetPolicy,
) -> Result<()> {
    let cameras: Vec<EncoderLoad> = plans
        .iter()
        .map(|p| EncoderLoad {
            camera: p.camera.name.clone(),
            rate_hz: p.camera.rate_hz,
            frames_per_window: p.composition.frames_per_window,
            stride: p.stride,
            mode: p.retrieval,
        })
        .collect();
    let probe = image::RgbImage::from_pixel(320, 240, image::Rgb([120, 120, 120]));
    // The first run warms caches and the pool; the better of the other two is the steady state.
    let best_of_three = |run: &dyn Fn() -> Result<()>| -> Result<f64> {
        let mut times = [0f64; 3];
        for t in &mut times {
            let start = Instant::now();
            run()?;
            *t = start.elapsed().as_secs_f64() * 1000.0;
        }
        Ok(times[1].min(times[2]))
    };
    let image_ms = best_of_three(&|| embedder.embed(&probe).map(drop).context("timing one embedding"))?;
    // With batch plans, an encoder near saturation has frames queued and runs them in full batches (the frame
    // batcher): that pass's time per image is what a frame costs then.
    let batch = embedder.max_batch();
    let frames = cameras.iter().any(|c| c.mode.needs_frames());
    let frame_ms = match batch > 1 && frames {
        true => {
            let images = vec![&probe; batch];
            let pass = best_of_three(&|| {
                embedder.embed_raw_batch(&images).into_iter().try_for_each(|r| r.map(drop)).context("timing a batch")
            })?;
            image_ms.min(pass / batch as f64)
        }
        false => image_ms,
    };
    let time = preflight::EncoderTime { image_ms, frame_ms };
    let encoder_share: f64 = cameras.iter().map(|c| c.share(time)).sum();
    tracing::info!(
        embed_ms = image_ms,
        frame_ms,
        batch,
        encoder_share,
        cameras = cameras.len(),
        "embedding timed for the encoder budget"
    );
    if let Some(over) = preflight::judge_encoder_budget(&cameras, time, policy)? {
        tracing::warn!("{over}; serving anyway (encoder_budget = \"warn\"): windows will come late or be dropped");
    }
    Ok(())
}

/// Everything `run` loads and checks before it serves a camera; `config check` goes through the same.
pub struct Prepared {
    pub embedder: failrag_clip::ClipEncoder,
    pub index: Index,
    pub ipc: iceoryx2::config::Config,
    pub vlm: Option<pipeline::VlmShared>,
    /// Every camera's plan, in config order.
    pub plans: Vec<CameraPlan>,
}

/// Loads the model into tract and the index, checks them against the config and each other, times the encoder for
/// frame-by-frame cameras, reads the VLM's token and CA files and the iceoryx2 settings. Touches no camera, no shared
/// memory and no network.
pub fn prepare(config_path: &std::path::Path, cfg: &AgentConfig) -> Result<Prepared> {
    // Batch plans only where frames are embedded one by one (a composite is one image per window), and by default
    // only where the matmuls are tract's, which a batch makes faster per frame (BENCHMARKS.md).
    let frames_mode = cfg.cameras.iter().any(|c| cfg.retrieval_of(&c.operation).0.needs_frames());
    let on_tract = cfg.tract_matmul || !failrag_clip::own_matmul_kernel_available();
    let max_batch = match (frames_mode, cfg.embed_batch) {
        (false, _) => 1,
        (true, Some(b)) => b,
        (true, None) => {
            if on_tract {
                4
            } else {
                1
            }
        }
    };
    let options = LoadOptions { cache_dir: cfg.model_cache_dir(), tract_matmul: cfg.tract_matmul, max_batch };
    let embedder = load_encoder(&cfg.model, cfg.threads, &options)
        .with_context(|| format!("{}: key `model`", config_path.display()))?;
    let index = preflight::open_index(config_path, cfg)?;
    preflight::check(config_path, cfg, &embedder.identity().sha256, &index)?;
    let plans = plan_cameras(config_path, cfg, &index)?;
    check_encoder_time(&plans, &embedder, cfg.encoder_budget)?;
    let ipc = failrag_ipc::services::ipc_config(cfg.ipc_prefix.as_deref())
        .with_context(|| format!("{}: key `ipc_prefix`", config_path.display()))?;
    let vlm = vlm_shared(cfg, &index, &plans).with_context(|| format!("{}: section [vlm]", config_path.display()))?;
    Ok(Prepared { embedder, index, ipc, vlm, plans })
}

/// Runs the agent of `cfg` until `stop`: the prepared model and index, a pipeline per camera, the VLM monitor, the
/// capture store's writer, and the supervision loop (systemd's READY, STATUS and watchdog; index replacement; the
/// counters). Windows in flight are finished before it returns; a stage's fatal error is its error.
pub fn run(config_path: &Path, cfg: &AgentConfig, stop: Arc<AtomicBool>) -> Result<()> {
    if crate::test_hooks::TEST_HOOKS {
        tracing::warn!(
            "this build reads the FAILRAG_TEST_* hooks (feature test-hooks): a test build, not for production"
        );
    }
    // What `prepare` refuses (the model, the index, a plan, the VLM section) is a config error: exit 78.
    let Prepared { embedder, index, ipc, vlm, plans } = prepare(config_path, cfg).context(failrag_process::Refused)?;
    let model_sha256 = embedder.identity().sha256.clone();
    let id = embedder.identity();
    let model = failrag_ipc::ModelIdentity {
        name: id.name.clone(),
        sha256: id.sha256.clone(),
        input_size: id.input_size,
        embedding_dim: id.embedding_dim,
    };
    let mut metrics = cfg.metrics.as_ref().map(|m| (m.listen, pipeline::metrics::agent_registry(&model)));
    tracing::info!(index = %cfg.index.display(), entries = index.len(), content_id = %index.content_id(), "index loaded");
    let slot = Arc::new(IndexSlot::new(index));
    let mut reloader = IndexReloader::new(&cfg.index, Arc::clone(&slot), plans.clone(), model_sha256);
    let reload = failrag_process::install_reload_flag()?;
    if let Some(v) = &vlm {
        host::spawn_monitor(Arc::clone(&v.host), Arc::clone(&stop)).context("starting the VLM monitor")?;
    }
    let host = vlm.as_ref().map(|v| Arc::clone(&v.host));
    let (capture_sink, capture_writer) = match &cfg.capture {
        Some(c) => {
            let policies = cfg.cameras.iter().map(|cam| (cam.name.clone(), cam.capture)).collect();
            let (sink, writer) = crate::operator::capture::start(c, policies)
                .with_context(|| format!("{}: section [capture]", config_path.display()))?;
            (Some(sink), Some(writer))
        }
        None => (None, None),
    };
    let embedder: Arc<dyn failrag_method::embedder::Embedder> = Arc::new(embedder);
    let fatal = Arc::new(pipeline::Fatal::new(Arc::clone(&stop)));
    let frame_batcher = match embedder.max_batch() {
        1 => None,
        _ => Some(Arc::new(pipeline::FrameBatcher::start(Arc::clone(&embedder), &fatal)?)),
    };
    let shared = pipeline::Shared {
        embedder,
        frame_batcher,
        index: slot,
        ipc,
        stop: Arc::clone(&stop),
        fatal,
        vlm,
        capture: capture_sink,
        metrics: metrics.as_ref().map(|(_, (_, verdicts))| Arc::clone(verdicts)),
    };
    let mut pipelines = Vec::new();
    for plan in plans {
        match pipeline::start(plan, &shared) {
            Ok(p) => pipelines.push(p),
            Err(e) => {
                stop.store(true, Ordering::Relaxed);
                pipelines.into_iter().for_each(CameraPipeline::join);
                return Err(e);
            }
        }
    }
    let endpoint = match metrics.take() {
        Some((listen, (mut registry, _))) => {
            registry.register_collector(Box::new(pipeline::metrics::PipelineCollector {
                cameras: pipelines.iter().map(|p| (p.camera.clone(), Arc::clone(&p.counters))).collect(),
                index: Arc::clone(&shared.index),
                vlm: host.clone(),
            }));
            let render = move || pipeline::metrics::render(&registry);
            match failrag_process::metrics_http::serve(listen, render, Arc::clone(&stop)) {
                Ok(endpoint) => Some(endpoint),
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    pipelines.into_iter().for_each(CameraPipeline::join);
                    return Err(anyhow::anyhow!("{}: [metrics] listen = {listen}: {e}", config_path.display()));
                }
            }
        }
        None => None,
    };
    tracing::info!(cameras = pipelines.len(), "{}", failrag_process::log_events::AGENT_RUNNING);
    let capture_counters = capture_writer.as_ref().map(|w| Arc::clone(&w.counters));
    supervise(cfg, &pipelines, host.as_deref(), capture_counters.as_deref(), &mut reloader, (&stop, &reload));
    tracing::info!("stop requested; finishing windows in flight");
    sd_notify::stopping();
    for p in &pipelines {
        p.log_counters();
    }
    pipelines.into_iter().for_each(CameraPipeline::join);
    if let Some(endpoint) = endpoint {
        if endpoint.handle.join().is_err() {
            tracing::error!("the metrics thread panicked");
        }
    }
    // The pipelines' sinks are gone with their threads; this last one ends the writer after its queue.
    drop(shared.capture);
    if let Some(w) = capture_writer {
        if w.handle.join().is_err() {
            tracing::error!("the capture thread panicked");
        }
        log_capture(&w.counters);
    }
    if let Some(why) = shared.fatal.first() {
        anyhow::bail!("a stage could not go on: {why}");
    }
    tracing::info!("{}", failrag_process::log_events::AGENT_STOPPED);
    Ok(())
}

/// The main loop while the pipelines run: the watchdog (fed only while every pipeline makes progress), the STATUS
/// line, index replacement and the periodic counters.
fn supervise(
    cfg: &AgentConfig,
    pipelines: &[CameraPipeline],
    host: Option<&VlmHost>,
    capture: Option<&CaptureCounters>,
    reloader: &mut IndexReloader,
    (stop, reload): (&std::sync::atomic::AtomicBool, &std::sync::atomic::AtomicBool),
) {
    let started = Instant::now();
    let status = || {
        let cams = pipelines.iter().map(|p| p.status_line(started)).collect::<Vec<_>>().join("; ");
        match host.map(VlmHost::summary) {
            None => format!("{cams}; VLM off"),
            Some(HostSummary::Ready) => format!("{cams}; VLM ready"),
            Some(HostSummary::Unverified) => format!("{cams}; VLM connecting"),
            Some(HostSummary::Open(why)) => format!("{cams}; VLM down ({why}), retrieval-only"),
        }
    };
    sd_notify::ready(&status());
    let watchdog = sd_notify::watchdog_interval();
    let mut wedged: Option<String> = None;
    let stats_every = Duration::from_secs_f64(cfg.stats_every_s.max(1.0));
    let (mut last_stats, mut last_check, mut last_status) = (Instant::now(), Instant::now(), Instant::now());
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(100));
        if let Some(interval) = watchdog {
            // Only a pipeline that makes progress keeps systemd's watchdog fed; a wedged one gets the agent restarted.
            let limit = interval.max(Duration::from_secs(2));
            let health =
                pipelines.iter().try_for_each(|p| p.health(limit).map_err(|why| format!("{}: {why}", p.camera)));
            match (health, &wedged) {
                (Ok(()), None) => sd_notify::watchdog_ping(),
                (Ok(()), Some(_)) => {
                    tracing::info!("every stage makes progress again; feeding the watchdog");
                    wedged = None;
                    sd_notify::watchdog_ping();
                }
                (Err(why), seen) if seen.as_deref() != Some(why.as_str()) => {
                    // Once per state change: systemd restarts the agent when the watchdog interval passes.
                    tracing::error!(
                        "{}: camera {why}; systemd restarts the agent when its watchdog interval passes",
                        failrag_process::log_events::WATCHDOG_STARVED
                    );
                    wedged = Some(why);
                }
                (Err(_), _) => {}
            }
        }
        if last_status.elapsed() >= Duration::from_secs(5) {
            last_status = Instant::now();
            sd_notify::status(&status());
        }
        let forced = reload.swap(false, Ordering::Relaxed);
        if forced || last_check.elapsed() >= Duration::from_secs(1) {
            last_check = Instant::now();
            reloader.poll(forced);
        }
        if last_stats.elapsed() >= stats_every {
            last_stats = Instant::now();
            pipelines.iter().for_each(CameraPipeline::log_counters);
            capture.into_iter().for_each(log_capture);
        }
    }
}

fn log_capture(c: &CaptureCounters) {
    let r = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    tracing::info!(
        windows = r(&c.windows),
        bytes = r(&c.bytes),
        written = r(&c.windows_written),
        revisions = r(&c.revisions_written),
        evicted = r(&c.evicted),
        failed = r(&c.failed),
        dropped = r(&c.dropped),
        "capture counters"
    );
}

/// The VLM host of a config with a `[vlm]` section: the client, its token, and the context budget of the largest
/// camera's chat.
fn vlm_shared(cfg: &AgentConfig, index: &Index, plans: &[CameraPlan]) -> Result<Option<pipeline::VlmShared>> {
    use failrag_vlm::budget::ContextBudget;
    let Some(v) = cfg.vlm.as_ref() else { return Ok(None) };
    let Some(client) = cfg.vlm_client()? else { return Ok(None) };
    let backend = client.backend;
    if let Some(warning) = failrag_vlm::http::plain_http_token_warning(backend.base_url(), client.has_token) {
        tracing::warn!("{warning}");
    }
    let mut budget = ContextBudget::default();
    for plan in plans.iter().filter(|p| p.vlm) {
        let (cam, settings, template) = (&plan.camera, &plan.composition, &plan.template);
        let longest_answer = index
            .records()
            .iter()
            .filter(|r| r.operation == cam.operation)
            .map(|r| r.ground_truth_json.len())
            .max()
            .unwrap_or(0);
        let references = if v.with_context { cam.top_k } else { 0 };
        let prompt_chars = plan.prompt.len();
        // System text ~1 kB + the template twice (as given and as schema) + per reference its answer and a line, and
        // the open-set note when the camera has a threshold.
        let note = if plan.open_set.is_some() { failrag_vlm::prompt::UNMATCHED_NOTE_CHARS } else { 0 };
        let text_chars = 1200 + prompt_chars + 3 * template.text.len() + references * (longest_answer + 250) + note;
        let side = settings.canvas_side.max(if v.with_context { 336 } else { 0 });
        budget = budget.max(ContextBudget {
            image_size: (side, side),
            images: references as u32 + 1,
            text_chars,
            num_predict: v.num_predict,
        });
    }
    let breaker = host::BreakerSettings {
        failures_to_open: v.failures_to_open,
        retry_initial: Duration::from_secs_f64(v.retry_initial_s),
        retry_max: Duration::from_secs_f64(v.retry_max_s.max(v.retry_initial_s)),
    };
    tracing::info!(url = %backend.base_url(), protocol = backend.protocol(), model = %v.model, token = client.has_token, with_context = v.with_context,
        deadline_s = v.deadline_s, "VLM stage configured; probing the host");
    let host = VlmHost::new(backend, v.model.clone(), v.num_ctx, budget, breaker);
    Ok(Some(pipeline::VlmShared { host: Arc::new(host), config: v.clone() }))
}
