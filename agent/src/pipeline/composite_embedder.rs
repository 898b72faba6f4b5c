//! Stage 4, the composite embedder: each composed window through the encoder (skipped, and handed on, where an
//! operation retrieves frame by frame only).

use super::stage::{ms_since, spawn, Composed, Embedded, PipelineCounters, Shared, Stage};
use crossbeam_channel::Receiver as DropOldestReceiver;
use failrag_index::Embeddings;
use failrag_method::channel::DropOldestSender;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

/// Stage 4: the composed image through the encoder, prepared as the index's vectors are (the reloader refuses an
/// index prepared otherwise).
pub(super) fn spawn_embedder(
    camera: &str,
    shared: &Shared,
    embeddings: Embeddings,
    composite: bool,
    counters: &Arc<PipelineCounters>,
    images_rx: DropOldestReceiver<Composed>,
    emb_tx: DropOldestSender<Embedded>,
) -> anyhow::Result<Stage> {
    let (embedder, c, cam) = (Arc::clone(&shared.embedder), Arc::clone(counters), camera.to_string());
    let throttle = crate::test_hooks::test_embed_delay();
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
            match embedder.embed(composed.encoder_image(), embeddings) {
                Ok(embedding) => emb_tx.send(Embedded { composed, embedding, embed_ms: ms_since(t) }),
                Err(e) => {
                    c.stage_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::error!(camera = %cam, window = composed.window.id, "embedding failed: {e:#}");
                }
            }
        }
    })
}
