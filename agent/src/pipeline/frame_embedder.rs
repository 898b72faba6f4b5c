//! Stage 1b, the frame embedder (operations retrieved `frames` or `both`): each sampled frame through the encoder as it
//! arrives, between the intake and the planner.

use super::stage::{spawn, PipelineCounters, Shared, Stage};
use crate::pipeline::window::Frame;
use crossbeam_channel::Receiver as DropOldestReceiver;
use failrag_index::Embeddings;
use failrag_method::channel::DropOldestSender;
use std::sync::atomic::Ordering;
use std::sync::Arc;

/// Stage 1b (frame-by-frame retrieval): each sampled frame through the encoder as it arrives, so that at window close
/// only the last frame's embedding and the search remain. A frame that fails to embed travels on without one, and
/// its window is then not retrieved (counted as a stage error). With a region of interest the frame is cropped to it
/// first (the intake keeps it whole for the capture store).
pub(super) fn spawn_frame_embedder(
    camera: &str,
    shared: &Shared,
    (embeddings, region): (Embeddings, Option<failrag_index::Region>),
    counters: &Arc<PipelineCounters>,
    frames_rx: DropOldestReceiver<Frame>,
    frames_tx: DropOldestSender<Frame>,
) -> anyhow::Result<Stage> {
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
            let cropped = region.map(|r| failrag_method::compose::crop(image, &r));
            match embedder.embed(cropped.as_ref().unwrap_or(image), embeddings) {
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
