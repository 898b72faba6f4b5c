//! Stage 1b, the frame embedder (operations retrieved `frames` or `both`): each sampled frame through the encoder as it
//! arrives, between the intake and the planner.

use super::stage::{spawn, with_queued, PipelineCounters, Shared, Stage};
use crate::pipeline::window::Frame;
use crossbeam_channel::Receiver as DropOldestReceiver;
use failrag_index::Embeddings;
use failrag_method::channel::DropOldestSender;
use std::sync::atomic::Ordering;
use std::sync::Arc;

/// Stage 1b (frame-by-frame retrieval): each sampled frame through the encoder as it arrives, so that at window close
/// only the last frame's embedding and the search remain. Frames that queued up meanwhile (the encoder busy with
/// other cameras, or this camera's rate above what one frame at a time keeps up with) are taken together, up to
/// the encoder's largest batch, and go through the shared frame batcher as one pass where there is one. A frame
/// that fails to embed travels on without an embedding, and its window is then not retrieved (counted as a stage
/// error). With a region of interest the frame is cropped to it first (the intake keeps it whole for the capture
/// store).
pub(super) fn spawn_frame_embedder(
    camera: &str,
    shared: &Shared,
    (embeddings, region): (Embeddings, Option<failrag_index::Region>),
    counters: &Arc<PipelineCounters>,
    frames_rx: DropOldestReceiver<Frame>,
    frames_tx: DropOldestSender<Frame>,
) -> anyhow::Result<Stage> {
    let (embedder, c, cam) = (Arc::clone(&shared.embedder), Arc::clone(counters), camera.to_string());
    let batcher = shared.frame_batcher.clone();
    let most = batcher.as_ref().map_or(1, |_| embedder.max_batch().max(1));
    spawn("frame-embedder", camera, &shared.fatal, move || {
        while let Ok(first) = frames_rx.recv() {
            let frames = with_queued(first, &frames_rx, most);
            let _busy = c.stages.frame_embedder.enter();
            // The intake keeps every frame of a camera retrieved frame by frame.
            let images: Vec<Option<Arc<image::RgbImage>>> = frames
                .iter()
                .map(|frame| {
                    let image = frame.image.as_ref()?;
                    Some(match region {
                        Some(r) => Arc::new(failrag_method::compose::crop(image, &r)),
                        None => Arc::clone(image),
                    })
                })
                .collect();
            let kept: Vec<Arc<image::RgbImage>> = images.iter().flatten().cloned().collect();
            let mut results = match &batcher {
                Some(b) => b.embed_raw(kept),
                None => kept.iter().map(|image| embedder.embed_raw(image)).collect(),
            }
            .into_iter();
            for (mut frame, image) in frames.into_iter().zip(images) {
                let result = match image {
                    Some(_) => results.next().unwrap_or_else(|| Err(anyhow::anyhow!("no embedding came back"))),
                    None => Err(anyhow::anyhow!("the full frame was not kept")),
                };
                match result {
                    Ok(raw) => frame.embedding = Some(Arc::new(embeddings.prepare(raw))),
                    Err(e) => {
                        c.stage_errors.fetch_add(1, Ordering::Relaxed);
                        tracing::error!(camera = %cam, sequence = frame.sequence, "frame embedding failed: {e:#}");
                    }
                }
                frames_tx.send(frame);
            }
        }
    })
}
