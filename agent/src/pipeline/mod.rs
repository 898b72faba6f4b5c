//! One camera's pipeline: six threads joined by drop-oldest channels, and a seventh for the VLM when configured.
//!
//! ```text
//! intake ─frames→ planner ─windows→ compositor ─images→ embedder ─embeddings→ retriever ─verdicts (rev 1)→ publisher
//!                                                                                 └─jobs→ VLM stage ─rev 2→ ┘
//! ```
//!
//! Shutdown flows downstream: when `stop` is set the intake returns, dropping its sender; each later stage drains
//! what it holds, then returns when its input closes. Windows already in flight are finished and published.

mod composite_embedder;
mod compositor;
mod frame_batcher;
mod frame_embedder;
pub mod intake;
pub mod metrics;
pub mod planner;
pub mod publish;
pub mod reload;
mod retriever;
mod stage;
pub mod stage_clock;
pub mod vlm_stage;
pub mod window;

use crate::pipeline::vlm_stage::{CameraVlm, VlmJob};
use anyhow::Result;
use failrag_ipc::clock;
use failrag_method::channel::drop_oldest;
use failrag_method::embedder::verdict_identity;
use failrag_method::plan::CameraPlan;
use failrag_method::retrieve::RetrievalMode;
pub use frame_batcher::FrameBatcher;
use stage::{Composed, Embedded, Outgoing};
pub use stage::{Fatal, IntakeCounters, PipelineCounters, Shared, VlmShared};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;
use window::{Frame, Window};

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

/// This camera's VLM stage settings, if the VLM is configured and enabled for it.
fn camera_vlm(shared: &Shared, plan: &CameraPlan) -> Option<CameraVlm> {
    let v = shared.vlm.as_ref().filter(|_| plan.vlm)?;
    Some(CameraVlm {
        host: Arc::clone(&v.host),
        template: plan.template.clone(),
        prompt: plan.prompt.clone(),
        with_context: v.config.with_context,
        deadline: std::time::Duration::from_secs_f64(v.config.deadline_s),
        generation: failrag_vlm::backend::Generation {
            temperature: v.config.temperature,
            max_tokens: v.config.num_predict,
            seed: 0,
        },
        jpeg_quality: v.config.jpeg_quality,
    })
}

/// Starts the stage threads of one camera as its plan says (resolved by the preflight), upstream last so that no stage sends into a channel nobody reads yet.
pub fn start(plan: CameraPlan, shared: &Shared) -> Result<CameraPipeline> {
    let embeddings = shared.index.current().embeddings();
    let vlm = camera_vlm(shared, &plan);
    let CameraPlan {
        camera, composition, stride, retrieval: mode, frames_weight, open_set, difference, region, ..
    } = plan;
    let n = composition.frames_per_window as usize;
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
    let preparation = intake::Preparation {
        composition: composition.clone(),
        keep_frame: mode.needs_frames() || capture.is_some(),
        region,
    };
    let mut threads = vec![publish::spawn_publisher(&name, shared, &counters, verdicts_rx, capture.clone())?];
    if let Some(vlm) = vlm.clone() {
        threads.push(vlm_stage::spawn_vlm(&name, shared, vlm, &counters, jobs_rx, Arc::clone(&verdicts_tx))?);
    } else {
        drop(jobs_rx);
    }
    let retriever = retriever::Retriever {
        camera: camera.clone(),
        model: verdict_identity(&shared.embedder.identity()),
        grid: (composition.columns, composition.rows),
        vlm,
        mode,
        frames_weight,
        open_set,
        composition: composition.clone(),
        region,
        capture,
    };
    threads.push(retriever::spawn_retriever(retriever, shared, &counters, emb_rx, verdicts_tx, jobs_tx)?);
    let composite = mode != RetrievalMode::Frames;
    threads
        .push(composite_embedder::spawn_embedder(&name, shared, embeddings, composite, &counters, images_rx, emb_tx)?);
    threads.push(compositor::spawn_compositor(
        &name,
        &shared.fatal,
        composition.clone(),
        difference,
        &counters,
        windows_rx,
        images_tx,
    )?);
    // Frame by frame, the planner takes its frames from the frame embedder, which sits between it and the intake.
    let (planner_rx, frame_embedder) = if mode.needs_frames() {
        (embedded_frames_rx, Some((frames_rx, embedded_frames_tx)))
    } else {
        drop((embedded_frames_tx, embedded_frames_rx));
        (frames_rx, None)
    };
    threads.push(planner::spawn_planner(
        &name,
        &shared.fatal,
        (n, stride),
        camera.rate_hz,
        &counters,
        planner_rx,
        windows_tx,
    )?);
    if let Some((rx, tx)) = frame_embedder {
        threads.push(frame_embedder::spawn_frame_embedder(&name, shared, (embeddings, region), &counters, rx, tx)?);
    }
    threads.push(intake::spawn_intake(&name, camera.rate_hz, preparation, shared, &counters, frames_tx)?);
    tracing::info!(camera = %name, operation = %camera.operation, rate_hz = camera.rate_hz,
        frames_per_window = n, stride, embeddings = embeddings.name(), retrieval = mode.name(), grid = %format!("{}x{}", composition.columns, composition.rows),
        open_set_max_distance = ?open_set, difference, region = %region.map(|r| r.to_string()).unwrap_or_else(|| "whole frame".into()),
        "pipeline started");
    Ok(CameraPipeline { camera: name, counters, threads })
}
