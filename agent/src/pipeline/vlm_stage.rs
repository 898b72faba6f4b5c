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

use super::stage::{spawn, Outgoing, PipelineCounters, Shared, Stage};
use crate::pipeline::stage_clock::StageClock;
use crossbeam_channel::{Receiver, Sender};
use failrag_ipc::{Mode, Verdict, VlmOutcome, VlmState};
use failrag_method::channel::DropOldestSender;
use failrag_vlm::backend::{ChatAnswer, ChatEvent, ChatRequest, Generation, VlmError};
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
    pub generation: Generation,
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
    let context_tokens = match vlm.host.admit() {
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
        unmatched: job.verdict.retrieval.as_ref().and_then(|r| r.open_set.as_ref()).filter(|o| !o.matched).map(|o| {
            prompt::Unmatched {
                nearest_scenario: &o.nearest_scenario,
                distance: o.nearest_distance,
                max_distance: o.max_distance,
            }
        }),
    };
    let mut chat = prompt::messages(&vlm.prompt, &vlm.template, &desc, jpeg, refs);
    let schema = vlm.template.json_schema();
    for attempt in 1..=2u32 {
        let request = ChatRequest {
            model: &vlm.host.model,
            messages: &chat,
            schema: &schema,
            generation: &vlm.generation,
            context_tokens,
        };
        let body = vlm.host.backend.chat_body(&request);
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
                        chat = prompt::repair(chat, &answer.content, &error.to_string());
                    }
                    Err(error) => {
                        let detail = error.to_string();
                        return Outcome::NoAnswer { state: VlmState::InvalidAnswer, detail, requests: attempt };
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
    let backend = Arc::clone(&vlm.host.backend);
    let spawned = std::thread::Builder::new().name(format!("vlm-call-{camera}")).spawn(move || {
        let send = |e: ChatEvent| {
            let _ = tx.send(e);
        };
        let result = backend.chat_stream(&body, deadline, &send);
        send(ChatEvent::Done(result));
    });
    if let Err(e) = spawned {
        return Err(VlmError::Unreachable(format!("cannot start the call thread: {e}")).into());
    }
    let timeouts = vlm.host.backend.timeouts();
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

/// Revision 2 of a window, its final one, with what the VLM stage made of it: the one place a window is closed,
/// whether the VLM answered, gave no answer, or never got the window (superseded before its call).
pub fn close_window(mut revision_1: Verdict, outcome: VlmOutcome) -> Verdict {
    revision_1.revision = 2;
    revision_1.is_final = true;
    revision_1.vlm = Some(outcome);
    revision_1
}

fn finish(camera: &str, vlm: &CameraVlm, job: VlmJob, outcome: Outcome, publish: &VerdictSink) {
    let mut v = job.verdict;
    v.latency.vlm_ms = Some(job.started.elapsed().as_secs_f32() * 1000.0);
    let model = vlm.host.model.clone();
    let outcome = match outcome {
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
            VlmOutcome { state: VlmState::Answered, detail, model, with_context: vlm.with_context, requests }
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
            VlmOutcome { state, detail, model, with_context: vlm.with_context, requests }
        }
    };
    publish(close_window(v, outcome), job.last_capture_mono_ns);
}

/// Stage 5b: the VLM's answer (revision 2) by the window's deadline.
pub(super) fn spawn_vlm(
    camera: &str,
    shared: &Shared,
    vlm: CameraVlm,
    counters: &Arc<PipelineCounters>,
    jobs_rx: crossbeam_channel::Receiver<VlmJob>,
    verdicts_tx: Arc<DropOldestSender<Outgoing>>,
) -> anyhow::Result<Stage> {
    let (cam, stop, c) = (camera.to_string(), Arc::clone(&shared.stop), Arc::clone(counters));
    // A window's call ends by its deadline; the slack covers the repair request's JSON work and the publish.
    c.stages.vlm.set_allowance(vlm.deadline + std::time::Duration::from_secs(2));
    spawn("vlm", camera, &shared.fatal, move || {
        let publish = Box::new(move |v, mono| verdicts_tx.send((v, mono)));
        crate::pipeline::vlm_stage::run(&cam, &vlm, jobs_rx, publish, stop, &c.stages.vlm);
    })
}

#[cfg(test)]
mod tests {
    //! The stage's rules over its channels, with a scripted backend in place of a server: the deadline, the one
    //! repair, superseding the waiting window, revision numbering, and a stop abandoning a call.
    use super::*;
    use failrag_ipc::Status;
    use failrag_vlm::backend::{ServerInfo, Timeouts, VlmBackend};
    use failrag_vlm::budget::ContextBudget;
    use failrag_vlm::host::BreakerSettings;
    use std::sync::Mutex;

    const TEMPLATE: &str = r#"{"payload": {"status": "normal | anomalous | unknown", "sub_failure": "none | dropped", "reason": "text"},
        "overall_operation": {"status": "normal | anomalous | unknown", "sub_failure": "free text", "reason": "text"}}"#;
    const ANOMALOUS: &str = r#"{"payload": {"status": "anomalous", "sub_failure": "dropped", "reason": "fell"},
        "overall_operation": {"status": "anomalous", "sub_failure": "dropped", "reason": "box fell"}}"#;

    /// What the scripted server does with one call.
    #[derive(Clone)]
    enum Reply {
        Answer(&'static str),
        /// Sends the first byte, then nothing until the call's deadline.
        Hang,
        /// Waits for the test's go before answering.
        Gated(&'static str, Receiver<()>),
    }

    struct Scripted {
        replies: Mutex<Vec<Reply>>,
        calls: Mutex<Vec<String>>,
    }

    impl Scripted {
        fn new(replies: Vec<Reply>) -> Arc<Self> {
            Arc::new(Self { replies: Mutex::new(replies), calls: Mutex::new(Vec::new()) })
        }
        fn calls(&self) -> Vec<String> {
            self.calls.lock().expect("lock").clone()
        }
    }

    impl VlmBackend for Scripted {
        fn protocol(&self) -> &'static str {
            "scripted"
        }
        fn base_url(&self) -> &str {
            "scripted://"
        }
        fn timeouts(&self) -> Timeouts {
            let s = Duration::from_secs(30);
            Timeouts { connect: s, first_byte: s, between_chunks: s, metadata: s }
        }
        fn probe(&self, _model: &str) -> Result<ServerInfo, VlmError> {
            Ok(ServerInfo { version: "0.0.0".into(), context_limit: None })
        }
        fn context_for(&self, _budget: &ContextBudget, _server: &ServerInfo) -> u32 {
            4096
        }
        fn warm_up(&self, _model: &str, _context_tokens: u32) -> Result<(), VlmError> {
            Ok(())
        }
        fn chat_body(&self, request: &ChatRequest<'_>) -> Vec<u8> {
            // The last message is the live window's (or the repair request): enough to tell calls apart.
            let last = request.messages.last().map(|m| m.content.clone()).unwrap_or_default();
            format!("{}|{}", request.context_tokens, last).into_bytes()
        }
        fn chat_stream(
            &self,
            body: &[u8],
            deadline: Instant,
            events: &dyn Fn(ChatEvent),
        ) -> Result<ChatAnswer, VlmError> {
            self.calls.lock().expect("lock").push(String::from_utf8_lossy(body).into_owned());
            let reply = {
                let mut r = self.replies.lock().expect("lock");
                if r.is_empty() {
                    return Err(VlmError::Server { status: 500, message: "script exhausted".into() });
                }
                r.remove(0)
            };
            events(ChatEvent::FirstByte);
            let content = match reply {
                Reply::Answer(c) => c,
                Reply::Hang => {
                    std::thread::sleep(deadline.saturating_duration_since(Instant::now()) + Duration::from_millis(50));
                    return Err(VlmError::Timeout("the scripted server hung".into()));
                }
                Reply::Gated(c, go) => {
                    let _ = go.recv_timeout(Duration::from_secs(10));
                    c
                }
            };
            events(ChatEvent::Chunk);
            Ok(ChatAnswer { content: content.into(), done_reason: "stop".into(), ..ChatAnswer::default() })
        }
    }

    fn camera_vlm(backend: Arc<Scripted>, deadline: Duration) -> CameraVlm {
        let budget = ContextBudget { image_size: (64, 64), images: 1, text_chars: 1000, num_predict: 256 };
        let breaker = BreakerSettings {
            failures_to_open: 3,
            retry_initial: Duration::from_secs(1),
            retry_max: Duration::from_secs(2),
        };
        let host = Arc::new(VlmHost::new(backend, "scripted-vl".into(), 0, budget, breaker));
        assert!(host.probe_if_due(), "the first probe runs");
        assert_eq!(host.admit(), Ok(4096), "the host is ready with the backend's context");
        CameraVlm {
            host,
            template: AnswerTemplate::parse(TEMPLATE).expect("template"),
            prompt: "Watch the box.".into(),
            with_context: true,
            deadline,
            generation: Generation { temperature: 0.0, max_tokens: 256, seed: 1 },
            jpeg_quality: 80,
        }
    }

    fn job(window_id: u64, deadline: Duration) -> VlmJob {
        let mut verdict = crate::pipeline::stage::test_verdict(window_id);
        verdict.is_final = false;
        verdict.vlm = Some(VlmOutcome {
            state: VlmState::Pending,
            detail: String::new(),
            model: String::new(),
            with_context: true,
            requests: 0,
        });
        let now = Instant::now();
        VlmJob {
            verdict,
            image: image::RgbImage::new(32, 32),
            grid: (2, 2),
            references: vec![],
            deadline: now + deadline,
            started: now,
            last_capture_mono_ns: window_id * 10,
        }
    }

    /// Runs the stage on its own thread; returns the job sender, the published revisions and the stage's thread.
    struct Running {
        jobs: Sender<VlmJob>,
        published: Receiver<(Verdict, u64)>,
        stop: Arc<AtomicBool>,
        thread: std::thread::JoinHandle<()>,
    }

    fn start(vlm: CameraVlm) -> Running {
        let (jobs, jobs_rx) = crossbeam_channel::bounded(1);
        let (out, published) = crossbeam_channel::unbounded();
        let stop = Arc::new(AtomicBool::new(false));
        let s = Arc::clone(&stop);
        let thread = std::thread::spawn(move || {
            let clock = StageClock::new("vlm");
            let publish: VerdictSink = Box::new(move |v, mono| {
                let _ = out.send((v, mono));
            });
            run("cell1", &vlm, jobs_rx, publish, s, &clock);
        });
        Running { jobs, published, stop, thread }
    }

    fn next(r: &Running) -> Verdict {
        r.published.recv_timeout(Duration::from_secs(10)).expect("a revision within 10 s").0
    }

    fn state(v: &Verdict) -> VlmState {
        v.vlm.as_ref().expect("a vlm outcome").state
    }

    #[test]
    fn an_answer_is_revision_2_final_in_vlm_mode() {
        let backend = Scripted::new(vec![Reply::Answer(ANOMALOUS)]);
        let r = start(camera_vlm(Arc::clone(&backend), Duration::from_secs(5)));
        r.jobs.send(job(7, Duration::from_secs(5))).expect("send");
        let v = r.published.recv_timeout(Duration::from_secs(10)).expect("revision 2");
        assert_eq!(v.1, 70, "the window's capture time travels with it");
        let v = v.0;
        assert_eq!((v.window_id, v.revision, v.is_final), (7, 2, true));
        assert_eq!(v.mode, Mode::Vlm);
        assert_eq!(v.overall_status, Status::Anomalous, "the VLM's answer replaces retrieval's normal");
        assert_eq!(v.objects["payload"].sub_failure, "dropped");
        let outcome = v.vlm.expect("outcome");
        assert_eq!((outcome.state, outcome.requests, outcome.model.as_str()), (VlmState::Answered, 1, "scripted-vl"));
        assert!(v.latency.vlm_ms.is_some());
        assert!(backend.calls()[0].starts_with("4096|"), "the call carries the probe's context: {:?}", backend.calls());
        drop(r.jobs);
        r.thread.join().expect("the stage ends when its jobs close");
    }

    #[test]
    fn an_invalid_answer_is_repaired_once_then_given_up() {
        let backend = Scripted::new(vec![Reply::Answer("{\"payload\": 3}"), Reply::Answer(ANOMALOUS)]);
        let r = start(camera_vlm(Arc::clone(&backend), Duration::from_secs(5)));
        r.jobs.send(job(1, Duration::from_secs(5))).expect("send");
        let v = next(&r);
        assert_eq!((state(&v), v.vlm.as_ref().map(|o| o.requests)), (VlmState::Answered, Some(2)));
        assert_eq!(backend.calls().len(), 2);
        assert_ne!(backend.calls()[0], backend.calls()[1], "the second request asks for the repair");

        let backend = Scripted::new(vec![Reply::Answer("not json"), Reply::Answer("still not json")]);
        let r = start(camera_vlm(Arc::clone(&backend), Duration::from_secs(5)));
        r.jobs.send(job(2, Duration::from_secs(5))).expect("send");
        let v = next(&r);
        assert_eq!((v.revision, v.is_final, v.mode), (2, true, Mode::RetrievalOnly));
        assert_eq!(state(&v), VlmState::InvalidAnswer);
        assert_eq!(v.overall_status, Status::Normal, "retrieval's answer stands");
        assert_eq!(backend.calls().len(), 2, "one repair, not more");
    }

    #[test]
    fn a_hung_server_closes_the_window_by_its_deadline() {
        let backend = Scripted::new(vec![Reply::Hang]);
        let r = start(camera_vlm(backend, Duration::from_millis(400)));
        let sent = Instant::now();
        r.jobs.send(job(3, Duration::from_millis(400))).expect("send");
        let v = next(&r);
        let took = sent.elapsed();
        assert_eq!((v.revision, v.is_final, v.mode), (2, true, Mode::RetrievalOnly));
        assert_eq!(state(&v), VlmState::Timeout);
        assert!(took >= Duration::from_millis(390), "not before the deadline: {took:?}");
        assert!(took < Duration::from_secs(2), "by the deadline, not by the server: {took:?}");

        // A window whose deadline passed while it waited gets no call at all.
        let backend = Scripted::new(vec![Reply::Answer(ANOMALOUS)]);
        let r = start(camera_vlm(Arc::clone(&backend), Duration::from_millis(1)));
        r.jobs.send(job(4, Duration::ZERO)).expect("send");
        let v = next(&r);
        assert_eq!((state(&v), v.vlm.as_ref().map(|o| o.requests)), (VlmState::Timeout, Some(0)));
        assert!(backend.calls().is_empty());
    }

    #[test]
    fn a_newer_window_supersedes_the_waiting_one_not_the_one_in_flight() {
        let (go, gate) = crossbeam_channel::bounded(1);
        let backend = Scripted::new(vec![Reply::Gated(ANOMALOUS, gate), Reply::Answer(ANOMALOUS)]);
        let r = start(camera_vlm(Arc::clone(&backend), Duration::from_secs(5)));
        r.jobs.send(job(1, Duration::from_secs(5))).expect("send 1");
        // Window 1 is in flight once its call is recorded.
        let t = Instant::now();
        while backend.calls().is_empty() {
            assert!(t.elapsed() < Duration::from_secs(5), "window 1's call never started");
            std::thread::sleep(Duration::from_millis(5));
        }
        r.jobs.send(job(2, Duration::from_secs(5))).expect("send 2");
        r.jobs.send(job(3, Duration::from_secs(5))).expect("send 3");
        let superseded = next(&r);
        assert_eq!(superseded.window_id, 2, "the waiting window goes, not the one in flight");
        assert_eq!((superseded.revision, superseded.is_final), (2, true));
        assert_eq!(state(&superseded), VlmState::Superseded);
        assert_eq!(superseded.vlm.as_ref().map(|o| o.requests), Some(0));
        go.send(()).expect("release window 1");
        let first = next(&r);
        assert_eq!((first.window_id, state(&first)), (1, VlmState::Answered));
        let third = next(&r);
        assert_eq!((third.window_id, state(&third)), (3, VlmState::Answered), "the newest window is served");
        assert_eq!(backend.calls().len(), 2, "window 2 never reached the server");
        assert!(r.published.try_recv().is_err(), "one final revision per window");
    }

    #[test]
    fn a_stop_abandons_the_call_and_closes_the_window() {
        let (_go, gate) = crossbeam_channel::bounded::<()>(1);
        let backend = Scripted::new(vec![Reply::Gated(ANOMALOUS, gate)]);
        let r = start(camera_vlm(Arc::clone(&backend), Duration::from_secs(30)));
        r.jobs.send(job(5, Duration::from_secs(30))).expect("send");
        let t = Instant::now();
        while backend.calls().is_empty() {
            assert!(t.elapsed() < Duration::from_secs(5), "the call never started");
            std::thread::sleep(Duration::from_millis(5));
        }
        r.stop.store(true, Ordering::Relaxed);
        let v = next(&r);
        assert!(t.elapsed() < Duration::from_secs(5), "the stop did not wait for the server");
        assert_eq!((v.window_id, v.revision, state(&v)), (5, 2, VlmState::Timeout));
        assert!(v.vlm.as_ref().map(|o| o.detail.contains("stopped")).unwrap_or(false));
    }
}
