//! Hot replacement of the index. The agent watches the index path (device, inode, size, mtime, checked every
//! second) and listens for SIGHUP. A new file is opened and checked — same embedding model, every camera's
//! operation and rate present, the same composition settings as the live windows use — before it replaces the old
//! one. Retrievers take the current index once per window, so the switch happens between windows and no window is
//! dropped; a file that fails any check is refused with an error in the log, and the old index stays in service.
//! Each index is read into the agent's own memory, so a file rewritten in place (`cp` over it) cannot pull pages
//! from under a search: a half-written file is refused, and the finished one taken at the next check.

use anyhow::{bail, Context, Result};
use failrag_index::Index;
use failrag_method::plan::CameraPlan;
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
    /// Each camera's plan, as its pipeline serves it (a new index must still serve it so).
    plans: Vec<CameraPlan>,
    model_sha256: String,
    seen: Option<FileIdentity>,
}

impl IndexReloader {
    pub fn new(path: &Path, slot: Arc<IndexSlot>, plans: Vec<CameraPlan>, model_sha256: String) -> Self {
        Self { path: path.to_path_buf(), seen: identity(path), slot, plans, model_sha256 }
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
        for plan in &self.plans {
            plan.still_served_by(&new)?;
        }
        Ok(new)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use failrag_index::{ElementType, EntryRecord, IndexWriter, ModelIdentity, OperationSettings};
    use failrag_method::compose::{plan_composition, COMPOSITOR_VERSION};
    use failrag_method::config::AgentConfig;

    const TEMPLATE: &str = r#"{"overall_operation": {"status": "normal | anomalous | unknown"}}"#;

    /// An index of `entries` entries of operation `pick` at `rate_hz`, composed `frames` to a window, by `model`.
    fn write(path: &Path, model: &str, frames: u32, rate_hz: f32, entries: usize) {
        write_as(path, model, frames, rate_hz, entries, false)
    }

    /// [`write`], with `pick` composed of frame differences when `difference`.
    fn write_as(path: &Path, model: &str, frames: u32, rate_hz: f32, entries: usize, difference: bool) {
        let model = ModelIdentity { name: "m".into(), sha256: model.repeat(32), input_size: 224, embedding_dim: 2 };
        let op = OperationSettings {
            name: "pick".into(),
            template_json: TEMPLATE.into(),
            composition: plan_composition(frames, 64, 48, 64),
        };
        let mut w = IndexWriter::create(path, model, vec![op], ElementType::F32)
            .expect("create")
            .with_compositor(COMPOSITOR_VERSION);
        if difference {
            w = w.with_difference(&["pick".into()]).expect("pick is an operation");
        }
        for i in 0..entries {
            let record = EntryRecord {
                operation: "pick".into(),
                scenario: "normal".into(),
                rate_hz,
                instance: format!("i{i}"),
                ground_truth_json: r#"{"overall_operation": {"status": "normal"}}"#.into(),
            };
            w.push(record, &[1.0, i as f32], None).expect("push");
        }
        w.finish().expect("finish");
    }

    /// The reloader takes a sound replacement between windows and refuses, keeping the old index in service, one
    /// of another model, one without the camera's rate, and one that composes the camera's windows differently.
    #[test]
    fn a_replacement_is_taken_only_if_it_still_serves_every_plan() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("index.fidx");
        write(&path, "ab", 4, 1.0, 2);
        let config = dir.path().join("agent.toml");
        std::fs::write(
            &config,
            "model = \"m.onnx\"\nindex = \"index.fidx\"\n[[camera]]\nname = \"cell1\"\noperation = \"pick\"\nrate_hz = 1.0\n",
        )
        .expect("write config");
        let cfg = AgentConfig::load(&config).expect("config");
        let index = Index::read(&path).expect("index");
        let plans = failrag_method::plan::plan_cameras(&config, &cfg, &index).expect("plans");
        assert_eq!(plans[0].composition.frames_per_window, 4);
        let slot = Arc::new(IndexSlot::new(index));
        let mut reloader = IndexReloader::new(&path, Arc::clone(&slot), plans, "ab".repeat(32));
        assert!(!reloader.poll(false), "an unchanged file is left alone");

        let refused =
            [("cd", 4, 1.0, "another model"), ("ab", 4, 2.0, "no entries at the rate"), ("ab", 6, 1.0, "N = 6")];
        for (model, frames, rate, what) in refused {
            write(&path, model, frames, rate, 3);
            assert!(!reloader.poll(false), "{what}: refused");
            assert_eq!(slot.current().len(), 2, "{what}: the old index stays in service");
        }
        let why = reloader.load().err().expect("N = 6 is still at the path");
        assert!(format!("{why:#}").contains("composes"), "{why:#}");
        write_as(&path, "ab", 4, 1.0, 3, true);
        assert!(!reloader.poll(false), "frame differences: refused");
        let why = reloader.load().err().expect("the difference index is at the path");
        assert!(format!("{why:#}").contains("of frame differences; that needs a restart"), "{why:#}");

        write(&path, "ab", 4, 1.0, 5);
        assert!(reloader.poll(false), "a sound replacement is taken");
        assert_eq!(slot.current().len(), 5);
        assert!(!reloader.poll(false), "and taken once");
        assert!(reloader.poll(true), "SIGHUP reopens even an unchanged file");
    }
}
