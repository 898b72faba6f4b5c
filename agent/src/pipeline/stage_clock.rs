//! Which stage of a camera pipeline is working on an item, and since when: the watchdog's view of a wedged stage.
//!
//! Counting verdicts cannot tell a wedged stage from a quiet camera, and with the VLM on two revisions per window hid
//! a stuck embedder. A stage instead marks itself busy while it works on one item and idle while it waits for the
//! next; a stage busy on one item for longer than the watchdog's limit (plus the stage's own allowance: the VLM's
//! deadline) is wedged, and the agent stops feeding systemd's watchdog, which then restarts it.

use failrag_ipc::clock;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// One stage's clock.
#[derive(Debug)]
pub struct StageClock {
    pub name: &'static str,
    /// Monotonic ns since the stage started its current item; 0 while it waits.
    busy_since_ns: AtomicU64,
    /// How much longer than the watchdog's limit one item may take (the VLM stage: its deadline).
    allowance_ms: AtomicU64,
    items: AtomicU64,
}

impl StageClock {
    pub const fn new(name: &'static str) -> Self {
        Self { name, busy_since_ns: AtomicU64::new(0), allowance_ms: AtomicU64::new(0), items: AtomicU64::new(0) }
    }

    pub fn set_allowance(&self, extra: Duration) {
        self.allowance_ms.store(extra.as_millis() as u64, Ordering::Relaxed);
    }

    /// Marks the stage busy on one item until the returned guard drops (however the item's code leaves).
    #[must_use = "the stage counts as busy only while the guard lives"]
    pub fn enter(&self) -> Busy<'_> {
        self.start();
        Busy(self)
    }

    fn start(&self) {
        self.busy_since_ns.store(clock::monotonic_ns().max(1), Ordering::Relaxed);
        let item = self.items.fetch_add(1, Ordering::Relaxed);
        crate::test_hooks::on_stage_item(self.name, item);
    }

    fn idle(&self) {
        self.busy_since_ns.store(0, Ordering::Relaxed);
    }

    /// How long the stage has been on its current item, if it is on one.
    pub fn busy_for(&self) -> Option<Duration> {
        match self.busy_since_ns.load(Ordering::Relaxed) {
            0 => None,
            since => Some(Duration::from_nanos(clock::monotonic_ns().saturating_sub(since))),
        }
    }

    /// Why the stage counts as wedged under `limit`, if it does.
    pub fn wedged(&self, limit: Duration) -> Option<String> {
        let allowed = limit + Duration::from_millis(self.allowance_ms.load(Ordering::Relaxed));
        let busy = self.busy_for()?;
        (busy > allowed).then(|| {
            format!(
                "the {} stage has been on one item for {:.1} s (allowed {:.1} s)",
                self.name,
                busy.as_secs_f64(),
                allowed.as_secs_f64()
            )
        })
    }
}

/// A stage at work on one item; dropping it marks the stage idle.
pub struct Busy<'a>(&'a StageClock);

impl Drop for Busy<'_> {
    fn drop(&mut self) {
        self.0.idle();
    }
}

/// The clocks of one pipeline's stages after the intake (which has its own heartbeat).
#[derive(Debug)]
pub struct StageClocks {
    pub planner: StageClock,
    pub frame_embedder: StageClock,
    pub compositor: StageClock,
    pub embedder: StageClock,
    pub retriever: StageClock,
    pub vlm: StageClock,
    pub publisher: StageClock,
}

impl Default for StageClocks {
    fn default() -> Self {
        Self {
            planner: StageClock::new("planner"),
            frame_embedder: StageClock::new("frame-embedder"),
            compositor: StageClock::new("compositor"),
            embedder: StageClock::new("embedder"),
            retriever: StageClock::new("retriever"),
            vlm: StageClock::new("vlm"),
            publisher: StageClock::new("publisher"),
        }
    }
}

impl StageClocks {
    pub fn all(&self) -> [&StageClock; 7] {
        [
            &self.planner,
            &self.frame_embedder,
            &self.compositor,
            &self.embedder,
            &self.retriever,
            &self.vlm,
            &self.publisher,
        ]
    }

    /// The first wedged stage under `limit`, in words.
    pub fn wedged(&self, limit: Duration) -> Option<String> {
        self.all().into_iter().find_map(|c| c.wedged(limit))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stage_is_wedged_only_while_busy_past_its_limit_and_allowance() {
        let c = StageClock::new("embedder");
        assert!(c.busy_for().is_none());
        assert!(c.wedged(Duration::ZERO).is_none(), "waiting for work is not wedged");
        {
            let _busy = c.enter();
            std::thread::sleep(Duration::from_millis(30));
            let why = c.wedged(Duration::from_millis(10)).expect("busy 30 ms, allowed 10 ms");
            assert!(why.contains("the embedder stage has been on one item"), "{why}");
            assert!(c.wedged(Duration::from_secs(5)).is_none());
            c.set_allowance(Duration::from_secs(5));
            assert!(c.wedged(Duration::from_millis(10)).is_none(), "within its allowance");
        }
        assert!(c.busy_for().is_none(), "idle once the item is done");
        assert!(c.wedged(Duration::ZERO).is_none());
    }
}
