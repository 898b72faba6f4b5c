//! The verdict subscription every plant output shares: one subscriber and one listener per camera on one node, and
//! a turn that hands each waiting verdict to the output. iceoryx2's ports are not `Send`, so the thread that opens a
//! reader is the one that reads it.

use anyhow::Result;
use failrag_ipc::{limits, names, services, Verdict, VerdictHeader};
use iceoryx2::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

type Subscriber = iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], VerdictHeader>;
type Listener = iceoryx2::port::listener::Listener<ipc::Service>;

/// One camera's ports, with the services that must outlive them.
struct CameraPorts {
    camera: String,
    subscriber: Subscriber,
    listener: Listener,
    _service: services::VerdictService,
    _events: services::EventService,
}

/// Every configured camera's verdicts, subscribed.
pub struct VerdictReader {
    _node: Node<ipc::Service>,
    ports: Vec<CameraPorts>,
    /// Each camera's share of a turn's wait for the next notification.
    wait: Duration,
}

impl VerdictReader {
    /// Subscribes to every camera of `cameras` (under `ipc_prefix`), as node `node_name`.
    pub fn open(ipc_prefix: Option<&str>, cameras: &[String], node_name: &str) -> Result<Self> {
        let config = services::ipc_config(ipc_prefix)?;
        let node = services::create_node(&config, node_name)?;
        let mut ports = Vec::new();
        for camera in cameras {
            let service = services::verdict_service(&node, camera)?;
            let events = services::event_service(&node, &names::verdict_service(camera), limits::VERDICT_MAX_NODES)?;
            let subscriber = service
                .subscriber_builder()
                .buffer_size(limits::VERDICT_SUBSCRIBER_BUFFER)
                .create()
                .map_err(|e| anyhow::anyhow!("verdict subscriber of {camera}: {e:?}"))?;
            let listener =
                events.listener_builder().create().map_err(|e| anyhow::anyhow!("verdict listener: {e:?}"))?;
            ports.push(CameraPorts {
                camera: camera.clone(),
                subscriber,
                listener,
                _service: service,
                _events: events,
            });
        }
        let wait = Duration::from_millis((60 / ports.len().max(1)).max(5) as u64);
        Ok(Self { _node: node, ports, wait })
    }

    /// One turn over the cameras: each waiting verdict to `each(camera, verdict)`; one that cannot be read is logged,
    /// counted in `unreadable` and skipped. Waits up to ~60 ms in all for the next notification.
    pub fn turn(&self, unreadable: &AtomicU64, mut each: impl FnMut(&str, Verdict)) {
        for p in &self.ports {
            loop {
                let sample = match p.subscriber.receive() {
                    Ok(Some(s)) => s,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!(camera = %p.camera, error = ?e, "verdict receive failed");
                        break;
                    }
                };
                match Verdict::decode(sample.user_header(), sample.payload()) {
                    Ok(v) => {
                        drop(sample);
                        each(&p.camera, v);
                    }
                    Err(e) => {
                        unreadable.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(camera = %p.camera, "unreadable verdict skipped: {e}");
                    }
                }
            }
            let _ = p.listener.timed_wait(|_| {}, self.wait);
        }
    }
}
