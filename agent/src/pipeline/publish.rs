//! Verdict publisher: writes each verdict to `failrag/<camera>/verdicts` (header + JSON body) and notifies.

use super::stage::{spawn, Outgoing, PipelineCounters, Shared, Stage};
use anyhow::Result;
use crossbeam_channel::Receiver as DropOldestReceiver;
use failrag_ipc::clock;
use failrag_ipc::{event, limits, names, services, Verdict, VerdictHeader};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use std::sync::atomic::Ordering;
use std::sync::Arc;

/// Owns the ports; lives on the publishing thread (iceoryx2 `ipc::Service` ports are not `Send`).
pub struct VerdictPublisher {
    _node: Node<ipc::Service>,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], VerdictHeader>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    camera: String,
}

impl VerdictPublisher {
    pub fn open(config: &iceoryx2::config::Config, camera: &str) -> Result<Self> {
        let node = services::create_node(config, &format!("failrag-agent-verdicts-{camera}"))?;
        let service = services::verdict_service(&node, camera)?;
        let events = services::event_service(&node, &names::verdict_service(camera), limits::VERDICT_MAX_NODES)?;
        let publisher = services::verdict_publisher(&service)?;
        let notifier = events.notifier_builder().create().map_err(|e| anyhow::anyhow!("verdict notifier: {e:?}"))?;
        publisher.update_connections().map_err(|e| anyhow::anyhow!("update_connections: {e:?}"))?;
        Ok(Self { _node: node, publisher, notifier, camera: camera.to_string() })
    }

    /// Publishes one verdict; returns how many clients received it.
    pub fn publish(&self, verdict: &Verdict) -> Result<usize> {
        let body = verdict.to_body()?;
        let mut sample =
            self.publisher.loan_slice_uninit(body.len()).map_err(|e| anyhow::anyhow!("verdict loan: {e:?}"))?;
        *sample.user_header_mut() = VerdictHeader::summarise(verdict);
        let sample = sample.write_from_slice(&body);
        let receivers = sample.send().map_err(|e| anyhow::anyhow!("verdict send: {e:?}"))?;
        if let Err(e) = self.notifier.notify_with_custom_event_id(EventId::new(event::VERDICT)) {
            tracing::warn!(camera = %self.camera, error = ?e, "verdict notify failed");
        }
        Ok(receivers)
    }
}

/// Stage 6: every revision into shared memory. Its iceoryx2 ports live on this thread: they cannot move between
/// threads.
pub(super) fn spawn_publisher(
    camera: &str,
    shared: &Shared,
    counters: &Arc<PipelineCounters>,
    verdicts_rx: DropOldestReceiver<Outgoing>,
    capture: Option<Arc<crate::operator::capture::CaptureSink>>,
) -> anyhow::Result<Stage> {
    let (ipc, c, cam) = (shared.ipc.clone(), Arc::clone(counters), camera.to_string());
    let fatal = Arc::clone(&shared.fatal);
    let metrics = shared.metrics.clone();
    spawn("publisher", camera, &shared.fatal, move || {
        let publisher = match VerdictPublisher::open(&ipc, &cam) {
            Ok(p) => p,
            Err(e) => {
                fatal.fail(&cam, format!("cannot publish verdicts: {e:#}"));
                return;
            }
        };
        publish_all(&publisher, &cam, &c, verdicts_rx, capture.as_deref(), metrics.as_deref());
    })
}

/// Publishes every verdict of `verdicts_rx` until it closes, in the order they come (the channel before it drops the
/// oldest when the publisher falls behind); `total_ms` is stamped here, last.
fn publish_all(
    publisher: &VerdictPublisher,
    cam: &str,
    c: &PipelineCounters,
    verdicts_rx: DropOldestReceiver<Outgoing>,
    capture: Option<&crate::operator::capture::CaptureSink>,
    metrics: Option<&super::metrics::VerdictMetrics>,
) {
    for (mut verdict, last_capture_mono_ns) in verdicts_rx.iter() {
        let _busy = c.stages.publisher.enter();
        // Total latency runs from the last frame's capture to the publish call, so it is taken here, last.
        verdict.latency.total_ms = clock::monotonic_ns().saturating_sub(last_capture_mono_ns) as f32 / 1e6;
        match publisher.publish(&verdict) {
            Ok(_) => {
                c.verdicts.fetch_add(1, Ordering::Relaxed);
                if let Some(m) = metrics {
                    m.record(&verdict);
                }
                let nearest = verdict.references.first().map(|r| r.scenario.as_str()).unwrap_or("-");
                if let Ok(mut last) = c.last_verdict.lock() {
                    *last = format!(
                        "window {} {:?} ({nearest}, {:?})",
                        verdict.window_id, verdict.overall_status, verdict.mode
                    )
                    .to_lowercase();
                }
                let vlm = verdict.vlm.as_ref().map(|o| o.state.name()).unwrap_or("-");
                tracing::info!(camera = %cam, window = verdict.window_id, revision = verdict.revision,
                    mode = ?verdict.mode, status = ?verdict.overall_status, vlm, nearest,
                    distance = verdict.references.first().map(|r| r.distance).unwrap_or(f32::NAN),
                    total_ms = verdict.latency.total_ms, "{}", failrag_process::log_events::VERDICT);
                if let Some(sink) = &capture {
                    sink.send(crate::operator::capture::CaptureEvent::Revision(Box::new(verdict)));
                }
            }
            Err(e) => {
                c.stage_errors.fetch_add(1, Ordering::Relaxed);
                tracing::error!(camera = %cam, "publishing verdict failed: {e:#}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use failrag_method::channel::drop_oldest;

    /// Over real iceoryx2: what the stage publishes a client reads back in order, with its header summarising its
    /// body and the total latency stamped; when the publisher falls behind, the channel before it keeps the newest.
    #[test]
    fn revisions_reach_a_client_in_order_and_the_oldest_go_when_behind() {
        let prefix = format!("frtpub{}_", std::process::id());
        {
            let config = services::ipc_config(Some(&prefix)).expect("config");
            let node = services::create_node(&config, "test-client").expect("node");
            let service = services::verdict_service(&node, "cell1").expect("service");
            let subscriber = service
                .subscriber_builder()
                .buffer_size(limits::VERDICT_SUBSCRIBER_BUFFER)
                .create()
                .expect("subscriber");
            let publisher = VerdictPublisher::open(&config, "cell1").expect("publisher");
            let (tx, rx, dropped) = drop_oldest::<Outgoing>(4);
            // Six revisions queued before the publisher turns: the channel keeps the newest four. Their last frames
            // were captured 50 ms ago.
            let captured = clock::monotonic_ns().saturating_sub(50_000_000);
            for id in 1..=6 {
                tx.send((crate::pipeline::stage::test_verdict(id), captured));
            }
            drop(tx);
            let counters = PipelineCounters::default();
            publish_all(&publisher, "cell1", &counters, rx, None, None);
            assert_eq!(dropped.load(Ordering::Relaxed), 2);
            assert_eq!(counters.verdicts.load(Ordering::Relaxed), 4);
            assert_eq!(counters.stage_errors.load(Ordering::Relaxed), 0);
            let mut windows = Vec::new();
            while let Some(sample) = subscriber.receive().expect("receive") {
                let v = Verdict::decode(sample.user_header(), sample.payload()).expect("a valid verdict");
                assert_eq!(sample.user_header().window_id, v.window_id, "the header summarises the body");
                assert!(v.latency.total_ms >= 50.0, "total latency runs from the capture: {}", v.latency.total_ms);
                windows.push(v.window_id);
            }
            assert_eq!(windows, [3, 4, 5, 6]);
            let last = counters.last_verdict.lock().map(|l| l.clone()).unwrap_or_default();
            assert!(last.starts_with("window 6 normal"), "{last}");
        }
        if let Ok(dir) = std::fs::read_dir("/dev/shm") {
            for e in dir.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}
