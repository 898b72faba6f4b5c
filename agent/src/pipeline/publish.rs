//! Verdict publisher: writes each verdict to `failrag/<camera>/verdicts` (header + JSON body) and notifies.

use anyhow::Result;
use failrag_ipc::{event, limits, names, services, Verdict, VerdictHeader};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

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
        let body = verdict.to_body().map_err(anyhow::Error::msg)?;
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
