//! The capture store: recent windows kept on disk for review (`failrag-agent serve`) and for teaching the agent a
//! new failure (`failrag-agent index add --window`).
//!
//! ```text
//! <capture dir>/
//!   <camera>/
//!     <window key>/        key = <start wall time, ms since 1970, 13 digits>-<window id>: names sort by time
//!       window.json        camera, operation, rate, window id, frames, composition, model and index identity
//!       composite.png      the composed time-sequence image the encoder saw (lossless)
//!       frame-00.jpg …     each frame, longest side at most FRAME_SIDE
//!       verdict-1.json …   every revision's body, as published
//!     .tmp-<key>/          a window being written; renamed into place when complete, removed at start
//!     .tmp-evicted-<key>/  a window being evicted (renamed first, then removed), removed at start
//! ```
//!
//! One thread writes for every camera, fed by a drop-oldest channel: a slow or full disk drops captures (counted,
//! logged once per change of state), never frames or verdicts. A window is written into a `.tmp-` folder and renamed
//! when whole, a revision into a temporary file renamed over its name: after a crash a window is there whole or not
//! at all (and a revision's temporary file left by a killed process is removed at the next start). Files are
//! encoded in memory first, so the oldest windows are evicted *before* a write would take the store
//! over its byte or window budget.

use anyhow::{bail, Context, Result};
use failrag_index::CompositionSettings;
use failrag_ipc::{Status, Verdict};
use failrag_method::channel::{drop_oldest, DropOldestSender};
use failrag_method::config::{CaptureConfig, CapturePolicy};
use failrag_method::files::{name_of, write_file_atomically};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Longest side of a stored frame (enough for the encoder's 224 px input from a 16:9 frame's short side).
pub const FRAME_SIDE: u32 = 480;
/// JPEG quality of stored frames.
const FRAME_JPEG_QUALITY: u8 = 85;
/// Windows held in memory until their final revision, when only not-normal ones are kept.
const MAX_PENDING: usize = 32;
/// The most those windows may take in memory (their frames already shrunk to [`FRAME_SIDE`]): with a slow disk, or
/// revisions that never come, the oldest go first rather than the agent growing until it is killed.
const MAX_PENDING_BYTES: u64 = 256 * 1024 * 1024;
/// The most the full-size frames of windows queued for the writer (not yet shrunk) may take: a window that would pass
/// it is not captured (counted as dropped), so a writer that falls behind costs captures, never the agent's memory.
const MAX_QUEUED_BYTES: u64 = 512 * 1024 * 1024;
/// Events queued for the writer.
const QUEUE: usize = 16;

/// What `window.json` holds: everything `index add --window` needs besides the images.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CapturedMeta {
    pub camera: String,
    pub operation: String,
    pub rate_hz: f32,
    pub window_id: u64,
    pub start_wall_ns: u64,
    pub end_wall_ns: u64,
    /// Per frame: its bridge sequence number and capture time.
    pub frames: Vec<CapturedFrame>,
    /// How the composite was tiled (`index add` refuses an index that composes this operation otherwise).
    pub composition: CompositionSettings,
    pub model_sha256: String,
    pub index_content_id: String,
    /// The stored composite is of frame differences (its operation's index said so); absent in earlier captures.
    #[serde(default)]
    pub difference: bool,
    /// The region of interest the encoder's frames were cropped to (the camera's or its index's); the stored frames
    /// are whole, the composite is of the region. Absent: whole frames (and in earlier captures).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub region: Option<failrag_index::Region>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CapturedFrame {
    pub sequence: u64,
    pub capture_wall_ns: u64,
}

/// A window's images and identity, sent by the retriever.
pub struct WindowCapture {
    pub meta: CapturedMeta,
    pub composite: image::RgbImage,
    pub frames: Vec<Arc<image::RgbImage>>,
}

pub enum CaptureEvent {
    Window(Box<WindowCapture>),
    /// A revision as published (the publisher sends every one).
    Revision(Box<Verdict>),
}

/// The store's counters (logged with the pipeline counters).
#[derive(Debug, Default)]
pub struct CaptureCounters {
    pub windows_written: AtomicU64,
    pub revisions_written: AtomicU64,
    /// Windows or revisions a write failed for (a full or failing disk).
    pub failed: AtomicU64,
    pub evicted: AtomicU64,
    /// Events dropped because the writer fell behind (the channel's drop-oldest count).
    pub dropped: Arc<AtomicU64>,
    pub bytes: AtomicU64,
    pub windows: AtomicU64,
}

/// The sending side the pipelines hold.
pub struct CaptureSink {
    tx: DropOldestSender<Queued>,
    policies: BTreeMap<String, CapturePolicy>,
    /// Bytes of the full-size images of the windows in the queue.
    queued_bytes: Arc<AtomicU64>,
    /// The counters' `dropped`: a window refused for [`MAX_QUEUED_BYTES`] counts there too.
    dropped: Arc<AtomicU64>,
}

/// An event in the writer's queue. A window's images are counted in the sink's `queued_bytes` while it is queued,
/// and uncounted when it leaves the queue, whether the writer takes it or the queue drops it (its guard's drop).
struct Queued {
    event: CaptureEvent,
    _bytes: Option<QueuedBytes>,
}

struct QueuedBytes {
    n: u64,
    total: Arc<AtomicU64>,
}

impl Drop for QueuedBytes {
    fn drop(&mut self) {
        self.total.fetch_sub(self.n, Ordering::Relaxed);
    }
}

/// Bytes of an RGB image's pixels.
fn image_bytes(img: &image::RgbImage) -> u64 {
    img.as_raw().len() as u64
}

impl WindowCapture {
    fn bytes(&self) -> u64 {
        image_bytes(&self.composite) + self.frames.iter().map(|f| image_bytes(f)).sum::<u64>()
    }
}

impl CaptureSink {
    /// Whether `camera`'s windows are captured at all.
    pub fn wants(&self, camera: &str) -> bool {
        self.policies.get(camera).is_some_and(|p| *p != CapturePolicy::None)
    }

    /// Queues an event; never blocks (the oldest queued event is dropped when the writer is behind, and a window
    /// whose images would pass `MAX_QUEUED_BYTES` is not queued).
    pub fn send(&self, event: CaptureEvent) {
        let bytes = match &event {
            CaptureEvent::Window(w) => {
                let n = w.bytes();
                if self.queued_bytes.fetch_add(n, Ordering::Relaxed) + n > MAX_QUEUED_BYTES {
                    self.queued_bytes.fetch_sub(n, Ordering::Relaxed);
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                    return;
                }
                Some(QueuedBytes { n, total: Arc::clone(&self.queued_bytes) })
            }
            CaptureEvent::Revision(_) => None,
        };
        self.tx.send(Queued { event, _bytes: bytes });
    }

    /// Bytes of full-size images waiting in the writer's queue.
    #[cfg(test)]
    fn queued_bytes(&self) -> u64 {
        self.queued_bytes.load(Ordering::Relaxed)
    }
}

/// The writer thread and its counters.
pub struct CaptureWriter {
    pub counters: Arc<CaptureCounters>,
    pub handle: std::thread::JoinHandle<()>,
}

/// Opens the store (removing half-written windows of a crash, counting what is there) and starts its writer. The
/// writer returns when every [`CaptureSink`] clone is dropped.
pub fn start(
    config: &CaptureConfig,
    policies: BTreeMap<String, CapturePolicy>,
) -> Result<(Arc<CaptureSink>, CaptureWriter)> {
    let store = Store::open(&config.dir, config.max_bytes(), config.max_windows)?;
    let (tx, rx, dropped) = drop_oldest::<Queued>(QUEUE);
    let counters = Arc::new(CaptureCounters { dropped: Arc::clone(&dropped), ..Default::default() });
    store.publish_counts(&counters);
    tracing::info!(dir = %config.dir.display(), windows = store.entries.len(), bytes = store.bytes,
        max_bytes = store.max_bytes, max_windows = store.max_windows, "capture store opened");
    let c = Arc::clone(&counters);
    let policies_w = policies.clone();
    let handle = std::thread::Builder::new()
        .name("capture".into())
        .spawn(move || {
            let mut writer = Writer::new(store, policies_w);
            for queued in rx.iter() {
                // The window's full-size images leave the queue's count here, once the writer has shrunk them.
                let Queued { event, _bytes } = queued;
                writer.handle(event, &c);
            }
        })
        .context("spawning the capture thread")?;
    let sink = CaptureSink { tx, policies, queued_bytes: Arc::new(AtomicU64::new(0)), dropped };
    Ok((Arc::new(sink), CaptureWriter { counters, handle }))
}

/// What `config check` asks of the capture store before `run` opens it, without changing it: the folder (or, when it
/// does not exist yet, the folder it would be made in) is a folder this process can write, and the windows already
/// there can be read. Returns how many windows and bytes are there.
pub fn check(config: &CaptureConfig) -> Result<(usize, u64)> {
    let dir = &config.dir;
    let (writable, found) = if dir.exists() {
        anyhow::ensure!(dir.is_dir(), "the capture folder {} is not a folder", dir.display());
        (dir.as_path(), scan(dir, false)?)
    } else {
        let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        anyhow::ensure!(
            parent.is_dir(),
            "the capture folder {} does not exist and neither does {}, where it would be made",
            dir.display(),
            parent.display()
        );
        (parent, Vec::new())
    };
    // A file made and removed at once: the only sure test that this user may write there.
    let probe = writable.join(format!(".failrag-config-check-{}", std::process::id()));
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
        .with_context(|| format!("the capture folder {}: cannot write in {}", dir.display(), writable.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok((found.len(), found.iter().map(|e| e.bytes).sum()))
}

/// The windows in the store, oldest first. A half-written window of a crash (`.tmp-`) is removed when `tidy`, never
/// counted. A camera folder that cannot be read is logged and skipped, so that one bad folder (wrong owner, a disk
/// error) costs its windows' accounting, not the agent's start.
fn scan(dir: &Path, tidy: bool) -> Result<Vec<Entry>> {
    let mut found: Vec<Entry> = Vec::new();
    for cam in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let Ok(cam) = cam.map(|c| c.path()) else { continue };
        if !cam.is_dir() {
            continue;
        }
        let camera = name_of(&cam);
        let windows = match std::fs::read_dir(&cam) {
            Ok(w) => w,
            Err(e) => {
                tracing::warn!(folder = %cam.display(), error = %e, "cannot read a camera's captured windows; skipped");
                continue;
            }
        };
        for w in windows.flatten() {
            let w = w.path();
            let key = name_of(&w);
            if key.starts_with(".tmp-") {
                if tidy {
                    let _ = std::fs::remove_dir_all(&w);
                }
                continue;
            }
            if w.is_dir() {
                if tidy {
                    // A revision or label written atomically by a process killed before its rename.
                    failrag_method::files::remove_atomic_leftovers(&w);
                }
                found.push(Entry { camera: camera.clone(), bytes: folder_bytes(&w), key });
            }
        }
    }
    found.sort_by(|a, b| a.key.cmp(&b.key).then_with(|| a.camera.cmp(&b.camera)));
    Ok(found)
}

/// A window's folder name: sorts by start time, unique per camera (defined with the IPC names, which verdict clients
/// share).
pub use failrag_ipc::names::capture_window_key as window_key;

struct Entry {
    camera: String,
    key: String,
    bytes: u64,
}

/// The folder and its accounting. Every byte the store writes is counted before it is written.
struct Store {
    dir: PathBuf,
    max_bytes: u64,
    max_windows: usize,
    /// Oldest first.
    entries: VecDeque<Entry>,
    bytes: u64,
}

impl Store {
    fn open(dir: &Path, max_bytes: u64, max_windows: usize) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating the capture folder {}", dir.display()))?;
        let found = scan(dir, true)?;
        let bytes = found.iter().map(|e| e.bytes).sum();
        let mut store = Self { dir: dir.to_path_buf(), max_bytes, max_windows, entries: found.into(), bytes };
        // A smaller budget than last run's: trim now.
        store.make_room(0, 0);
        Ok(store)
    }

    fn publish_counts(&self, c: &CaptureCounters) {
        c.bytes.store(self.bytes, Ordering::Relaxed);
        c.windows.store(self.entries.len() as u64, Ordering::Relaxed);
    }

    /// Evicts the oldest windows until `extra_bytes` more (and `extra_windows` more windows) fit the budget; returns
    /// how many went.
    fn make_room(&mut self, extra_bytes: u64, extra_windows: usize) -> u64 {
        let mut evicted = 0;
        while (self.bytes + extra_bytes > self.max_bytes || self.entries.len() + extra_windows > self.max_windows)
            && !self.entries.is_empty()
        {
            let Some(old) = self.entries.pop_front() else { break };
            let path = self.dir.join(&old.camera).join(&old.key);
            // Renamed out of the store's names first, at once: a label being written into the window meanwhile fails
            // (its folder is gone) instead of leaving a half-removed folder that the next start would count as a
            // window; a removal cut short leaves a `.tmp-` folder, which the next start removes.
            let doomed = self.dir.join(&old.camera).join(format!(".tmp-evicted-{}", old.key));
            match std::fs::rename(&path, &doomed) {
                Ok(()) => {
                    if let Err(e) = std::fs::remove_dir_all(&doomed) {
                        tracing::warn!(path = %doomed.display(), error = %e, "could not remove an evicted window; the next start does");
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => tracing::warn!(path = %path.display(), error = %e, "could not evict a captured window"),
            }
            self.bytes = self.bytes.saturating_sub(old.bytes);
            evicted += 1;
        }
        evicted
    }

    /// Writes a whole window atomically. `files` are (name, bytes).
    fn write_window(&mut self, camera: &str, key: &str, files: &[(String, Vec<u8>)]) -> Result<u64> {
        let size: u64 = files.iter().map(|(_, b)| b.len() as u64).sum();
        if size > self.max_bytes {
            bail!("a window of {size} bytes is larger than the whole capture budget");
        }
        let evicted = self.make_room(size, 1);
        let cam_dir = self.dir.join(camera);
        std::fs::create_dir_all(&cam_dir).with_context(|| format!("creating {}", cam_dir.display()))?;
        let tmp = cam_dir.join(format!(".tmp-{key}"));
        let result = (|| -> Result<()> {
            let _ = std::fs::remove_dir_all(&tmp);
            std::fs::create_dir(&tmp)?;
            for (name, bytes) in files {
                let mut f = std::fs::File::create(tmp.join(name))?;
                f.write_all(bytes)?;
                f.sync_data()?;
            }
            std::fs::rename(&tmp, cam_dir.join(key))?;
            Ok(())
        })();
        if let Err(e) = result {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e.context(format!("writing window {camera}/{key}")));
        }
        self.entries.push_back(Entry { camera: camera.to_string(), key: key.to_string(), bytes: size });
        self.bytes += size;
        Ok(evicted)
    }

    /// Adds one file to a stored window atomically (temporary name, renamed); `false` if the window was evicted.
    fn add_file(&mut self, camera: &str, key: &str, name: &str, bytes: &[u8]) -> Result<bool> {
        let Some(pos) = self.entries.iter().position(|e| e.camera == camera && e.key == key) else { return Ok(false) };
        let size = bytes.len() as u64;
        if self.bytes + size > self.max_bytes {
            // Room for a revision is made from other windows, never from the one it belongs to.
            let entry = self.entries.remove(pos).map(|e| (e.camera, e.key, e.bytes));
            self.make_room(size, 0);
            if let Some((camera, key, b)) = entry {
                self.entries.push_back(Entry { camera, key, bytes: b });
            }
            if self.bytes + size > self.max_bytes {
                bail!("no room for a revision within the capture budget");
            }
        }
        let path = self.dir.join(camera).join(key).join(name);
        write_file_atomically(&path, bytes).with_context(|| format!("writing {name} of window {camera}/{key}"))?;
        if let Some(e) = self.entries.iter_mut().find(|e| e.camera == camera && e.key == key) {
            e.bytes += size;
        }
        self.bytes += size;
        Ok(true)
    }
}

fn folder_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok()?.metadata().ok()).filter(|m| m.is_file()).map(|m| m.len()).sum())
        .unwrap_or(0)
}

/// A window waiting for its revisions.
struct Pending {
    window: Box<WindowCapture>,
    key: String,
    revisions: Vec<Verdict>,
    written: bool,
    /// Its images' bytes, frames shrunk.
    bytes: u64,
}

struct Writer {
    store: Store,
    policies: BTreeMap<String, CapturePolicy>,
    pending: VecDeque<Pending>,
    /// Bytes of the pending windows' images.
    pending_bytes: u64,
    /// Why writes fail, while they do (logged once per change of state).
    failing: Option<String>,
}

impl Writer {
    fn new(store: Store, policies: BTreeMap<String, CapturePolicy>) -> Self {
        Self { store, policies, pending: VecDeque::new(), pending_bytes: 0, failing: None }
    }

    fn take_pending(&mut self, pos: usize) {
        if let Some(p) = self.pending.remove(pos) {
            self.pending_bytes = self.pending_bytes.saturating_sub(p.bytes);
        }
    }

    fn handle(&mut self, event: CaptureEvent, c: &CaptureCounters) {
        match event {
            CaptureEvent::Window(mut window) => {
                // Shrunk on arrival, to what is stored: a window waits for its final revision as ~10 MB, not as its
                // full-size frames (25 of 4K are 622 MB).
                window.frames = window
                    .frames
                    .iter()
                    .map(|f| shrink(f, FRAME_SIDE).map(Arc::new).unwrap_or_else(|| Arc::clone(f)))
                    .collect();
                let bytes = window.bytes();
                let key = window_key(window.meta.start_wall_ns, window.meta.window_id);
                // Windows whose final revision never came (the VLM stage lost them), or too many bytes of them:
                // the oldest go.
                while !self.pending.is_empty()
                    && (self.pending.len() >= MAX_PENDING || self.pending_bytes + bytes > MAX_PENDING_BYTES)
                {
                    self.take_pending(0);
                }
                self.pending_bytes += bytes;
                self.pending.push_back(Pending { window, key, revisions: Vec::new(), written: false, bytes });
            }
            CaptureEvent::Revision(verdict) => {
                let Some(pos) = self.pending.iter().position(|p| {
                    p.window.meta.camera == verdict.camera && p.window.meta.window_id == verdict.window_id
                }) else {
                    return;
                };
                let policy = self.policies.get(&verdict.camera).copied().unwrap_or(CapturePolicy::None);
                let is_final = verdict.is_final;
                let result = self.revision(pos, *verdict, policy, c);
                self.note(result, c);
                if is_final {
                    self.take_pending(pos);
                }
                self.store.publish_counts(c);
            }
        }
    }

    fn revision(&mut self, pos: usize, verdict: Verdict, policy: CapturePolicy, c: &CaptureCounters) -> Result<()> {
        let p = &mut self.pending[pos];
        let name = format!("verdict-{}.json", verdict.revision);
        let body = verdict.to_body()?;
        p.revisions.push(verdict);
        if p.written {
            let (camera, key) = (p.window.meta.camera.clone(), p.key.clone());
            if self.store.add_file(&camera, &key, &name, &body)? {
                c.revisions_written.fetch_add(1, Ordering::Relaxed);
            }
            return Ok(());
        }
        let keep = match policy {
            CapturePolicy::All => true,
            CapturePolicy::NotNormal => p.revisions.iter().any(|v| v.overall_status != Status::Normal),
            CapturePolicy::None => false,
        };
        if !keep {
            return Ok(());
        }
        let files = window_files(&p.window, &p.revisions)?;
        let (camera, key) = (p.window.meta.camera.clone(), p.key.clone());
        // Marked written first: a failed write is not retried with the next revision (that one would be lost too).
        p.written = true;
        let evicted = self.store.write_window(&camera, &key, &files)?;
        c.evicted.fetch_add(evicted, Ordering::Relaxed);
        c.windows_written.fetch_add(1, Ordering::Relaxed);
        c.revisions_written.fetch_add(self.pending[pos].revisions.len() as u64, Ordering::Relaxed);
        Ok(())
    }

    fn note(&mut self, result: Result<()>, c: &CaptureCounters) {
        match (result, &self.failing) {
            (Ok(()), None) => {}
            (Ok(()), Some(_)) => {
                tracing::info!(
                    failed = c.failed.load(Ordering::Relaxed),
                    "{}",
                    failrag_process::log_events::CAPTURE_RECOVERED
                );
                self.failing = None;
            }
            (Err(e), seen) => {
                c.failed.fetch_add(1, Ordering::Relaxed);
                let why = format!("{e:#}");
                if seen.is_none() {
                    tracing::warn!(error = %why, "{}", failrag_process::log_events::CAPTURE_FAILING);
                    self.failing = Some(why);
                }
            }
        }
    }
}

/// The files of a window: meta, composite, frames and the revisions so far, encoded.
fn window_files(w: &WindowCapture, revisions: &[Verdict]) -> Result<Vec<(String, Vec<u8>)>> {
    let mut files = vec![("window.json".to_string(), serde_json::to_vec_pretty(&w.meta)?)];
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut png,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(w.composite.as_raw(), w.composite.width(), w.composite.height(), image::ExtendedColorType::Rgb8)
    .context("encoding the composite")?;
    files.push(("composite.png".into(), png));
    // The frames were shrunk to FRAME_SIDE when the window reached the writer (`Writer::handle`).
    for (i, frame) in w.frames.iter().enumerate() {
        let jpeg = failrag_method::files::encode_jpeg(frame, FRAME_JPEG_QUALITY).context("encoding a frame")?;
        files.push((format!("frame-{i:02}.jpg"), jpeg));
    }
    for v in revisions {
        files.push((format!("verdict-{}.json", v.revision), v.to_body()?));
    }
    Ok(files)
}

use image::ImageEncoder;

/// `img` scaled so its longest side is at most `side`, or `None` when it already is.
fn shrink(img: &image::RgbImage, side: u32) -> Option<image::RgbImage> {
    let (w, h) = img.dimensions();
    if w.max(h) <= side {
        return None;
    }
    let scale = side as f64 / w.max(h) as f64;
    let (nw, nh) = (((w as f64 * scale).round() as u32).max(1), ((h as f64 * scale).round() as u32).max(1));
    // Every window's frames are shrunk as they arrive (most are never kept): the SIMD resize, not `image`'s filter.
    failrag_method::compose::resize(img, nw, nh)
        .or_else(|| Some(image::imageops::resize(img, nw, nh, image::imageops::FilterType::Triangle)))
}

/// One stored window, read back (by `serve` and `index add --window`).
#[derive(Debug, Clone)]
pub struct StoredWindow {
    pub dir: PathBuf,
    pub key: String,
    pub meta: CapturedMeta,
    /// Revisions in order.
    pub revisions: Vec<Verdict>,
}

impl StoredWindow {
    /// Reads `<store>/<camera>/<key>`.
    pub fn read(store: &Path, camera: &str, key: &str) -> Result<Self> {
        failrag_ipc::names::validate_camera_id(camera)?;
        if !valid_key(key) {
            bail!("{key:?} is not a captured window's name (like 1765895412345-17)");
        }
        let dir = store.join(camera).join(key);
        let meta: CapturedMeta = serde_json::from_slice(
            &std::fs::read(dir.join("window.json"))
                .with_context(|| format!("window {camera}/{key} is not in the capture store {}", store.display()))?,
        )
        .with_context(|| format!("{}/window.json", dir.display()))?;
        let mut revisions = Vec::new();
        for r in 1..=8u32 {
            match std::fs::read(dir.join(format!("verdict-{r}.json"))) {
                Ok(b) => {
                    revisions.push(serde_json::from_slice(&b).with_context(|| format!("verdict-{r}.json of {key}"))?)
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                Err(e) => return Err(e.into()),
            }
        }
        Ok(Self { dir, key: key.to_string(), meta, revisions })
    }

    /// The newest revision.
    pub fn latest(&self) -> Option<&Verdict> {
        self.revisions.last()
    }

    pub fn composite_path(&self) -> PathBuf {
        self.dir.join("composite.png")
    }

    /// The stored frames, in time order.
    pub fn frame_paths(&self) -> Vec<PathBuf> {
        (0..self.meta.frames.len())
            .map(|i| self.dir.join(format!("frame-{i:02}.jpg")))
            .filter(|p| p.is_file())
            .collect()
    }
}

/// Whether `key` has the shape [`window_key`] gives (digits, a dash, digits): safe as a path component.
pub fn valid_key(key: &str) -> bool {
    let mut parts = key.splitn(2, '-');
    let digits =
        |s: Option<&str>| s.is_some_and(|s| !s.is_empty() && s.len() <= 20 && s.bytes().all(|b| b.is_ascii_digit()));
    digits(parts.next()) && digits(parts.next())
}

/// The keys of a camera's stored windows, newest first, at most `limit`.
pub fn list(store: &Path, camera: &str, limit: usize) -> Vec<String> {
    let mut keys: Vec<String> = std::fs::read_dir(store.join(camera))
        .map(|d| d.filter_map(|e| e.ok()).map(|e| name_of(&e.path())).filter(|k| valid_key(k)).collect())
        .unwrap_or_default();
    keys.sort_by(|a, b| b.cmp(a));
    keys.truncate(limit);
    keys
}

#[cfg(test)]
mod tests {
    use super::*;

    use failrag_ipc::verdict::VERDICT_SCHEMA_VERSION;

    fn meta(camera: &str, id: u64) -> CapturedMeta {
        CapturedMeta {
            camera: camera.into(),
            operation: "pick_place".into(),
            rate_hz: 2.5,
            window_id: id,
            start_wall_ns: 1_700_000_000_000_000_000 + id * 1_000_000_000,
            end_wall_ns: 1_700_000_000_000_000_000 + id * 1_000_000_000 + 500,
            frames: (0..2).map(|i| CapturedFrame { sequence: id * 2 + i, capture_wall_ns: i }).collect(),
            composition: failrag_method::compose::plan_composition(2, 64, 48, 64),
            model_sha256: "ab".repeat(32),
            index_content_id: "c".into(),
            difference: false,
            region: None,
        }
    }

    fn noisy(seed: u32) -> image::RgbImage {
        // Noise, so PNG cannot shrink it to nothing and the sizes stay realistic.
        let mut s = seed.wrapping_mul(2654435761).max(1);
        image::RgbImage::from_fn(64, 64, |_, _| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            image::Rgb([s as u8, (s >> 8) as u8, (s >> 16) as u8])
        })
    }

    fn window(camera: &str, id: u64) -> CaptureEvent {
        let frame = Arc::new(noisy(id as u32 + 7));
        CaptureEvent::Window(Box::new(WindowCapture {
            meta: meta(camera, id),
            composite: noisy(id as u32),
            frames: vec![Arc::clone(&frame), frame],
        }))
    }

    fn verdict(camera: &str, id: u64, revision: u32, status: Status, is_final: bool) -> CaptureEvent {
        let v = Verdict {
            schema_version: VERDICT_SCHEMA_VERSION,
            window_id: id,
            camera: camera.into(),
            operation: "pick_place".into(),
            revision,
            mode: failrag_ipc::Mode::RetrievalOnly,
            overall_status: status,
            objects: Default::default(),
            references: vec![],
            window: Default::default(),
            latency: Default::default(),
            model: Default::default(),
            index: Default::default(),
            is_final,
            retrieval: None,
            vlm: None,
        };
        CaptureEvent::Revision(Box::new(v))
    }

    fn writer(dir: &Path, max_bytes: u64, max_windows: usize, policy: CapturePolicy) -> Writer {
        Writer::new(
            Store::open(dir, max_bytes, max_windows).expect("open"),
            [("cam".to_string(), policy), ("other".to_string(), policy)].into(),
        )
    }

    /// A window of `frames` full-HD frames (shared, as the pipeline's windows share a camera's frames).
    fn big_window(camera: &str, id: u64, frames: usize) -> CaptureEvent {
        let frame = Arc::new(image::RgbImage::new(1920, 1080));
        CaptureEvent::Window(Box::new(WindowCapture {
            meta: meta(camera, id),
            composite: noisy(id as u32),
            frames: vec![frame; frames],
        }))
    }

    /// Windows whose revisions never come (a not-normal policy waits for a final one): each waits with its frames
    /// shrunk to the stored size, and the waiting windows stay within their byte budget, oldest out first.
    #[test]
    fn windows_whose_revisions_never_come_stay_within_their_memory_budget() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut w = writer(dir.path(), 10_000_000, 100, CapturePolicy::NotNormal);
        let c = CaptureCounters::default();
        // 26 windows of 25 shrunk full-HD frames fill the byte budget, before the 32 of the count's.
        for id in 1..=60 {
            w.handle(big_window("cam", id, 25), &c);
            assert!(w.pending_bytes <= MAX_PENDING_BYTES, "window {id}: {} bytes pending", w.pending_bytes);
        }
        assert!(w.pending.len() <= MAX_PENDING);
        assert!(w.pending.len() < MAX_PENDING, "the bytes bound it: {} windows", w.pending.len());
        assert_eq!(w.pending.back().map(|p| p.window.meta.window_id), Some(60), "the newest waits");
        let p = w.pending.back().expect("pending");
        assert!(p.window.frames.iter().all(|f| f.width().max(f.height()) <= FRAME_SIDE), "frames shrunk on arrival");
        assert_eq!(w.pending_bytes, w.pending.iter().map(|p| p.bytes).sum::<u64>());
        // Their final revisions take them out of memory, and the count with them.
        let ids: Vec<u64> = w.pending.iter().map(|p| p.window.meta.window_id).collect();
        for id in ids {
            w.handle(verdict("cam", id, 1, Status::Normal, true), &c);
        }
        assert!(w.pending.is_empty() && w.pending_bytes == 0);
    }

    /// A writer that does not keep up (here: not running at all): full-size windows are queued only up to the
    /// queue's byte bound, the rest counted as dropped; what leaves the queue, by the writer or by drop-oldest, leaves
    /// the count.
    #[test]
    fn the_writers_queue_is_bounded_in_bytes_whatever_becomes_of_its_windows() {
        let (tx, rx, dropped) = drop_oldest::<Queued>(QUEUE);
        let sink = CaptureSink {
            tx,
            policies: [("cam".to_string(), CapturePolicy::All)].into(),
            queued_bytes: Arc::new(AtomicU64::new(0)),
            dropped: Arc::clone(&dropped),
        };
        let one = 1920 * 1080 * 3 * 25 + 64 * 64 * 3;
        for id in 1..=12 {
            sink.send(big_window("cam", id, 25));
            assert!(sink.queued_bytes() <= MAX_QUEUED_BYTES, "{} bytes queued", sink.queued_bytes());
        }
        let queued = (MAX_QUEUED_BYTES / one) as usize;
        assert_eq!(sink.queued_bytes(), queued as u64 * one);
        assert_eq!(dropped.load(Ordering::Relaxed) as usize, 12 - queued, "the windows over the bound");
        // Revisions are always queued; when the queue is full the oldest event goes, and its bytes with it.
        for id in 1..=QUEUE as u64 {
            sink.send(verdict("cam", id, 1, Status::Normal, true));
        }
        assert_eq!(sink.queued_bytes(), 0, "the windows dropped from the queue are no longer counted");
        drop(rx);
    }

    /// Takes CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH out of this thread's effective capabilities (Linux keeps them
    /// per thread), so that a test running as root meets file permissions on this thread as the service account
    /// would. Whether it could.
    fn meet_file_permissions_on_this_thread() -> bool {
        #[repr(C)]
        struct Header {
            version: u32,
            pid: i32,
        }
        #[repr(C)]
        #[derive(Clone, Copy, Default)]
        struct Data {
            effective: u32,
            permitted: u32,
            inheritable: u32,
        }
        const VERSION_3: u32 = 0x2008_0522;
        const DAC: u32 = (1 << 1) | (1 << 2);
        let mut header = Header { version: VERSION_3, pid: 0 };
        let mut data = [Data::default(); 2];
        // SAFETY: capget/capset with a version-3 header and the two data words that version reads and writes;
        // pid 0 is the calling thread.
        unsafe {
            if libc::syscall(libc::SYS_capget, &mut header, data.as_mut_ptr()) != 0 {
                return false;
            }
            data[0].effective &= !DAC;
            libc::syscall(libc::SYS_capset, &mut header, data.as_ptr()) == 0
        }
    }

    /// A camera folder the agent cannot read (another owner, mode 000) costs its windows' accounting, not the start:
    /// the store opens with the other camera's windows, and leaves that folder as it is.
    #[test]
    fn a_camera_folder_that_cannot_be_read_is_skipped() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().expect("tempdir");
        for cam in ["readable", "locked"] {
            std::fs::create_dir_all(dir.path().join(cam).join("0000000000001-1")).expect("mkdir");
            std::fs::write(dir.path().join(cam).join("0000000000001-1/verdict-1.json"), b"{}").expect("write");
        }
        let locked = dir.path().join("locked");
        std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o000)).expect("chmod");
        let store = dir.path().to_path_buf();
        let opened = std::thread::spawn(move || {
            assert!(meet_file_permissions_on_this_thread(), "capset on the test's own thread");
            assert!(std::fs::read_dir(store.join("locked")).is_err(), "the folder is unreadable on this thread");
            Store::open(&store, 10_000_000, 100).map(|s| s.entries.iter().map(|e| e.camera.clone()).collect::<Vec<_>>())
        })
        .join()
        .expect("thread");
        std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o755)).expect("chmod back");
        assert_eq!(opened.expect("the store opens"), ["readable"]);
        assert!(locked.join("0000000000001-1/verdict-1.json").is_file(), "the unreadable camera's window is left");
    }

    /// The review page writes `label.json` into a window while the writer evicts it: the window leaves the store's
    /// names whole, never as a half-removed folder that a restart would count as a window (the label fails instead,
    /// its folder gone).
    #[test]
    fn a_window_evicted_while_it_is_labelled_is_gone_not_half_there() {
        for round in 0..20 {
            let dir = tempfile::tempdir().expect("tempdir");
            let c = CaptureCounters::default();
            let mut w = writer(dir.path(), 10_000_000, 1, CapturePolicy::All);
            w.handle(window("cam", 1), &c);
            w.handle(verdict("cam", 1, 1, Status::Normal, true), &c);
            let first = dir.path().join("cam").join(list(dir.path(), "cam", 10).first().expect("window 1"));
            let labeller = {
                let first = first.clone();
                std::thread::spawn(move || {
                    let mut written = 0;
                    for i in 0..400 {
                        written += usize::from(
                            write_file_atomically(&first.join("label.json"), &[b'x'; 64][..i % 64]).is_ok(),
                        );
                    }
                    written
                })
            };
            // Window 2 takes the only place: window 1 is evicted while the labeller writes into it.
            w.handle(window("cam", 2), &c);
            w.handle(verdict("cam", 2, 1, Status::Normal, true), &c);
            labeller.join().expect("labeller");
            assert!(!first.exists(), "round {round}: the evicted window is still there");
            let reopened = Store::open(dir.path(), 10_000_000, 10).expect("reopen");
            assert_eq!(reopened.entries.len(), 1, "round {round}: only window 2 counts");
            let names: Vec<String> =
                std::fs::read_dir(dir.path().join("cam")).expect("dir").flatten().map(|e| name_of(&e.path())).collect();
            assert_eq!(names.len(), 1, "round {round}: nothing else is left after a start: {names:?}");
        }
    }

    #[test]
    fn every_revision_is_kept_and_the_budget_evicts_the_oldest_first() {
        let dir = tempfile::tempdir().expect("tempdir");
        let c = CaptureCounters::default();
        // One window is ~35 KB of noise; a 150 KB budget holds a few.
        let mut w = writer(dir.path(), 150_000, 100, CapturePolicy::All);
        for id in 1..=10 {
            let cam = if id % 2 == 0 { "cam" } else { "other" };
            w.handle(window(cam, id), &c);
            w.handle(verdict(cam, id, 1, Status::Normal, false), &c);
            w.handle(verdict(cam, id, 2, Status::Anomalous, true), &c);
            assert!(w.store.bytes <= 150_000, "{} bytes after window {id}", w.store.bytes);
            assert_eq!(w.store.bytes, du(dir.path()), "accounting matches the disk");
        }
        assert_eq!(c.windows_written.load(Ordering::Relaxed), 10);
        let kept: Vec<String> = w.store.entries.iter().map(|e| format!("{}/{}", e.camera, e.key)).collect();
        assert!((2..=8).contains(&kept.len()), "{kept:?}");
        assert_eq!(c.evicted.load(Ordering::Relaxed) as usize, 10 - kept.len());
        assert_eq!(
            kept.last().map(String::as_str),
            Some(&*format!("cam/{}", window_key(meta("cam", 10).start_wall_ns, 10)))
        );
        let newest = StoredWindow::read(dir.path(), "cam", &list(dir.path(), "cam", 1)[0]).expect("read");
        assert_eq!(newest.revisions.iter().map(|v| v.revision).collect::<Vec<_>>(), [1, 2]);
        assert_eq!(newest.meta, meta("cam", 10));
        assert_eq!(newest.frame_paths().len(), 2);
        assert_eq!(image::open(newest.composite_path()).expect("png").to_rgb8(), noisy(10), "lossless composite");

        // A count budget as well; reopening counts what is there and trims to a smaller budget.
        drop(w);
        let w = writer(dir.path(), 150_000, 1, CapturePolicy::All);
        assert_eq!(w.store.entries.len(), 1);
        assert_eq!(w.store.bytes, du(dir.path()));
    }

    #[test]
    fn not_normal_keeps_only_windows_a_revision_called_not_normal() {
        let dir = tempfile::tempdir().expect("tempdir");
        let c = CaptureCounters::default();
        let mut w = writer(dir.path(), 10_000_000, 100, CapturePolicy::NotNormal);
        w.handle(window("cam", 1), &c);
        w.handle(verdict("cam", 1, 1, Status::Normal, true), &c);
        w.handle(window("cam", 2), &c);
        w.handle(verdict("cam", 2, 1, Status::Normal, false), &c);
        w.handle(verdict("cam", 2, 2, Status::Anomalous, true), &c);
        w.handle(window("cam", 3), &c);
        w.handle(verdict("cam", 3, 1, Status::Unknown, true), &c);
        let keys = list(dir.path(), "cam", 10);
        assert_eq!(keys.len(), 2, "{keys:?}");
        assert!(keys[1].ends_with("-2") && keys[0].ends_with("-3"), "{keys:?}");
        let two = StoredWindow::read(dir.path(), "cam", &keys[1]).expect("read");
        assert_eq!(two.revisions.len(), 2, "the normal revision 1 is kept with the anomalous final one");
        assert!(w.pending.is_empty(), "final windows leave memory");
    }

    #[test]
    fn a_crash_leaves_no_half_window_and_a_failing_write_is_counted_not_fatal() {
        let dir = tempfile::tempdir().expect("tempdir");
        std::fs::create_dir_all(dir.path().join("cam/.tmp-0000000000001-1")).expect("mkdir");
        std::fs::write(dir.path().join("cam/.tmp-0000000000001-1/composite.png"), b"half").expect("write");
        // An eviction cut short, and a whole window whose revision 2 was being written when the agent was killed
        // (its temporary file, of a process that is gone) next to a label another process is writing right now.
        std::fs::create_dir_all(dir.path().join("cam/.tmp-evicted-0000000000000-9")).expect("mkdir");
        std::fs::write(dir.path().join("cam/.tmp-evicted-0000000000000-9/frame-00.jpg"), b"rest").expect("write");
        let whole = dir.path().join("cam/0000000000002-2");
        std::fs::create_dir_all(&whole).expect("mkdir");
        std::fs::write(whole.join("verdict-1.json"), b"{}").expect("write");
        std::fs::write(whole.join(".tmp-verdict-2.json.9999999"), b"{\"cut").expect("write");
        let labelling = whole.join(format!(".tmp-label.json.{}", std::os::unix::process::parent_id()));
        std::fs::write(&labelling, b"{").expect("write");
        let c = CaptureCounters::default();
        let mut w = writer(dir.path(), 10_000_000, 100, CapturePolicy::All);
        assert!(!dir.path().join("cam/.tmp-0000000000001-1").exists());
        assert!(!dir.path().join("cam/.tmp-evicted-0000000000000-9").exists(), "a cut eviction is finished");
        assert!(!whole.join(".tmp-verdict-2.json.9999999").exists(), "a killed writer's temporary file goes");
        assert!(labelling.exists(), "a living writer's stays");
        assert_eq!(w.store.entries.len(), 1, "the whole window only");
        assert_eq!(w.store.bytes, 2 + 1, "verdict-1.json and the label being written");
        std::fs::remove_dir_all(&whole).expect("rm");
        w.store.entries.clear();
        w.store.bytes = 0;
        // The camera's folder turned into a file: every write fails, and each failure is counted.
        std::fs::remove_dir_all(dir.path().join("cam")).expect("rm");
        std::fs::write(dir.path().join("cam"), b"not a folder").expect("write");
        for id in 1..=3 {
            w.handle(window("cam", id), &c);
            w.handle(verdict("cam", id, 1, Status::Normal, true), &c);
        }
        assert_eq!(c.failed.load(Ordering::Relaxed), 3);
        assert!(w.failing.is_some());
        std::fs::remove_file(dir.path().join("cam")).expect("rm");
        w.handle(window("cam", 4), &c);
        w.handle(verdict("cam", 4, 1, Status::Normal, true), &c);
        assert!(w.failing.is_none(), "recovered");
        assert_eq!(list(dir.path(), "cam", 10).len(), 1);
    }

    /// `config check`'s look at the store counts what is there and changes nothing (a crash's half window stays for
    /// `run` to remove); a folder that is a file, or one whose parent does not exist, is refused with the path.
    #[test]
    fn checking_the_store_counts_its_windows_and_changes_nothing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = |d: &Path| CaptureConfig { dir: d.to_path_buf(), max_mb: 512.0, max_windows: 2000 };
        let store = dir.path().join("capture");
        assert_eq!(check(&config(&store)).expect("missing folder in a writable parent"), (0, 0));
        assert!(!store.exists(), "checking does not make the folder");
        {
            let mut w = writer(&store, 10_000_000, 100, CapturePolicy::All);
            let c = CaptureCounters::default();
            w.handle(window("cam", 1), &c);
            w.handle(verdict("cam", 1, 1, Status::Normal, true), &c);
        }
        std::fs::create_dir_all(store.join("cam/.tmp-0000000000001-9")).expect("mkdir");
        let (windows, bytes) = check(&config(&store)).expect("existing store");
        assert_eq!((windows, bytes), (1, du(&store)));
        assert!(store.join("cam/.tmp-0000000000001-9").exists(), "the half window is left for run");
        assert!(std::fs::read_dir(&store).expect("dir").flatten().all(|e| !name_of(&e.path()).starts_with(".failrag")));
        std::fs::write(dir.path().join("file"), b"x").expect("write");
        let err = format!("{:#}", check(&config(&dir.path().join("file"))).expect_err("a file"));
        assert!(err.contains("is not a folder"), "{err}");
        let err = format!("{:#}", check(&config(&dir.path().join("no/such/capture"))).expect_err("no parent"));
        assert!(err.contains("does not exist") && err.contains("no/such"), "{err}");
    }

    #[test]
    fn keys_are_safe_path_components() {
        assert!(valid_key(&window_key(1_765_895_412_345_000_000, 17)));
        assert_eq!(window_key(1_765_895_412_345_000_000, 17), "1765895412345-17");
        for bad in ["", "-", "1-", "-1", "../1-2", "1-2/..", "1-2-3", "a-1"] {
            assert!(!valid_key(bad), "{bad}");
        }
        let dir = tempfile::tempdir().expect("tempdir");
        assert!(StoredWindow::read(dir.path(), "cam", "../x").is_err());
    }

    fn du(dir: &Path) -> u64 {
        let mut total = 0;
        for cam in std::fs::read_dir(dir).expect("dir").flatten() {
            if cam.path().is_dir() {
                for w in std::fs::read_dir(cam.path()).expect("dir").flatten() {
                    total += folder_bytes(&w.path());
                }
            }
        }
        total
    }
}
