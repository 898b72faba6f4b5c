//! The VLM host's health and circuit breaker, shared by every camera of the agent.
//!
//! ```text
//!   Unverified ──probe ok──▶ Ready ──N failures in a row, or a refusal──▶ Open(backoff)
//!        ▲                     ▲                                             │
//!        └──── probe fails ────┴──────────── probe ok ◀── backoff elapsed ◀──┘
//! ```
//!
//! A probe is the backend's check of the server and the model (for Ollama: `/api/version`, `/api/show` and the
//! `vision` capability) and a warm-up load with the context the cameras' chats need. It runs on the monitor's own thread, never on a camera's, so windows keep their
//! retrieval-only verdicts while the host is down; when a probe succeeds the cameras resume by themselves. Backoff
//! doubles from `retry_initial` to `retry_max`.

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
            inner: Mutex::new(Inner { health: Health::Unverified, consecutive_failures: 0 }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A poisoned lock only means a thread panicked while holding it; the state itself is always consistent.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether a call may be made now, and with which `num_ctx`; otherwise the state to record and why.
    pub fn admit(&self) -> Result<u32, (VlmState, String)> {
        match &self.lock().health {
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
