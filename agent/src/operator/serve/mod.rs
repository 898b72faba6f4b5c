//! `failrag-agent serve`: the review page beside the agent. A verdict client (it subscribes like any other and adds
//! nothing to the agent's hot path) that shows each camera's latest verdict live, the captured windows and their
//! references, and teaches the agent a window it got wrong (`crate::operator::teach::add`, the same code as `index add`).
//!
//! Routes: `GET /` (cameras and history), `/card/<camera>` (one card, for the live update), `/events` (server-sent
//! events), `/window/<camera>/<key>`, `/capture/<camera>/<key>/<file>`, `/reference/<entry>.jpg`, `/healthz`;
//! `POST /window/<camera>/<key>/label`.
//!
//! Access: on a loopback address the page needs no token, but every request must name that address as its `Host`
//! (a page elsewhere cannot reach it by DNS rebinding). On any other address a token (32 bytes or more) is required:
//! `Authorization: Bearer`, or `?token=` once, which is exchanged for a session. A label — the one request that
//! changes anything — must, on either kind of address, come from the page a person opened: the session's cookie,
//! the form token of that session's page and an `Origin` naming the page ([`session`]). A peer whose requests fail
//! these checks too often is refused for a minute.

mod http;
mod live;
pub mod page;
pub mod session;

use crate::operator::capture::{self, StoredWindow};
use crate::operator::teach::{self, Addition, Source};
use anyhow::{bail, Context, Result};
use failrag_index::Index;
use failrag_method::config::AgentConfig;
use failrag_vlm::secret::Secret;
use http::{Reply, Request};
use live::{Hub, Latest};
use std::io::Write;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Requests served at once; more get 503 (each holds a thread; event streams are capped separately).
const MAX_CONNECTIONS: usize = 48;
/// Of those, the most one peer address may hold, so that one remote client cannot take every slot. (On loopback
/// every local client is 127.0.0.1: there the deadlines are what frees slots.)
const MAX_PER_PEER: usize = 16;

/// The connection slots: how many are held, in all and per peer. A slot is a [`Slot`], given back when dropped —
/// when its handler returns, panics, or its thread could not be started.
#[derive(Default)]
struct Slots {
    held: Mutex<(usize, std::collections::HashMap<std::net::IpAddr, usize>)>,
}

struct Slot {
    slots: Arc<Slots>,
    peer: std::net::IpAddr,
}

impl Slots {
    /// A slot for `peer`, or why not.
    fn take(self: &Arc<Self>, peer: std::net::IpAddr) -> Result<Slot, &'static str> {
        let mut held = self.held.lock().unwrap_or_else(|p| p.into_inner());
        let (total, per_peer) = &mut *held;
        if *total >= MAX_CONNECTIONS {
            return Err("too many connections");
        }
        let mine = per_peer.entry(peer).or_default();
        if *mine >= MAX_PER_PEER {
            return Err("too many connections from this address");
        }
        *mine += 1;
        *total += 1;
        Ok(Slot { slots: Arc::clone(self), peer })
    }

    fn held(&self) -> usize {
        self.held.lock().unwrap_or_else(|p| p.into_inner()).0
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        let mut held = self.slots.held.lock().unwrap_or_else(|p| p.into_inner());
        let (total, per_peer) = &mut *held;
        *total = total.saturating_sub(1);
        if let Some(n) = per_peer.get_mut(&self.peer) {
            *n -= 1;
            if *n == 0 {
                per_peer.remove(&self.peer);
            }
        }
    }
}
/// Windows listed in a camera's history.
const HISTORY: usize = 60;

pub struct ServeOptions {
    pub config_path: PathBuf,
    pub listen: SocketAddr,
    /// Required (and only then used) when `listen` is not a loopback address.
    pub token: Option<Secret>,
}

/// The index as last read, re-read when its file changes (by rename: `index add` and rebuilds).
struct IndexView {
    stamp: Option<(u64, u64, i64)>,
    index: Option<Arc<Index>>,
}

struct App {
    cfg: AgentConfig,
    latest: Arc<Latest>,
    hub: Arc<Hub>,
    index: Mutex<IndexView>,
    /// Loaded with the first label (the page alone needs no model).
    embedder: Mutex<Option<failrag_clip::ClipEncoder>>,
    token: Option<Secret>,
    listen: SocketAddr,
    stop: Arc<AtomicBool>,
    sessions: session::Sessions,
    failures: session::Failures,
}

/// The shortest serve token accepted: 32 bytes, as many as the page's own session ids.
pub const MIN_TOKEN_LEN: usize = 32;

/// Runs the page until `stop`.
pub fn run(opts: ServeOptions, stop: Arc<AtomicBool>) -> Result<()> {
    let cfg = AgentConfig::load(&opts.config_path)?;
    let loopback = opts.listen.ip().is_loopback();
    if !loopback && opts.token.is_none() {
        bail!(
            "{} is not a loopback address: the page then needs a token (--token-file, or a systemd credential named serve-token)",
            opts.listen
        );
    }
    if let Some(t) = &opts.token {
        if t.expose().len() < MIN_TOKEN_LEN {
            bail!(
                "the serve token has {} bytes, fewer than {MIN_TOKEN_LEN}: make a long random one, e.g. `openssl rand -hex 32 > /etc/failrag/serve-token`",
                t.expose().len()
            );
        }
    }
    let listener = TcpListener::bind(opts.listen).with_context(|| format!("listening on {}", opts.listen))?;
    let listen = listener.local_addr()?;
    // Non-blocking accept, so that the loop sees a stop request within its poll interval.
    listener.set_nonblocking(true)?;
    let cameras: Vec<String> = cfg.cameras.iter().map(|c| c.name.clone()).collect();
    let app = Arc::new(App {
        latest: Arc::new(Mutex::new(Default::default())),
        hub: Arc::new(Hub::default()),
        index: Mutex::new(IndexView { stamp: None, index: None }),
        embedder: Mutex::new(None),
        token: if loopback { None } else { opts.token },
        listen,
        stop: Arc::clone(&stop),
        cfg,
        sessions: session::Sessions::default(),
        failures: session::Failures::default(),
    });
    let subscribers = live::spawn_subscribers(&cameras, app.cfg.ipc_prefix.as_deref(), &app.latest, &app.hub, &stop)?;
    if app.token.is_some() {
        tracing::warn!(address = %listen, "not a loopback address: every request needs the token");
    }
    if app.cfg.capture.is_none() {
        tracing::warn!("the config has no [capture] section: the page shows live verdicts only, nothing to label");
    }
    tracing::info!(address = %listen, url = %format!("http://{listen}/"), cameras = cameras.len(),
        "{}", failrag_process::log_events::SERVING);
    failrag_process::sd_notify::ready(&format!("serving http://{listen}/"));
    let slots = Arc::new(Slots::default());
    while !stop.load(Ordering::Relaxed) {
        // systemd's watchdog (WatchdogSec= in failrag-serve.service): fed while the accept loop turns.
        failrag_process::sd_notify::watchdog_ping();
        let (mut stream, peer) = match listener.accept() {
            Ok((s, peer)) => (s, peer),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
            Err(e) => {
                tracing::warn!("accepting a connection failed: {e}");
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
        };
        let accepted = Instant::now();
        if http::prepare(&stream, http::WRITE_TIMEOUT).is_err() {
            continue;
        }
        let slot = match slots.take(peer.ip()) {
            Ok(slot) => slot,
            Err(why) => {
                tracing::debug!(peer = %peer, held = slots.held(), "connection refused: {why}");
                let _ = http::write_reply(&mut stream, &text(503, why), false);
                continue;
            }
        };
        let app = Arc::clone(&app);
        // The slot moves into the thread and is given back when the handler ends, however it ends; if the thread
        // cannot start, the closure is dropped and the slot with it.
        let spawned = std::thread::Builder::new().name("serve-request".into()).spawn(move || {
            let _slot = slot;
            handle(&app, stream, accepted + http::REQUEST_DEADLINE, peer.ip());
        });
        if let Err(e) = spawned {
            tracing::warn!("no thread for a request: {e}");
        }
    }
    // Request threads are not joined one by one, but a stop waits for them: a label cut by the process's exit could
    // leave its dataset half-written. Event streams end with the stop; reads end by their deadline.
    finish_requests(&slots, STOP_WAIT);
    subscribers.into_iter().for_each(|t| {
        let _ = t.join();
    });
    Ok(())
}

/// How long a stop waits for requests in flight (a label: reading the window, embedding, writing dataset and index).
const STOP_WAIT: Duration = Duration::from_secs(30);

/// Waits until no connection holds a slot, or `wait` has passed; says what it waits for, and what it gave up on.
fn finish_requests(slots: &Slots, wait: Duration) {
    let until = Instant::now() + wait;
    let mut said = false;
    while slots.held() > 0 {
        if !said {
            tracing::info!(requests = slots.held(), "stop requested; finishing the requests in flight");
            said = true;
        }
        if Instant::now() >= until {
            tracing::warn!(requests = slots.held(), wait_s = wait.as_secs(), "requests still in flight at exit");
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn text(status: u16, body: &str) -> Reply {
    Reply::new(status, "text/plain; charset=utf-8", body.as_bytes().to_vec())
}

fn html(body: String) -> Reply {
    Reply::new(200, "text/html; charset=utf-8", body.into_bytes())
}

/// Compares in time independent of where the first difference is.
fn same_secret(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

enum Access {
    /// With the browser's session, when its cookie names a live one.
    Granted(Option<session::SessionRef>),
    /// The token came in the query: a new session, set as a cookie, and the browser sent to the same path without
    /// the token.
    Exchanged(session::SessionRef),
    Denied(u16, &'static str),
}

fn access(app: &App, request: &Request) -> Access {
    let session = app.sessions.from_cookie(request.header("Cookie"));
    let Some(token) = &app.token else {
        // Loopback: the Host must be this address, by number or as localhost (DNS rebinding gets another name).
        let port = app.listen.port();
        let host = request.header("Host").unwrap_or("");
        let allowed =
            [format!("127.0.0.1:{port}"), format!("localhost:{port}"), format!("[::1]:{port}"), app.listen.to_string()];
        if !allowed.iter().any(|a| a == host) {
            return Access::Denied(421, "this page answers only to its own loopback address");
        }
        return Access::Granted(session);
    };
    if session.is_some() {
        return Access::Granted(session);
    }
    let expected = token.expose();
    let bearer = request.header("Authorization").and_then(|v| v.strip_prefix("Bearer "));
    if bearer.is_some_and(|t| same_secret(t, expected)) {
        return Access::Granted(None);
    }
    if let Some((_, t)) = request.query().into_iter().find(|(k, _)| k == "token") {
        if same_secret(&t, expected) {
            return match app.sessions.create() {
                Ok(s) => Access::Exchanged(s),
                Err(_) => Access::Denied(503, "no session could be made (no randomness)"),
            };
        }
    }
    Access::Denied(401, "a token is needed: open the page once as /?token=…, or send Authorization: Bearer …")
}

fn handle(app: &App, mut stream: TcpStream, deadline: Instant, peer: std::net::IpAddr) {
    let started = Instant::now();
    let request = match http::read_request(&mut stream, deadline) {
        Ok(r) => r,
        Err((status, why)) => {
            tracing::debug!(status, "unreadable request: {why}");
            let _ = http::write_reply(&mut stream, &text(status, &why), false);
            return;
        }
    };
    // Read first, so that the refusal reaches the client rather than a reset of a connection with unread bytes.
    if app.failures.blocked(peer) {
        let _ = http::write_reply(
            &mut stream,
            &text(429, "too many failed attempts from this address; wait a minute"),
            false,
        );
        return;
    }
    let path = request.path().to_string();
    let parts: Vec<&str> = path.trim_matches('/').split('/').filter(|s| !s.is_empty()).collect();
    let method = request.method.as_str();
    let (reply, mut session) = match access(app, &request) {
        Access::Granted(session) => (None, session),
        Access::Exchanged(s) => (
            Some(
                text(303, "token accepted")
                    .with("Set-Cookie", session::cookie(&s))
                    .with("Location", request.path().to_string()),
            ),
            None,
        ),
        Access::Denied(status, why) => {
            tracing::warn!(method = %request.method, path = %request.path(), status, peer = %peer, "request refused: {why}");
            if status == 401 {
                app.failures.record(peer);
            }
            (Some(text(status, why)), None)
        }
    };
    // A page with label forms needs its viewer's session: a browser without one gets one with the page.
    let mut new_session = None;
    if reply.is_none() && session.is_none() && method == "GET" && matches!(parts.as_slice(), ["window", _, _]) {
        match app.sessions.create() {
            Ok(s) => {
                new_session = Some(s.clone());
                session = Some(s);
            }
            Err(e) => tracing::warn!("no session for a page: {e}"),
        }
    }
    if reply.is_none() && method == "GET" && parts == ["events"] {
        stream_events(app, stream);
        return;
    }
    let reply = reply.unwrap_or_else(|| {
        let routed = match (method, parts.as_slice()) {
            ("GET" | "HEAD", []) => Ok(html(overview(app, &request.query()))),
            ("GET" | "HEAD", ["healthz"]) => Ok(text(200, "ok")),
            ("GET" | "HEAD", ["card", camera]) => card(app, camera),
            ("GET" | "HEAD", ["window", camera, key]) => {
                window(app, camera, key, session.as_ref().map(|s| s.form_token.as_str()).unwrap_or(""))
            }
            ("GET" | "HEAD", ["capture", camera, key, file]) => capture_file(app, camera, key, file),
            ("GET" | "HEAD", ["reference", file]) => reference(app, file),
            ("POST", ["window", camera, key, "label"]) => match from_the_page(&request, session.as_ref()) {
                Ok(()) => label(app, &request, camera, key),
                Err(why) => {
                    app.failures.record(peer);
                    tracing::warn!(path = %request.path(), peer = %peer, "label refused: {why}");
                    Err((403, why))
                }
            },
            ("GET" | "HEAD" | "POST", _) => Err((404, "no such page".to_string())),
            _ => Err((405, "method not allowed".to_string())),
        };
        routed.unwrap_or_else(|(status, why)| text(status, &why))
    });
    let reply = match new_session {
        Some(s) => reply.with("Set-Cookie", session::cookie(&s)),
        None => reply,
    };
    if let Err(e) = http::write_reply(&mut stream, &reply, method == "HEAD") {
        tracing::debug!("response not delivered: {e}");
    }
    tracing::debug!(method, path = %path, status = reply.status, ms = started.elapsed().as_millis() as u64, "request");
}

/// The form body of a POST, or why not.
fn request_form(request: &Request) -> Result<Vec<(String, String)>, (u16, String)> {
    let form_type = request.header("Content-Type").is_some_and(|t| {
        t.split(';').next().is_some_and(|t| t.trim().eq_ignore_ascii_case("application/x-www-form-urlencoded"))
    });
    if !form_type {
        return Err((415, "send the label as a form (application/x-www-form-urlencoded)".into()));
    }
    Ok(form_urlencoded::parse(&request.body).into_owned().collect())
}

fn store(app: &App) -> Option<&Path> {
    app.cfg.capture.as_ref().map(|c| c.dir.as_path())
}

fn operation_of<'a>(app: &'a App, camera: &str) -> Option<&'a str> {
    app.cfg.cameras.iter().find(|c| c.name == camera).map(|c| c.operation.as_str())
}

/// The index, re-read when its file was replaced.
fn current_index(app: &App) -> Option<Arc<Index>> {
    let path = &app.cfg.index;
    let stamp = std::fs::metadata(path).ok().map(|m| {
        use std::os::unix::fs::MetadataExt;
        (m.ino(), m.len(), m.mtime_nsec() + m.mtime() * 1_000_000_000)
    });
    let mut view = app.index.lock().unwrap_or_else(|p| p.into_inner());
    if view.stamp != stamp || view.index.is_none() {
        match Index::read(path) {
            Ok(i) => {
                view.index = Some(Arc::new(i));
                view.stamp = stamp;
            }
            Err(e) => tracing::warn!(index = %path.display(), "index not readable, the last one is shown: {e}"),
        }
    }
    view.index.clone()
}

fn overview(app: &App, q: &[(String, String)]) -> String {
    let get = |k: &str| q.iter().find(|(n, v)| n == k && !v.is_empty()).map(|(_, v)| v.clone());
    let filters = page::Filters { status: get("status"), scenario: get("scenario") };
    let only = get("camera");
    let latest = app.latest.lock().map(|l| l.clone()).unwrap_or_default();
    let mut body = String::from("<h1>Fail-RAG · cameras</h1>");
    for cam in &app.cfg.cameras {
        body.push_str(&page::camera_card(&cam.name, &cam.operation, latest.get(&cam.name), store(app)));
    }
    if let Some(s) = store(app) {
        for cam in app.cfg.cameras.iter().filter(|c| only.as_deref().is_none_or(|o| o == c.name)) {
            let windows: Vec<StoredWindow> = capture::list(s, &cam.name, HISTORY)
                .iter()
                .filter_map(|k| StoredWindow::read(s, &cam.name, k).ok())
                .collect();
            let f = if only.as_deref() == Some(cam.name.as_str()) || only.is_none() {
                &filters
            } else {
                &page::Filters::default()
            };
            body.push_str(&page::history(&cam.name, &windows, f));
        }
    }
    page::page("Fail-RAG", &body, true)
}

type Routed = Result<Reply, (u16, String)>;

fn card(app: &App, camera: &str) -> Routed {
    let op = operation_of(app, camera).ok_or((404, format!("no camera {camera:?}")))?;
    let v = app.latest.lock().ok().and_then(|l| l.get(camera).cloned());
    // The capture store writes a window just after its verdict is published: give it a moment.
    if let (Some(v), Some(s)) = (&v, store(app)) {
        let file = s.join(camera).join(capture::window_key(v.window.start_wall_ns, v.window_id)).join("composite.png");
        let until = Instant::now() + Duration::from_millis(500);
        while !file.is_file() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(25));
        }
    }
    Ok(html(page::camera_card(camera, op, v.as_ref(), store(app))))
}

fn stored(app: &App, camera: &str, key: &str) -> Result<StoredWindow, (u16, String)> {
    let s = store(app).ok_or((404, "no capture store configured".to_string()))?;
    operation_of(app, camera).ok_or((404, format!("no camera {camera:?}")))?;
    StoredWindow::read(s, camera, key).map_err(|e| (404, format!("{e:#}")))
}

fn window(app: &App, camera: &str, key: &str, form_token: &str) -> Routed {
    let w = stored(app, camera, key)?;
    let index = current_index(app).ok_or((503, "the index cannot be read".to_string()))?;
    let mut scenarios: Vec<String> =
        index.records().iter().filter(|r| r.operation == w.meta.operation).map(|r| r.scenario.clone()).collect();
    scenarios.sort();
    scenarios.dedup();
    let template = index.meta().operation(&w.meta.operation).map(|o| o.template_json.clone()).unwrap_or_default();
    let pretty = serde_json::from_str::<serde_json::Value>(&template)
        .and_then(|v| serde_json::to_string_pretty(&v))
        .unwrap_or(template);
    Ok(html(page::window_page(&w, &scenarios, &pretty, &index.content_id(), form_token)))
}

fn capture_file(app: &App, camera: &str, key: &str, file: &str) -> Routed {
    let w = stored(app, camera, key)?;
    let frame = file
        .strip_prefix("frame-")
        .and_then(|f| f.strip_suffix(".jpg"))
        .is_some_and(|n| n.len() == 2 && n.bytes().all(|b| b.is_ascii_digit()));
    let content_type = match file {
        "composite.png" => "image/png",
        _ if frame => "image/jpeg",
        _ => return Err((404, "no such file".into())),
    };
    let data = std::fs::read(w.dir.join(file)).map_err(|_| (404, "no such file".to_string()))?;
    Ok(Reply::new(200, content_type, data))
}

fn reference(app: &App, file: &str) -> Routed {
    let entry: usize =
        file.strip_suffix(".jpg").and_then(|n| n.parse().ok()).ok_or((404, "no such reference".to_string()))?;
    let index = current_index(app).ok_or((503, "the index cannot be read".to_string()))?;
    let jpeg = index.thumbnail(entry).ok_or((404, format!("entry {entry} has no thumbnail")))?;
    Ok(Reply::new(200, "image/jpeg", jpeg.to_vec()))
}

/// Serves `/events` until the page goes away or the server stops: a `verdict` event per verdict, a comment every
/// 15 s so proxies and the browser keep the connection.
fn stream_events(app: &App, mut out: TcpStream) {
    let Some(stream) = app.hub.subscribe() else {
        let _ = http::write_reply(&mut out, &text(503, "too many event streams open"), false);
        return;
    };
    if http::write_event_stream_head(&mut out).is_err() {
        return;
    }
    pump_events(&mut out, &stream.events, &app.stop);
}

/// Writes each event of `events` to `out` until the stop, the hub's end, or a write fails — a client that stopped
/// reading fails one within the connection's write timeout (`http::prepare`), and its stream slot goes back.
fn pump_events(out: &mut TcpStream, events: &crossbeam_channel::Receiver<String>, stop: &AtomicBool) {
    let mut last = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let msg = match events.recv_timeout(Duration::from_millis(500)) {
            Ok(data) => format!("event: verdict\ndata: {data}\n\n"),
            Err(crossbeam_channel::RecvTimeoutError::Timeout) if last.elapsed() >= Duration::from_secs(15) => {
                ": keep-alive\n\n".to_string()
            }
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => continue,
            Err(crossbeam_channel::RecvTimeoutError::Disconnected) => return,
        };
        if out.write_all(msg.as_bytes()).and_then(|_| out.flush()).is_err() {
            return;
        }
        last = Instant::now();
    }
}

/// Whether a label comes from the page a person opened: an `Origin` naming this page (a browser sends it with every
/// form post; another site's page names itself, a script none), the session's cookie, and that session's form token
/// in the form. Any local process could fake the `Host`; none can know another browser's session.
fn from_the_page(request: &Request, session: Option<&session::SessionRef>) -> Result<(), String> {
    let host = request.header("Host").unwrap_or("");
    match request.header("Origin") {
        Some(o) if o == format!("http://{host}") || o == format!("https://{host}") => {}
        Some(o) => return Err(format!("a label must come from this page, not from {o}")),
        None => return Err("a label must come from the page (a form post names its Origin)".into()),
    }
    let session = session.ok_or("a label needs the page's session: open the window's page and label it there")?;
    let form = request_form(request).map_err(|(_, why)| why)?;
    let sent = form.iter().find(|(k, _)| k == "csrf").map(|(_, v)| v.as_str()).unwrap_or("");
    if !same_secret(sent, &session.form_token) {
        return Err("the label's form token is not this session's: reload the window's page and label it there".into());
    }
    Ok(())
}

/// A label: teaches the window as the scenario it names, and keeps the label beside the window.
fn label(app: &App, request: &Request, camera: &str, key: &str) -> Routed {
    let form = request_form(request)?;
    let field = |k: &str| form.iter().find(|(n, _)| n == k).map(|(_, v)| v.trim().to_string());
    let w = stored(app, camera, key)?;
    let action = field("action").unwrap_or_default();
    let scenario = field("scenario").filter(|s| !s.is_empty()).ok_or((400, "name a scenario".to_string()))?;
    let answer_json = match action.as_str() {
        "right" | "other" => None,
        "new" => Some(
            field("answer").filter(|a| !a.is_empty()).ok_or((400, "a new scenario needs its answer".to_string()))?,
        ),
        other => return Err((400, format!("unknown label {other:?}"))),
    };
    if let Some(delay) = crate::test_hooks::label_delay() {
        tracing::warn!(delay_ms = delay.as_millis() as u64, "a label waits (test hook)");
        std::thread::sleep(delay);
    }
    let outcome = teach_window(app, w.clone(), &scenario, answer_json);
    match &outcome {
        Ok(added) => {
            let record = serde_json::json!({"action": action, "scenario": scenario, "entry": added.entry,
                "content_id": added.content_id, "labelled_wall_ns": failrag_ipc::clock::wall_ns()});
            // Whole or not at all: the page reads it back to show the label, and a cut file would hide it.
            let label = w.dir.join("label.json");
            if let Err(e) = failrag_method::files::write_file_atomically(&label, record.to_string().as_bytes()) {
                tracing::warn!(window = %key, "label not kept beside the window: {e}");
            }
            tracing::info!(camera, window = %key, action = %action, scenario = %scenario, entry = added.entry,
                "window labelled and taught");
        }
        Err(why) => {
            tracing::warn!(camera, window = %key, action = %action, scenario = %scenario, "label refused: {why}")
        }
    }
    Ok(html(page::label_result(camera, key, outcome.as_ref().map_err(String::clone))))
}

fn teach_window(
    app: &App,
    w: StoredWindow,
    scenario: &str,
    answer_json: Option<String>,
) -> Result<teach::Added, String> {
    // A panic in another label's handler (a bug) must not lock every later label out: the encoder holds no state
    // between calls, so what the poisoned lock guards is still sound.
    let mut embedder = app.embedder.lock().unwrap_or_else(|p| p.into_inner());
    if embedder.is_none() {
        let options = failrag_clip::LoadOptions {
            cache_dir: app.cfg.model_cache_dir(),
            tract_matmul: app.cfg.tract_matmul,
            max_batch: 1,
        };
        let loaded = failrag_method::embedder::load_encoder(&app.cfg.model, app.cfg.threads, &options)
            .map_err(|e| format!("{e:#}"))?;
        *embedder = Some(loaded);
    }
    let e = embedder.as_ref().ok_or("no model")?;
    let addition = Addition {
        source: Source::Window(Box::new(w)),
        scenario: scenario.to_string(),
        answer_json,
        instance: None,
        dataset: app.cfg.dataset.clone(),
    };
    teach::add(&app.cfg.index, e, &addition).map_err(|e| format!("{e:#}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A page whose event stream stalls (its browser tab frozen, a proxy that stopped reading): the stream's writes
    /// fail within the connection's write timeout once the socket's buffers are full, and the pump returns (the
    /// stream's slot with it) while events keep coming — not when the client finally goes.
    #[test]
    fn a_stalled_event_stream_ends_by_the_write_timeout() {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        let client = TcpStream::connect(listener.local_addr().expect("addr")).expect("connect");
        let (mut out, _) = listener.accept().expect("accept");
        http::prepare(&out, Duration::from_millis(300)).expect("prepare");
        let (tx, rx) = crossbeam_channel::unbounded::<String>();
        let stop = Arc::new(AtomicBool::new(false));
        let feeder = {
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || {
                let verdict = "x".repeat(64 * 1024);
                while !stop.load(Ordering::Relaxed) && tx.send(verdict.clone()).is_ok() {
                    std::thread::sleep(Duration::from_millis(1));
                }
            })
        };
        let started = Instant::now();
        pump_events(&mut out, &rx, &AtomicBool::new(false));
        let took = started.elapsed();
        stop.store(true, Ordering::Relaxed);
        drop(rx);
        feeder.join().expect("feeder");
        assert!(took < Duration::from_secs(10), "the stalled stream held its thread for {took:?}");
        drop(client);
    }

    /// One peer gets at most its share of the slots and the rest go to others, up to the total; a slot comes back
    /// when its holder ends, also when the holder panics or its thread is never started.
    #[test]
    fn slots_are_shared_between_peers_and_come_back_however_a_handler_ends() {
        let slots = Arc::new(Slots::default());
        let (a, b): (std::net::IpAddr, std::net::IpAddr) =
            ("10.0.0.1".parse().expect("ip"), "10.0.0.2".parse().expect("ip"));
        let mine: Vec<Slot> = (0..MAX_PER_PEER).map(|_| slots.take(a).expect("within the peer's share")).collect();
        assert_eq!(slots.take(a).err(), Some("too many connections from this address"));
        let others: Vec<Slot> = (0..MAX_CONNECTIONS - MAX_PER_PEER)
            .map(|i| slots.take(format!("10.1.0.{i}").parse().expect("ip")).expect("slot"))
            .collect();
        assert_eq!(slots.take(b).err(), Some("too many connections"));
        drop(others);
        let held = slots.take(b).expect("a slot given back");
        // A handler that panics gives its slot back as it unwinds.
        let panicking = std::thread::spawn(move || {
            let _slot = held;
            panic!("a bug in a handler");
        });
        assert!(panicking.join().is_err());
        // A closure that holds a slot and is never run (its thread could not start) gives it back when dropped.
        let never_run = {
            let slot = slots.take(b).expect("slot");
            move || drop(slot)
        };
        drop(never_run);
        assert_eq!(slots.held(), MAX_PER_PEER);
        drop(mine);
        assert_eq!(slots.held(), 0);
        assert!(slots.held.lock().expect("lock").1.is_empty(), "no peer left counted");
    }

    #[test]
    fn secrets_compare_whole() {
        assert!(same_secret("abc", "abc"));
        assert!(!same_secret("abc", "abd") && !same_secret("abc", "ab") && !same_secret("", "a"));
        assert_eq!(
            http::query("/x?a=1&b=%20c+d"),
            [("a".to_string(), "1".to_string()), ("b".to_string(), " c d".to_string())]
        );
    }
}
