//! Stage 3, the compositor: a window's tiles placed in time order on the canvas the index was built with (and, where
//! the index composes the operation of frame differences, the differences' composite for the encoder).

use super::stage::{ms_since, spawn, Composed, Fatal, PipelineCounters, Stage};
use crate::pipeline::window::Window;
use crossbeam_channel::Receiver as DropOldestReceiver;
use failrag_index::CompositionSettings;
use failrag_method::channel::DropOldestSender;
use failrag_method::compose::{compose_tiles, compose_tiles_as};
use std::sync::Arc;
use std::time::Instant;

/// Stage 3: a window's frames tiled into the time-sequence image.
pub(super) fn spawn_compositor(
    camera: &str,
    fatal: &Arc<Fatal>,
    settings: CompositionSettings,
    difference: bool,
    counters: &Arc<PipelineCounters>,
    windows_rx: DropOldestReceiver<Window>,
    images_tx: DropOldestSender<Composed>,
) -> anyhow::Result<Stage> {
    let c = Arc::clone(counters);
    spawn("compositor", camera, fatal, move || {
        for window in windows_rx.iter() {
            let _busy = c.stages.compositor.enter();
            let t = Instant::now();
            // The tiles are ready (the intake made them as the frames came): only their placing is left.
            let tiles: Vec<&image::RgbImage> = window.frames.iter().map(|f| f.tile.as_ref()).collect();
            let image = compose_tiles(&tiles, &settings);
            let encoded = difference.then(|| compose_tiles_as(&tiles, &settings, true));
            images_tx.send(Composed { window, image, encoded, compose_ms: ms_since(t) });
        }
    })
}
