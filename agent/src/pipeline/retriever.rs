//! Stage 5, the retriever: the nearest labelled scenarios of each embedded window, the retrieval-only verdict
//! (revision 1, always published), and with a VLM the job for the VLM stage. It also hands the window to the capture
//! store, before its first revision, so that the store knows the window when the revision comes.

use super::stage::{ms_since, spawn, Embedded, Outgoing, PipelineCounters, Shared, Stage};
use crate::pipeline::vlm_stage::{self, CameraVlm, VlmJob};
use anyhow::{bail, Result};
use crossbeam_channel::Receiver as DropOldestReceiver;
use failrag_index::{CompositionSettings, Index};
use failrag_ipc::verdict::VERDICT_SCHEMA_VERSION;
use failrag_ipc::{IndexIdentity, Mode, StageLatencies, Status, Verdict, VlmOutcome, VlmState, WindowSpan};
use failrag_method::channel::DropOldestSender;
use failrag_method::config::CameraConfig;
use failrag_method::retrieve::{
    apply_open_set, retrieve_window, vote_weighted, RetrievalMode, WindowQuery, LIVE_ALIGNMENT,
};
use failrag_vlm::overall_status;
use failrag_vlm::prompt::ReferenceExample;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

/// What the retriever of one camera needs besides its channels.
pub(super) struct Retriever {
    pub(super) camera: CameraConfig,
    pub(super) model: failrag_ipc::ModelIdentity,
    pub(super) grid: (u32, u32),
    pub(super) vlm: Option<CameraVlm>,
    pub(super) mode: RetrievalMode,
    pub(super) frames_weight: f32,
    /// The open-set threshold: beyond it, nothing in memory matched.
    pub(super) open_set: Option<f32>,
    pub(super) composition: CompositionSettings,
    /// The region every frame is cropped to (recorded with a captured window).
    pub(super) region: Option<failrag_index::Region>,
    /// Where the window's images go for review, if this camera's windows are captured.
    pub(super) capture: Option<Arc<crate::operator::capture::CaptureSink>>,
}

/// Stage 5: the nearest references, the retrieval-only verdict (revision 1), and with a VLM the job for stage 5b.
pub(super) fn spawn_retriever(
    r: Retriever,
    shared: &Shared,
    counters: &Arc<PipelineCounters>,
    emb_rx: DropOldestReceiver<Embedded>,
    verdicts_tx: Arc<DropOldestSender<Outgoing>>,
    jobs_tx: crossbeam_channel::Sender<VlmJob>,
) -> anyhow::Result<Stage> {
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
            let query = WindowQuery { composite: &embedded.embedding, frames: &frames, alignment: LIVE_ALIGNMENT };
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
            let verdict = retrieval_verdict(&index, cam, &r.model, &embedded, references, retrieve_ms, r.open_set);
            let mut verdict = match verdict {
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
            if let Some(closed) = hand_over(job, &jobs_tx, outcome(VlmState::Superseded, String::new())) {
                verdicts_tx.send((closed, last_capture_mono_ns));
            }
        }
    })
}

/// Hands a window to the VLM stage. A stage that is not taking windows (wedged with its queue full, or gone) must not
/// leave the window without its final revision: it is closed at once as superseded, and that revision returned.
fn hand_over(job: VlmJob, jobs_tx: &crossbeam_channel::Sender<VlmJob>, mut superseded: VlmOutcome) -> Option<Verdict> {
    match jobs_tx.try_send(job) {
        Ok(()) => None,
        Err(crossbeam_channel::TrySendError::Full(job) | crossbeam_channel::TrySendError::Disconnected(job)) => {
            superseded.state = VlmState::Superseded;
            superseded.detail = "the VLM stage is not taking windows".into();
            Some(vlm_stage::close_window(job.verdict, superseded))
        }
    }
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
        difference: embedded.composed.encoded.is_some(),
        region: r.region,
    };
    CaptureEvent::Window(Box::new(WindowCapture {
        meta,
        composite: embedded.composed.encoder_image().clone(),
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
    open_set: Option<f32>,
) -> Result<Verdict> {
    let window = &embedded.composed.window;
    let (first, last) = match (window.frames.first(), window.frames.last()) {
        (Some(f), Some(l)) => (f, l),
        _ => bail!("empty window"),
    };
    let (mut objects, mut retrieval) = vote_weighted(index, &references, cam.unknown_margin, cam.vote)?;
    if let Some(max_distance) = open_set {
        apply_open_set(&references, max_distance, &mut objects, retrieval.as_mut());
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn job(window_id: u64) -> VlmJob {
        let now = Instant::now();
        let mut verdict = crate::pipeline::stage::test_verdict(window_id);
        verdict.is_final = false;
        VlmJob {
            verdict,
            image: image::RgbImage::new(4, 4),
            grid: (1, 1),
            references: vec![],
            deadline: now,
            started: now,
            last_capture_mono_ns: 0,
        }
    }

    fn superseded() -> VlmOutcome {
        VlmOutcome {
            state: VlmState::Pending,
            detail: String::new(),
            model: "m".into(),
            with_context: true,
            requests: 0,
        }
    }

    /// A wedged VLM stage (its two places taken) or a stopped one costs the window its VLM answer, never its final
    /// revision.
    #[test]
    fn a_window_the_vlm_stage_cannot_take_is_closed_as_superseded() {
        let (tx, rx) = crossbeam_channel::bounded(2);
        assert!(hand_over(job(1), &tx, superseded()).is_none());
        assert!(hand_over(job(2), &tx, superseded()).is_none());
        let closed = hand_over(job(3), &tx, superseded()).expect("the third is not taken");
        assert_eq!((closed.window_id, closed.revision, closed.is_final), (3, 2, true));
        let vlm = closed.vlm.expect("outcome");
        assert_eq!((vlm.state, vlm.requests, vlm.model.as_str()), (VlmState::Superseded, 0, "m"));
        let queued: Vec<u64> = rx.try_iter().map(|j| j.verdict.window_id).collect();
        assert_eq!(queued, [1, 2], "the queued windows keep their places");
        drop(rx);
        let closed = hand_over(job(4), &tx, superseded()).expect("a stage that is gone takes nothing");
        assert_eq!((closed.window_id, closed.vlm.map(|o| o.state)), (4, Some(VlmState::Superseded)));
    }
}
