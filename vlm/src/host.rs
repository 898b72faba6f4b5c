//! The VLM host's health and circuit breaker, shared by every camera of the agent.
//!
//! ```text
//!   Unverified ──probe ok──▶ Ready ──N failures in a row, or a refusal──▶ Open(backoff)
//!        ▲                     ▲                                             │
//!        └──── probe fails ────┴──────────── probe ok ◀── backoff elapsed ◀──┘
//! ```
//!
//! A probe is the backend's check of the server and the model (for Ollama: `/api/version`, `/api/show` and the
//! `vision` capability; for an OpenAI-compatible server: `/v1/models` and a small constrained request with an
//! image) and a warm-up load with the context the cameras' chats need. It runs on the monitor's own thread, never on a camera's, so windows keep their
//! retrieval-only verdicts while the host is down; when a probe succeeds the cameras resume by themselves. Backoff
//! doubles from `retry_initial` to `retry_max`. A busy host's `Retry-After` (429, 503) pauses every camera's calls
//! until then without opening the circuit; its failures count towards opening it as any other.

use crate::backend::{VlmBackend, VlmError};
use crate::budget::ContextBudget;
use failrag_ipc::VlmState;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Breaker settings.
#[derive(Debug, Clone)]
pub struct BreakerSettings {
    /// Consecutive failed calls that open the circuit.
    pub failures_to_open: u32,
    pub retry_initial: Duration,
    pub retry_max: Duration,
}

#[derive(Debug, Clone)]
enum Health {
    Unverified,
    Ready { num_ctx: u32 },
    Open { until: Instant, backoff: Duration, state: VlmState, reason: String },
}

#[derive(Debug)]
struct Inner {
    health: Health,
    consecutive_failures: u32,
    /// A busy host's `Retry-After`: no call before this instant, whatever the health.
    paused_until: Option<(Instant, String)>,
}

/// The shared host state.
pub struct VlmHost {
    /// The server's protocol.
    pub backend: Arc<dyn VlmBackend>,
    pub model: String,
    /// A configured context size (`num_ctx`; 0 = sized from the budget and the server at each probe).
    context_override: u32,
    budget: ContextBudget,
    breaker: BreakerSettings,
    inner: Mutex<Inner>,
}

/// A short text for the sd_notify STATUS line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HostSummary {
    Unverified,
    Ready,
    Open(String),
}

impl VlmHost {
    pub fn new(
        backend: Arc<dyn VlmBackend>,
        model: String,
        context_override: u32,
        budget: ContextBudget,
        breaker: BreakerSettings,
    ) -> Self {
        Self {
            backend,
            model,
            context_override,
            budget,
            breaker,
            inner: Mutex::new(Inner { health: Health::Unverified, consecutive_failures: 0, paused_until: None }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A poisoned lock only means a thread panicked while holding it; the state itself is always consistent.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether a call may be made now, and with which `num_ctx`; otherwise the state to record and why.
    pub fn admit(&self) -> Result<u32, (VlmState, String)> {
        let mut inner = self.lock();
        if let Some((until, reason)) = &inner.paused_until {
            if Instant::now() < *until {
                let left = until.saturating_duration_since(Instant::now()).as_secs_f64();
                return Err((VlmState::CircuitOpen, format!("{reason}; {left:.1} s left of its Retry-After")));
            }
            inner.paused_until = None;
        }
        match &inner.health {
            Health::Ready { num_ctx, .. } => Ok(*num_ctx),
            Health::Unverified => Err((VlmState::CircuitOpen, "the VLM host has not answered a probe yet".into())),
            Health::Open { state, reason, .. } => Err((VlmState::CircuitOpen, format!("{}: {reason}", state.name()))),
        }
    }

    pub fn summary(&self) -> HostSummary {
        match &self.lock().health {
            Health::Unverified => HostSummary::Unverified,
            Health::Ready { .. } => HostSummary::Ready,
            Health::Open { state, .. } => HostSummary::Open(state.name().to_string()),
        }
    }

    /// A call answered (even with an invalid template: the host works, the model erred).
    pub fn report_success(&self) {
        self.lock().consecutive_failures = 0;
    }

    /// A call failed. Refusals open the circuit at once (a wrong token or a missing model will not heal by
    /// retrying the same request); other failures after `failures_to_open` in a row.
    pub fn report_failure(&self, error: &VlmError) {
        let mut inner = self.lock();
        if let VlmError::Busy { retry_after: Some(wait), .. } = error {
            // Honoured for every camera: the host said when it can take the next request.
            tracing::info!(host = %self.backend.base_url(), retry_after_s = wait.as_secs_f64(),
                "the VLM host is busy and asks to wait; no calls until then");
            inner.paused_until = Some((Instant::now() + *wait, error.to_string()));
        }
        if !matches!(inner.health, Health::Ready { .. }) {
            return;
        }
        inner.consecutive_failures += 1;
        let refused = matches!(error.state(), VlmState::Refused);
        if refused || inner.consecutive_failures >= self.breaker.failures_to_open {
            let backoff = self.breaker.retry_initial;
            tracing::warn!(model = %self.model, host = %self.backend.base_url(), failures = inner.consecutive_failures,
                retry_in_s = backoff.as_secs_f32(), "{}: {error}; verdicts are retrieval-only until the host answers a probe", failrag_process::log_events::VLM_CIRCUIT_OPENED);
            inner.health = Health::Open {
                until: Instant::now() + backoff,
                backoff,
                state: error.state(),
                reason: error.to_string(),
            };
        }
    }

    /// Runs one probe if one is due; returns whether it ran.
    pub fn probe_if_due(&self) -> bool {
        let due = {
            let inner = self.lock();
            match &inner.health {
                Health::Unverified => true,
                Health::Ready { .. } => false,
                Health::Open { until, .. } => Instant::now() >= *until,
            }
        };
        if !due {
            return false;
        }
        let result = self.probe();
        let mut inner = self.lock();
        match result {
            Ok((version, num_ctx)) => {
                tracing::info!(model = %self.model, host = %self.backend.base_url(), version = %version, num_ctx,
                    "{}", failrag_process::log_events::VLM_HOST_READY);
                inner.health = Health::Ready { num_ctx };
                inner.consecutive_failures = 0;
            }
            Err(e) => {
                let backoff = match &inner.health {
                    Health::Open { backoff, .. } => (*backoff * 2).min(self.breaker.retry_max),
                    _ => self.breaker.retry_initial,
                };
                tracing::warn!(model = %self.model, host = %self.backend.base_url(), retry_in_s = backoff.as_secs_f32(),
                    "{}: {e}", failrag_process::log_events::VLM_PROBE_FAILED);
                inner.health =
                    Health::Open { until: Instant::now() + backoff, backoff, state: e.state(), reason: e.to_string() };
            }
        }
        true
    }

    fn probe(&self) -> Result<(String, u32), VlmError> {
        let server = self.backend.probe(&self.model)?;
        let context = if self.context_override > 0 {
            self.context_override
        } else {
            self.backend.context_for(&self.budget, &server)
        };
        self.backend.warm_up(&self.model, context)?;
        Ok((server.version, context))
    }
}

/// Probes the host in the background until `stop`.
pub fn spawn_monitor(host: Arc<VlmHost>, stop: Arc<AtomicBool>) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new().name("vlm-host".into()).spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            if !host.probe_if_due() {
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{ChatAnswer, ChatEvent, ChatRequest, ServerInfo, Timeouts};

    /// A host that always answers its probe.
    struct Healthy;

    impl VlmBackend for Healthy {
        fn protocol(&self) -> &'static str {
            "test"
        }
        fn base_url(&self) -> &str {
            "http://test"
        }
        fn timeouts(&self) -> Timeouts {
            let s = Duration::from_secs(1);
            Timeouts { connect: s, first_byte: s, between_chunks: s, metadata: s }
        }
        fn probe(&self, _: &str) -> Result<ServerInfo, VlmError> {
            Ok(ServerInfo { version: "1".into(), context_limit: None })
        }
        fn context_for(&self, _: &ContextBudget, _: &ServerInfo) -> u32 {
            4096
        }
        fn warm_up(&self, _: &str, _: u32) -> Result<(), VlmError> {
            Ok(())
        }
        fn chat_body(&self, _: &ChatRequest<'_>) -> Vec<u8> {
            Vec::new()
        }
        fn chat_stream(&self, _: &[u8], _: Instant, _: &dyn Fn(ChatEvent)) -> Result<ChatAnswer, VlmError> {
            Ok(ChatAnswer::default())
        }
    }

    #[test]
    fn a_retry_after_pauses_every_call_without_opening_the_circuit() {
        let breaker = BreakerSettings {
            failures_to_open: 3,
            retry_initial: Duration::from_secs(5),
            retry_max: Duration::from_secs(5),
        };
        let host = VlmHost::new(Arc::new(Healthy), "m".into(), 0, ContextBudget::default(), breaker);
        assert!(host.probe_if_due());
        assert_eq!(host.admit(), Ok(4096));
        let busy =
            VlmError::Busy { status: 429, message: "slow down".into(), retry_after: Some(Duration::from_millis(300)) };
        assert_eq!(busy.state(), VlmState::ServerError);
        host.report_failure(&busy);
        let (state, why) = host.admit().expect_err("paused");
        assert_eq!(state, VlmState::CircuitOpen);
        assert!(why.contains("HTTP 429: slow down") && why.contains("Retry-After"), "{why}");
        assert_eq!(host.summary(), HostSummary::Ready, "a pause is not an open circuit");
        std::thread::sleep(Duration::from_millis(350));
        assert_eq!(host.admit(), Ok(4096), "calls resume when the wait is over");
        // Busy without a wait counts as a failure like any other: three in a row open the circuit.
        let no_wait = VlmError::Busy { status: 503, message: "busy".into(), retry_after: None };
        for _ in 0..3 {
            host.report_failure(&no_wait);
        }
        assert!(matches!(host.summary(), HostSummary::Open(s) if s == "server_error"));
    }
}
