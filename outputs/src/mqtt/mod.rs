//! `failrag-mqtt`: verdicts to the plant over MQTT. A verdict client like `watch`: it subscribes to each configured
//! camera's verdicts over iceoryx2 and forwards them to a broker — every revision on `<base>/<camera>/verdict`, the
//! latest final status retained on `<base>/<camera>/status`, each failure object on `<base>/<camera>/object/<name>`,
//! availability with a last will, and optionally Home Assistant discovery.
//!
//! Two threads: the reader (iceoryx2 ports are not `Send`, so it owns them) turns verdicts into messages and queues
//! them in the [`outbox::Outbox`] (bounded; the oldest dropped first and counted); the forwarder drives the broker
//! link and publishes one message at a time, QoS 1, taking the next only when the broker acknowledged the last. A
//! message is therefore never lost while it is in the outbox or in flight: after a broker restart the session's
//! resend (or, when the broker lost the session, the forwarder's own) delivers it.

pub mod config;
pub mod link;
pub mod messages;
pub mod outbox;

use anyhow::Result;
use config::Resolved;
use link::{Link, Polled};
use messages::{Discovery, Message, Topics};
use outbox::Outbox;
use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The log messages of `failrag-mqtt` that operators grep for and tests wait on.
pub mod log_events {
    /// Connected to the broker (fields: broker, session_present).
    pub const CONNECTED: &str = "connected to the MQTT broker";
    /// The broker connection failed or was lost; reconnecting with backoff.
    pub const CONNECTION_LOST: &str = "MQTT broker connection lost, reconnecting";
    /// The broker refused the login (bad credentials, not authorised): retried slowly.
    pub const LOGIN_REFUSED: &str = "MQTT broker refused the login";
    /// An MQTT 5 broker refused one publish (an ACL denial); the message is dropped.
    pub const PUBLISH_REFUSED: &str = "MQTT broker refused a publish";
    /// The periodic and final counters.
    pub const COUNTERS: &str = "mqtt counters";
    /// Subscribed to every camera's verdicts.
    pub const FORWARDING: &str = "forwarding verdicts";
}

/// Counters of one run, shared by the two threads.
#[derive(Debug, Default)]
pub struct Counters {
    pub verdicts: AtomicU64,
    pub published: AtomicU64,
    pub refused: AtomicU64,
    pub reconnects: AtomicU64,
    pub unreadable: AtomicU64,
}

/// What the reader learnt of each camera's failure objects (from its verdicts), for discovery.
#[derive(Debug, Default)]
struct Objects {
    by_camera: Mutex<BTreeMap<String, BTreeSet<String>>>,
    changed: AtomicBool,
}

/// Runs until `stop` is set: the reader on its own thread, the forwarder on this one. Returns the counters.
pub fn run(r: &Resolved, stop: &Arc<AtomicBool>) -> Result<Arc<Counters>> {
    let topics = Topics { base: r.config.publish.base_topic.clone() };
    let outbox = Arc::new(Outbox::new(r.config.publish.queue));
    let counters = Arc::new(Counters::default());
    let objects = Arc::new(Objects::default());
    let reader = {
        let (r, topics, outbox, counters, objects, stop) = (
            r.clone(),
            topics.clone(),
            Arc::clone(&outbox),
            Arc::clone(&counters),
            Arc::clone(&objects),
            Arc::clone(stop),
        );
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let handle = std::thread::Builder::new()
            .name("verdict-reader".into())
            .spawn(move || read_verdicts(&r, &topics, &outbox, &counters, &objects, &stop, ready_tx))?;
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(e),
            Err(_) => anyhow::bail!("the verdict reader ended before it subscribed"),
        }
        handle
    };
    let mut forwarder = Forwarder::new(r, topics, Arc::clone(&outbox), Arc::clone(&counters), objects)?;
    failrag_process::sd_notify::ready("forwarding verdicts to the MQTT broker");
    forwarder.run(stop);
    stop.store(true, Ordering::Relaxed);
    match reader.join() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => tracing::error!("the verdict reader failed: {e:#}"),
        Err(_) => tracing::error!("the verdict reader panicked"),
    }
    log_counters(&counters, &outbox);
    Ok(counters)
}

fn log_counters(c: &Counters, outbox: &Outbox) {
    tracing::info!(
        verdicts = c.verdicts.load(Ordering::Relaxed),
        published = c.published.load(Ordering::Relaxed),
        refused = c.refused.load(Ordering::Relaxed),
        reconnects = c.reconnects.load(Ordering::Relaxed),
        unreadable = c.unreadable.load(Ordering::Relaxed),
        queued = outbox.len(),
        dropped = outbox.dropped(),
        "{}",
        log_events::COUNTERS
    );
}

/// The reader thread: each camera's verdicts into the outbox, and each camera's availability from their flow.
fn read_verdicts(
    r: &Resolved,
    topics: &Topics,
    outbox: &Outbox,
    counters: &Counters,
    objects: &Objects,
    stop: &AtomicBool,
    ready: std::sync::mpsc::Sender<Result<()>>,
) -> Result<()> {
    use failrag_ipc::names;
    let reader = match crate::reader::VerdictReader::open(
        r.ipc_prefix.as_deref(),
        &r.cameras,
        &format!("failrag-mqtt-{}", std::process::id()),
    ) {
        Ok(reader) => {
            let _ = ready.send(Ok(()));
            reader
        }
        Err(e) => {
            let _ = ready.send(Err(anyhow::anyhow!("{e:#}")));
            return Ok(());
        }
    };
    tracing::info!(cameras = ?r.cameras, "{}", log_events::FORWARDING);
    let stale_after = Duration::from_secs_f64(r.config.publish.stale_after_s);
    // None: no verdict yet (the camera starts `offline` until its first).
    let mut last_verdict: HashMap<String, Instant> = HashMap::new();
    let mut online: HashMap<String, bool> = HashMap::new();
    for camera in &r.cameras {
        outbox.push(messages::availability(topics.camera_availability(camera), false));
        online.insert(camera.clone(), false);
    }
    // Final verdicts whose composite is awaited in the capture store: (camera, file, give up at).
    let mut composites: Vec<(String, std::path::PathBuf, Instant)> = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        reader.turn(&counters.unreadable, |camera, v| {
            counters.verdicts.fetch_add(1, Ordering::Relaxed);
            last_verdict.insert(camera.to_string(), Instant::now());
            if online.insert(camera.to_string(), true) != Some(true) {
                outbox.push(messages::availability(topics.camera_availability(camera), true));
            }
            let names: BTreeSet<String> = v.objects.keys().cloned().collect();
            if let Ok(mut known) = objects.by_camera.lock() {
                let entry = known.entry(camera.to_string()).or_default();
                if !names.is_subset(entry) {
                    entry.extend(names);
                    objects.changed.store(true, Ordering::Relaxed);
                }
            }
            for m in messages::verdict_messages(topics, &v) {
                outbox.push(m);
            }
            if let (true, true, Some(dir)) = (v.is_final, r.config.publish.composite, &r.capture_dir) {
                let key = names::capture_window_key(v.window.start_wall_ns, v.window_id);
                let png = dir.join(camera).join(key).join("composite.png");
                composites.push((camera.to_string(), png, Instant::now() + COMPOSITE_WAIT));
            }
        });
        publish_composites(&mut composites, topics, outbox);
        let now = Instant::now();
        for camera in &r.cameras {
            let stale = last_verdict.get(camera).is_none_or(|t| now.duration_since(*t) >= stale_after);
            if stale && online.insert(camera.clone(), false) == Some(true) {
                tracing::warn!(camera, stale_after_s = stale_after.as_secs_f64(), "no verdicts: camera offline");
                outbox.push(messages::availability(topics.camera_availability(camera), false));
            }
        }
    }
    Ok(())
}

/// How long a final verdict's composite is awaited in the capture store. The agent stores a window (renamed into
/// place whole) before its first revision goes out, so it is normally there already; a window the store's policy
/// does not keep never comes.
const COMPOSITE_WAIT: Duration = Duration::from_secs(10);

/// Queues the composites that are in the store now, and forgets those awaited too long.
fn publish_composites(pending: &mut Vec<(String, std::path::PathBuf, Instant)>, topics: &Topics, outbox: &Outbox) {
    let now = Instant::now();
    pending.retain(|(camera, png, give_up)| match std::fs::read(png) {
        Ok(bytes) => {
            match messages::composite(topics, camera, &bytes) {
                Ok(m) => outbox.push(m),
                Err(e) => tracing::warn!(camera, file = %png.display(), "composite not published: {e}"),
            }
            false
        }
        Err(_) if now < *give_up => true,
        Err(e) => {
            tracing::debug!(camera, file = %png.display(), "no composite in the capture store: {e}");
            false
        }
    });
}

/// The forwarder: the broker link, one QoS 1 message in flight at a time.
struct Forwarder {
    r: Resolved,
    link: Link,
    topics: Topics,
    outbox: Arc<Outbox>,
    counters: Arc<Counters>,
    objects: Arc<Objects>,
    discovery: Option<Discovery>,
    /// Messages the forwarder makes itself (birth, discovery), sent before the outbox.
    own: VecDeque<Message>,
    in_flight: Option<Message>,
    connected: bool,
    ever_connected: bool,
    /// Discovery: the config topics announced, and whether the previous run's manifest was read (or waited for).
    announced: BTreeSet<String>,
    manifest_read: bool,
    first_connected_at: Option<Instant>,
    /// Topics whose refusal was logged (one line per topic).
    refused_logged: BTreeSet<String>,
}

/// How long the forwarder waits for the previous run's retained discovery manifest before it writes its own.
const MANIFEST_WAIT: Duration = Duration::from_secs(2);

impl Forwarder {
    fn new(
        r: &Resolved,
        topics: Topics,
        outbox: Arc<Outbox>,
        counters: Arc<Counters>,
        objects: Arc<Objects>,
    ) -> Result<Self> {
        let will = messages::availability(topics.availability(), false);
        let link = Link::new(r, &will)?;
        let discovery = r.config.homeassistant.as_ref().map(|ha| Discovery {
            prefix: ha.discovery_prefix.clone(),
            topics: topics.clone(),
            version: env!("CARGO_PKG_VERSION").into(),
        });
        Ok(Self {
            r: r.clone(),
            link,
            topics,
            outbox,
            counters,
            objects,
            discovery,
            own: VecDeque::new(),
            in_flight: None,
            connected: false,
            ever_connected: false,
            announced: BTreeSet::new(),
            manifest_read: false,
            first_connected_at: None,
            refused_logged: BTreeSet::new(),
        })
    }

    fn run(&mut self, stop: &AtomicBool) {
        let b = self.r.config.broker.clone();
        let broker = format!("{}:{}", b.host, self.r.port);
        let mut backoff = Duration::from_secs_f64(b.reconnect_initial_s);
        let mut last_counters = Instant::now();
        let mut rng = Jitter::new();
        while !stop.load(Ordering::Relaxed) {
            if self.connected {
                self.discovery_turn();
                self.send_next();
            }
            if last_counters.elapsed() >= Duration::from_secs(60) {
                log_counters(&self.counters, &self.outbox);
                last_counters = Instant::now();
            }
            match self.link.poll(Duration::from_millis(50)) {
                Polled::Idle => {}
                Polled::Connected { session_present } => {
                    if self.ever_connected {
                        self.counters.reconnects.fetch_add(1, Ordering::Relaxed);
                    }
                    self.connected = true;
                    self.ever_connected = true;
                    self.first_connected_at.get_or_insert_with(Instant::now);
                    backoff = Duration::from_secs_f64(b.reconnect_initial_s);
                    tracing::info!(
                        broker,
                        session_present,
                        client_id = self.r.client_id,
                        queued = self.outbox.len(),
                        "{}",
                        log_events::CONNECTED
                    );
                    // The broker lost the session (or never had it): what was in flight is sent again by us; with
                    // the session, rumqttc resends it itself.
                    if let (false, Some(m)) = (session_present, &self.in_flight) {
                        if let Err(e) = self.link.publish(m) {
                            tracing::warn!("republishing after reconnect: {e}");
                        }
                    }
                    self.own.push_front(messages::availability(self.topics.availability(), true));
                    if let Some(d) = &self.discovery {
                        let _ = self.link.subscribe(&format!("{}/status", d.prefix));
                        if !self.manifest_read {
                            let _ = self.link.subscribe(&self.topics.discovery_manifest());
                        }
                    }
                }
                Polled::Acked { refused } => {
                    if let Some(m) = self.in_flight.take() {
                        match refused {
                            None => {
                                self.counters.published.fetch_add(1, Ordering::Relaxed);
                            }
                            Some(why) => {
                                self.counters.refused.fetch_add(1, Ordering::Relaxed);
                                if self.refused_logged.insert(m.topic.clone()) {
                                    tracing::error!(
                                        topic = m.topic,
                                        reason = why,
                                        "{}: check the broker's ACL for this user",
                                        log_events::PUBLISH_REFUSED
                                    );
                                }
                            }
                        }
                    }
                }
                Polled::Received { topic, payload } => self.received(&topic, &payload),
                Polled::Failed { why, login_refused } => {
                    let was = std::mem::replace(&mut self.connected, false);
                    let wait = if login_refused {
                        tracing::error!(
                            broker,
                            user = b.username.as_deref().unwrap_or(""),
                            "{}: {why}; trying again in {} s",
                            log_events::LOGIN_REFUSED,
                            b.refused_retry_s
                        );
                        Duration::from_secs_f64(b.refused_retry_s)
                    } else {
                        let wait = rng.jittered(backoff);
                        if was || !self.ever_connected {
                            tracing::warn!(
                                broker,
                                queued = self.outbox.len(),
                                retry_in_s = wait.as_secs_f64(),
                                "{}: {why}",
                                log_events::CONNECTION_LOST
                            );
                        }
                        backoff = (backoff * 2).min(Duration::from_secs_f64(b.reconnect_max_s));
                        wait
                    };
                    sleep_unless(stop, wait);
                }
            }
        }
        self.shut_down();
    }

    /// Hands the next message to the link when nothing is in flight: the forwarder's own first, then the outbox.
    fn send_next(&mut self) {
        if self.in_flight.is_some() {
            return;
        }
        let Some(m) = self.own.pop_front().or_else(|| self.outbox.pop()) else { return };
        match self.link.publish(&m) {
            Ok(()) => self.in_flight = Some(m),
            Err(e) => {
                tracing::warn!("publish not queued: {e}");
                self.own.push_front(m);
            }
        }
    }

    /// Discovery: the configs of every camera (again when its verdicts name new objects), and once the previous
    /// run's manifest is read, removals of what it announced and this run does not, and the new manifest.
    fn discovery_turn(&mut self) {
        let Some(d) = &self.discovery else { return };
        let fresh = self.announced.is_empty() || self.objects.changed.swap(false, Ordering::Relaxed);
        if fresh {
            let known = self.objects.by_camera.lock().map(|m| m.clone()).unwrap_or_default();
            for camera in &self.r.cameras {
                let objects: Vec<String> = known.get(camera).map(|s| s.iter().cloned().collect()).unwrap_or_default();
                for m in d.camera_configs(camera, &objects) {
                    if self.announced.insert(m.topic.clone()) || !objects.is_empty() {
                        self.own.push_back(m);
                    }
                }
            }
            if self.manifest_read {
                let list: Vec<String> = self.announced.iter().cloned().collect();
                self.own.push_back(messages::manifest(&self.topics, &list));
            }
        }
        if !self.manifest_read && self.first_connected_at.is_some_and(|t| t.elapsed() >= MANIFEST_WAIT) {
            // No manifest came: the first run against this broker.
            self.manifest_read = true;
            let list: Vec<String> = self.announced.iter().cloned().collect();
            self.own.push_back(messages::manifest(&self.topics, &list));
        }
    }

    fn received(&mut self, topic: &str, payload: &[u8]) {
        let Some(d) = &self.discovery else { return };
        if topic == format!("{}/status", d.prefix) && payload == b"online" {
            // Home Assistant restarted: it forgets entities whose configs are not sent again.
            tracing::info!("Home Assistant is online: discovery sent again");
            let known = self.objects.by_camera.lock().map(|m| m.clone()).unwrap_or_default();
            for camera in &self.r.cameras {
                let objects: Vec<String> = known.get(camera).map(|s| s.iter().cloned().collect()).unwrap_or_default();
                self.own.extend(d.camera_configs(camera, &objects));
            }
        } else if topic == self.topics.discovery_manifest() && !self.manifest_read {
            self.manifest_read = true;
            let before: Vec<String> = serde_json::from_slice(payload).unwrap_or_default();
            for gone in before.iter().filter(|t| !self.announced.contains(*t)) {
                tracing::info!(topic = gone, "discovery config of a camera no longer configured removed");
                self.own.push_back(messages::removal(gone));
            }
            let list: Vec<String> = self.announced.iter().cloned().collect();
            self.own.push_back(messages::manifest(&self.topics, &list));
        }
    }

    /// On stop: the queued messages get a moment to go out, then `offline` and a clean disconnect.
    fn shut_down(&mut self) {
        if !self.connected {
            return;
        }
        let until = Instant::now() + Duration::from_secs(2);
        while Instant::now() < until && (self.in_flight.is_some() || !self.own.is_empty() || !self.outbox.is_empty()) {
            self.send_next();
            if let Polled::Acked { .. } = self.link.poll(Duration::from_millis(50)) {
                self.in_flight = None;
                self.counters.published.fetch_add(1, Ordering::Relaxed);
            }
        }
        let offline = messages::availability(self.topics.availability(), false);
        if self.in_flight.is_none() && self.link.publish(&offline).is_ok() {
            let until = Instant::now() + Duration::from_secs(1);
            while Instant::now() < until {
                if let Polled::Acked { .. } = self.link.poll(Duration::from_millis(50)) {
                    break;
                }
            }
        }
        self.link.disconnect();
        for _ in 0..4 {
            if let Polled::Failed { .. } = self.link.poll(Duration::from_millis(50)) {
                break;
            }
        }
    }
}

/// Sleeps `d` in short steps, returning early when `stop` is set.
fn sleep_unless(stop: &AtomicBool, d: Duration) {
    let until = Instant::now() + d;
    while !stop.load(Ordering::Relaxed) {
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return;
        }
        std::thread::sleep(left.min(Duration::from_millis(100)));
    }
}

/// Up to a quarter of jitter on a backoff, so that agents restarted together do not reconnect in step.
struct Jitter(u64);

impl Jitter {
    fn new() -> Self {
        let seed = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64);
        Self(seed.unwrap_or(1) ^ u64::from(std::process::id()) | 1)
    }

    fn jittered(&mut self, d: Duration) -> Duration {
        // xorshift64
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        let fraction = (self.0 % 1000) as f64 / 4000.0;
        d.mul_f64(1.0 + fraction)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jitter_stays_within_a_quarter() {
        let mut j = Jitter::new();
        for _ in 0..1000 {
            let d = j.jittered(Duration::from_secs(4));
            assert!(d >= Duration::from_secs(4) && d <= Duration::from_secs(5), "{d:?}");
        }
    }
}
