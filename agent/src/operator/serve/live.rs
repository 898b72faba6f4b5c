//! The page's live side: one verdict subscriber per camera (a client like any other, over iceoryx2) keeping each
//! camera's latest verdict, and the server-sent-events hub that tells open pages a verdict arrived.

use failrag_ipc::{limits, names, services, Verdict};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Open event streams; a page that does not read its stream is dropped, never waited for.
#[derive(Default)]
pub struct Hub {
    streams: Mutex<Vec<crossbeam_channel::Sender<String>>>,
    open: AtomicUsize,
}

/// Events a page may fall behind by before its stream is closed (it reconnects and reloads).
const STREAM_BACKLOG: usize = 64;
/// Most event streams open at once (each holds a connection thread).
pub const MAX_STREAMS: usize = 16;

/// One page's stream; closing it (drop) frees its place.
pub struct Stream {
    pub events: crossbeam_channel::Receiver<String>,
    hub: Arc<Hub>,
}

impl Drop for Stream {
    fn drop(&mut self) {
        self.hub.open.fetch_sub(1, Ordering::Relaxed);
    }
}

impl Hub {
    /// A new stream, or `None` when [`MAX_STREAMS`] are open.
    pub fn subscribe(self: &Arc<Self>) -> Option<Stream> {
        if self.open.fetch_add(1, Ordering::Relaxed) >= MAX_STREAMS {
            self.open.fetch_sub(1, Ordering::Relaxed);
            return None;
        }
        let (tx, rx) = crossbeam_channel::bounded(STREAM_BACKLOG);
        if let Ok(mut streams) = self.streams.lock() {
            streams.push(tx);
        }
        Some(Stream { events: rx, hub: Arc::clone(self) })
    }

    /// Sends `data` (one line of JSON) to every stream; full or closed streams are dropped.
    pub fn publish(&self, data: String) {
        if let Ok(mut streams) = self.streams.lock() {
            streams.retain(|s| s.try_send(data.clone()).is_ok());
        }
    }
}

/// Each camera's latest verdict.
pub type Latest = Mutex<BTreeMap<String, Verdict>>;

/// Subscribes to every camera's verdicts on threads of their own (iceoryx2 ports stay on the thread that made them)
/// until `stop`.
pub fn spawn_subscribers(
    cameras: &[String],
    ipc_prefix: Option<&str>,
    latest: &Arc<Latest>,
    hub: &Arc<Hub>,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<Vec<std::thread::JoinHandle<()>>> {
    let config = services::ipc_config(ipc_prefix)?;
    let mut threads = Vec::new();
    for camera in cameras {
        let (camera, config, latest, hub, stop) =
            (camera.clone(), config.clone(), Arc::clone(latest), Arc::clone(hub), Arc::clone(stop));
        threads.push(std::thread::Builder::new().name(format!("verdicts-{camera}")).spawn(move || {
            // The agent may start after the page: retry until the services can be opened.
            while !stop.load(Ordering::Relaxed) {
                match subscribe(&camera, &config, &latest, &hub, &stop) {
                    Ok(()) => return,
                    Err(e) => {
                        tracing::warn!(camera = %camera, "verdict subscription failed, retrying: {e:#}");
                        std::thread::sleep(Duration::from_secs(2));
                    }
                }
            }
        })?);
    }
    Ok(threads)
}

fn subscribe(
    camera: &str,
    config: &iceoryx2::config::Config,
    latest: &Latest,
    hub: &Hub,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    let node = services::create_node(config, &format!("failrag-serve-{camera}-{}", std::process::id()))?;
    let service = services::verdict_service(&node, camera)?;
    let events = services::event_service(&node, &names::verdict_service(camera), limits::VERDICT_MAX_NODES)?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(limits::VERDICT_SUBSCRIBER_BUFFER)
        .history_request(1)
        .create()
        .map_err(|e| anyhow::anyhow!("verdict subscriber: {e:?}"))?;
    let listener = events.listener_builder().create().map_err(|e| anyhow::anyhow!("verdict listener: {e:?}"))?;
    tracing::info!(service = %names::verdict_service(camera), "{}", failrag_process::log_events::WATCHING);
    while !stop.load(Ordering::Relaxed) {
        while let Some(sample) = subscriber.receive().map_err(|e| anyhow::anyhow!("verdict receive: {e:?}"))? {
            match Verdict::decode(sample.user_header(), sample.payload()) {
                Ok(v) => {
                    let note = serde_json::json!({
                        "camera": v.camera, "window_id": v.window_id, "revision": v.revision,
                        "final": v.is_final, "status": v.overall_status.name(),
                    });
                    if let Ok(mut l) = latest.lock() {
                        l.insert(camera.to_string(), v);
                    }
                    hub.publish(note.to_string());
                }
                Err(e) => tracing::warn!(camera, "unreadable verdict skipped: {e}"),
            }
        }
        if let Err(e) = listener.timed_wait(|_| {}, Duration::from_millis(200)) {
            tracing::debug!(error = ?e, "verdict listener wait");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    Ok(())
}
