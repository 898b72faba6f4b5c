//! Hot replacement of the index. The agent watches the index path (device, inode, size, mtime, checked every
//! second) and listens for SIGHUP. A new file is opened and checked — same embedding model, every camera's
//! operation and rate present, the same composition settings as the live windows use — before it replaces the old
//! one. Retrievers take the current index once per window, so the switch happens between windows and no window is
//! dropped; a file that fails any check is refused with an error in the log, and the old index stays in service.
//! Each index is read into the agent's own memory, so a file rewritten in place (`cp` over it) cannot pull pages
//! from under a search: a half-written file is refused, and the finished one taken at the next check.

use anyhow::{bail, Context, Result};
use failrag_index::Index;
use failrag_method::config::CameraConfig;
use failrag_method::preflight::{check_retrieval, composition_for};
use failrag_method::retrieve::RetrievalMode;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

/// The index in service, shared by every camera's retriever.
pub struct IndexSlot {
    current: RwLock<Arc<Index>>,
}

impl IndexSlot {
    pub fn new(index: Index) -> Self {
        Self { current: RwLock::new(Arc::new(index)) }
    }

    /// The index to use for one window.
    pub fn current(&self) -> Arc<Index> {
        match self.current.read() {
            Ok(g) => Arc::clone(&g),
            Err(poisoned) => Arc::clone(&poisoned.into_inner()),
        }
    }

    fn replace(&self, index: Index) {
        let new = Arc::new(index);
        match self.current.write() {
            Ok(mut g) => *g = new,
            Err(poisoned) => *poisoned.into_inner() = new,
        }
    }
}

/// What identifies the file at a path: a rename gives a new inode, a rewrite a new size or mtime.
#[derive(Debug, Clone, PartialEq, Eq)]
struct FileIdentity {
    dev: u64,
    ino: u64,
    len: u64,
    mtime_ns: i128,
}

fn identity(path: &Path) -> Option<FileIdentity> {
    let m = std::fs::metadata(path).ok()?;
    Some(FileIdentity {
        dev: m.dev(),
        ino: m.ino(),
        len: m.len(),
        mtime_ns: m.mtime() as i128 * 1_000_000_000 + m.mtime_nsec() as i128,
    })
}

/// Watches one index path and swaps the slot's index when a sound new file appears there.
pub struct IndexReloader {
    path: PathBuf,
    slot: Arc<IndexSlot>,
    /// Each camera with the retrieval mode of its operation (a new index must still serve it).
    cameras: Vec<(CameraConfig, RetrievalMode)>,
    model_sha256: String,
    seen: Option<FileIdentity>,
}

impl IndexReloader {
    pub fn new(
        path: &Path,
        slot: Arc<IndexSlot>,
        cameras: Vec<(CameraConfig, RetrievalMode)>,
        model_sha256: String,
    ) -> Self {
        Self { path: path.to_path_buf(), seen: identity(path), slot, cameras, model_sha256 }
    }

    /// Checks the path; `force` (SIGHUP) reopens even an unchanged file. Returns true if the index was replaced.
    pub fn poll(&mut self, force: bool) -> bool {
        let now = identity(&self.path);
        if !force && now == self.seen {
            return false;
        }
        // Remember this identity whatever the outcome, so a bad file is reported once, not every second.
        self.seen = now;
        let trigger = if force { "SIGHUP" } else { "file_change" };
        match self.load() {
            Ok(index) => {
                let old = self.slot.current();
                tracing::info!(index = %self.path.display(), old_content_id = %old.content_id(),
                    new_content_id = %index.content_id(), entries = index.len(), trigger = %trigger, "{}", failrag_process::log_events::INDEX_REPLACED);
                self.slot.replace(index);
                true
            }
            Err(e) => {
                tracing::error!(index = %self.path.display(), trigger = %trigger, "{}: {e:#}", failrag_process::log_events::INDEX_REFUSED);
                false
            }
        }
    }

    fn load(&self) -> Result<Index> {
        let new = Index::read(&self.path).with_context(|| format!("opening {}", self.path.display()))?;
        new.check_model(&self.model_sha256)?;
        failrag_method::preflight::check_compositor(&new)?;
        let old = self.slot.current();
        if new.embeddings() != old.embeddings() {
            bail!(
                "the new index holds {} embeddings, the running one {}; that needs a restart",
                new.embeddings().name(),
                old.embeddings().name()
            );
        }
        for (camera, mode) in &self.cameras {
            check_retrieval(&new, camera, *mode)?;
            let now = composition_for(&new, camera)?;
            let before = composition_for(&old, camera)?;
            if now != before {
                bail!(
                    "camera {}: the new index composes {:?} windows differently; that needs a restart",
                    camera.name,
                    camera.operation
                );
            }
        }
        Ok(new)
    }
}
