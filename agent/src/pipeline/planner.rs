//! Stage 2, the view planner's loop: sampled frames into windows by the rules of [`super::window`] (tumbling, or
//! one every `stride` frames; a stream break discards the window in progress).

use super::stage::{spawn, Fatal, PipelineCounters, Stage};
use super::window::{Frame, RateGate, Window, WindowAssembler};
use crossbeam_channel::Receiver as DropOldestReceiver;
use failrag_method::channel::DropOldestSender;
use std::sync::atomic::Ordering;
use std::sync::Arc;
/// Stage 2: sampled frames into tumbling windows of `n`; a stream break discards the window in progress.
pub(super) fn spawn_planner(
    camera: &str,
    fatal: &Arc<Fatal>,
    (n, stride): (usize, usize),
    rate_hz: f32,
    counters: &Arc<PipelineCounters>,
    frames_rx: DropOldestReceiver<Frame>,
    windows_tx: DropOldestSender<Window>,
) -> anyhow::Result<Stage> {
    let (c, cam) = (Arc::clone(counters), camera.to_string());
    let period_ns = RateGate::new(rate_hz).period_ns();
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
