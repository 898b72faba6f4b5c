//! One camera's VLM stage: refines retrieval-only verdicts into VLM verdicts, one window at a time.
//!
//! The retriever publishes revision 1 (retrieval-only, `vlm.state = pending`) and hands the window here. This stage
//! publishes revision 2 of the same window, which is final: the VLM's answer (mode `vlm`), or the retrieval-only
//! answer again with the reason the VLM gave none (timeout, refused, invalid answer, circuit open, …), by the
//! window's deadline at the latest.
//!
//! At most one call is in flight and one window waits. A window that arrives while another waits takes its place;
//! the waiting one is closed as `superseded` (the VLM always works on the newest window, as the drop-oldest channels
//! before it do). Nothing queues without bound.

use crate::pipeline::stage_clock::StageClock;
use crossbeam_channel::{Receiver, Sender};
use failrag_ipc::{Mode, Verdict, VlmOutcome, VlmState};
use failrag_vlm::client::{chat_body, ChatAnswer, ChatEvent, ChatOptions, VlmError};
use failrag_vlm::host::VlmHost;
use failrag_vlm::prompt::{self, ReferenceExample, WindowDescription};
use failrag_vlm::{overall_status, AnswerTemplate};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A window handed to the VLM stage.
pub struct VlmJob {
    /// Revision 1, as published.
    pub verdict: Verdict,
    pub image: image::RgbImage,
    pub grid: (u32, u32),
    pub references: Vec<ReferenceExample>,
    pub deadline: Instant,
    pub started: Instant,
    pub last_capture_mono_ns: u64,
}

/// The operation's VLM settings for one camera.
#[derive(Clone)]
pub struct CameraVlm {
    pub host: Arc<VlmHost>,
    pub template: AnswerTemplate,
    pub prompt: String,
    pub with_context: bool,
    pub deadline: Duration,
    pub options: ChatOptions,
    pub jpeg_quality: u8,
}

/// Where finished revisions go: the camera's verdict publisher.
pub type VerdictSink = Box<dyn Fn(Verdict, u64) + Send>;

/// Runs until `jobs` closes.
/// When `stop` is set, a call in flight is abandoned so that shutdown never waits for a slow host: its window is
/// closed at once with the retrieval-only answer.
/// `clock` shows the watchdog when the stage is on a window.
pub fn run(
    camera: &str,
    vlm: &CameraVlm,
    jobs: Receiver<VlmJob>,
    publish: VerdictSink,
    stop: Arc<AtomicBool>,
    clock: &StageClock,
) {
    let mut waiting: Option<VlmJob> = None;
    loop {
        let job = match waiting.take() {
            Some(j) => j,
            None => match jobs.recv() {
                Ok(j) => j,
                Err(_) => return,
            },
        };
        let _busy = clock.enter();
        let mut queue = Queue { camera, jobs: &jobs, waiting: &mut waiting, publish: &publish, stop: &stop };
        let outcome = refine(vlm, &job, &mut queue);
        finish(camera, vlm, job, outcome, &publish);
    }
}

/// The result of one window's VLM stage.
enum Outcome {
    Answer {
        objects: std::collections::BTreeMap<String, failrag_ipc::ObjectVerdict>,
        requests: u32,
        answer: ChatAnswer,
    },
    NoAnswer {
        state: VlmState,
        detail: String,
        requests: u32,
    },
}

/// What a call in flight keeps serving: newer windows arrive, a waiting one may be superseded, a stop requested.
struct Queue<'a> {
    camera: &'a str,
    jobs: &'a Receiver<VlmJob>,
    waiting: &'a mut Option<VlmJob>,
    publish: &'a VerdictSink,
    stop: &'a AtomicBool,
}

fn refine(vlm: &CameraVlm, job: &VlmJob, queue: &mut Queue<'_>) -> Outcome {
    let camera = queue.camera;
    if Instant::now() >= job.deadline {
        let detail = "the window's deadline passed before its VLM call could start".to_string();
        return Outcome::NoAnswer { state: VlmState::Timeout, detail, requests: 0 };
    }
    let num_ctx = match vlm.host.admit() {
        Ok(n) => n,
        Err((state, detail)) => return Outcome::NoAnswer { state, detail, requests: 0 },
    };
    let jpeg = match failrag_method::files::encode_jpeg(&job.image, vlm.jpeg_quality) {
        Ok(j) => j,
        // Cannot happen for an RGB image in memory; recorded rather than unwrapped.
        Err(e) => {
            return Outcome::NoAnswer {
                state: VlmState::Refused,
                detail: format!("encoding the window as JPEG: {e}"),
                requests: 0,
            }
        }
    };
    let refs: &[ReferenceExample] = if vlm.with_context { &job.references } else { &[] };
    let desc = WindowDescription {
        camera,
        operation: &job.verdict.operation,
        frames: job.verdict.window.frames as usize,
        columns: job.grid.0,
        rows: job.grid.1,
        rate_hz: job.verdict.window.rate_hz,
    };
    let mut chat = prompt::messages(&vlm.prompt, &vlm.template, &desc, jpeg, refs);
    let options = ChatOptions { num_ctx, ..vlm.options.clone() };
    let schema = vlm.template.json_schema();
    for attempt in 1..=2u32 {
        let body = chat_body(&vlm.host.model, &chat, &schema, &options);
        match call(vlm, body, job.deadline, queue) {
            Ok(answer) => {
                vlm.host.report_success();
                match vlm.template.validate(&answer.content) {
                    Ok(objects) => return Outcome::Answer { objects, requests: attempt, answer },
                    Err(error) if attempt == 1 => {
                        tracing::warn!(
                            camera,
                            window = job.verdict.window_id,
                            "VLM answer invalid, asking once more: {error}"
                        );
                        chat = prompt::repair(chat, &answer.content, &error);
                    }
                    Err(error) => {
                        return Outcome::NoAnswer { state: VlmState::InvalidAnswer, detail: error, requests: attempt };
                    }
                }
            }
            Err(CallError::Stopping) => {
                let detail = "the agent stopped before the VLM answered".to_string();
                return Outcome::NoAnswer { state: VlmState::Timeout, detail, requests: attempt };
            }
            Err(CallError::Vlm(e)) => {
                vlm.host.report_failure(&e);
                return Outcome::NoAnswer { state: e.state(), detail: e.to_string(), requests: attempt };
            }
        }
    }
    Outcome::NoAnswer { state: VlmState::InvalidAnswer, detail: "no valid answer".into(), requests: 2 }
}

/// One streamed call on its own thread. The stage thread enforces the window's deadline and the idle limit between
/// chunks, and keeps taking new windows meanwhile. An abandoned call's thread ends by ureq's global timeout, which
/// is the same deadline.
fn call(vlm: &CameraVlm, body: Vec<u8>, deadline: Instant, queue: &mut Queue<'_>) -> Result<ChatAnswer, CallError> {
    let camera = queue.camera;
    let (tx, rx): (Sender<ChatEvent>, Receiver<ChatEvent>) = crossbeam_channel::unbounded();
    let client = vlm.host.client.clone();
    let spawned = std::thread::Builder::new().name(format!("vlm-call-{camera}")).spawn(move || {
        let send = |e: ChatEvent| {
            let _ = tx.send(e);
        };
        let result = client.chat_stream(&body, deadline, &send);
        send(ChatEvent::Done(result));
    });
    if let Err(e) = spawned {
        return Err(VlmError::Unreachable(format!("cannot start the call thread: {e}")).into());
    }
    let timeouts = vlm.host.client.timeouts;
    let mut first_byte = false;
    let mut last_progress = Instant::now();
    loop {
        if queue.stop.load(Ordering::Relaxed) {
            return Err(CallError::Stopping);
        }
        let now = Instant::now();
        if now >= deadline {
            let d = vlm.deadline.as_secs_f64();
            return Err(VlmError::Timeout(format!("no answer within the window's deadline of {d:.1} s")).into());
        }
        let idle_limit = if first_byte { timeouts.between_chunks } else { timeouts.first_byte };
        if now.duration_since(last_progress) >= idle_limit {
            let what = if first_byte { "between two chunks" } else { "before the first byte" };
            return Err(
                VlmError::Timeout(format!("nothing received for {:.1} s {what}", idle_limit.as_secs_f64())).into()
            );
        }
        let wait =
            (last_progress + idle_limit).min(deadline).saturating_duration_since(now).min(Duration::from_millis(250));
        crossbeam_channel::select! {
            recv(rx) -> event => match event {
                Ok(ChatEvent::FirstByte) => { first_byte = true; last_progress = Instant::now(); }
                Ok(ChatEvent::Chunk) => last_progress = Instant::now(),
                Ok(ChatEvent::Done(result)) => return result.map_err(CallError::Vlm),
                Err(_) => return Err(VlmError::Stream("the call thread ended without a result".into()).into()),
            },
            recv(queue.jobs) -> newer => {
                if let Ok(newer) = newer {
                    if let Some(old) = queue.waiting.replace(newer) {
                        finish(camera, vlm, old, Outcome::NoAnswer {
                            state: VlmState::Superseded,
                            detail: "a newer window arrived while this one waited for the VLM".into(),
                            requests: 0,
                        }, queue.publish);
                    }
                }
            },
            default(wait) => {}
        }
    }
}

enum CallError {
    Vlm(VlmError),
    Stopping,
}

impl From<VlmError> for CallError {
    fn from(e: VlmError) -> Self {
        Self::Vlm(e)
    }
}

fn finish(camera: &str, vlm: &CameraVlm, job: VlmJob, outcome: Outcome, publish: &VerdictSink) {
    let mut v = job.verdict;
    v.revision = 2;
    v.is_final = true;
    v.latency.vlm_ms = Some(job.started.elapsed().as_secs_f32() * 1000.0);
    let model = vlm.host.model.clone();
    match outcome {
        Outcome::Answer { objects, requests, answer } => {
            v.mode = Mode::Vlm;
            v.overall_status = overall_status(&objects);
            v.objects = objects;
            let detail = match (answer.prompt_eval_count, answer.eval_count) {
                (Some(p), Some(e)) => format!("{p} prompt tokens, {e} answer tokens"),
                _ => String::new(),
            };
            tracing::debug!(camera, window = v.window_id, status = ?v.overall_status, vlm_ms = v.latency.vlm_ms,
                requests, "VLM verdict");
            v.vlm =
                Some(VlmOutcome { state: VlmState::Answered, detail, model, with_context: vlm.with_context, requests });
        }
        Outcome::NoAnswer { state, detail, requests } => {
            // Per window at debug: the publisher's verdict line carries the state, and a failing host is reported once
            // by the breaker (warn), not once per window.
            tracing::debug!(
                camera,
                window = v.window_id,
                vlm = state.name(),
                "no VLM verdict, retrieval-only stands: {detail}"
            );
            v.vlm = Some(VlmOutcome { state, detail, model, with_context: vlm.with_context, requests });
        }
    }
    publish(v, job.last_capture_mono_ns);
}
