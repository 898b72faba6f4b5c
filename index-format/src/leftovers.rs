//! What a writer killed mid-write leaves beside an index: its temporary file and spool files, named
//! `.<index name>.{tmp,thumbs,frames}-<pid>-<n>` ([`crate::IndexWriter`]). A writer removes its own when it fails; a
//! killed one cannot, and each such file may be as large as the index. The next writer of that index removes them,
//! while it holds the [`crate::WriteLock`] and only those of processes that are gone, so a writer still at work (one
//! that did not take the lock, an older version's) keeps its files.

use std::path::{Path, PathBuf};

/// Whether the process `pid` has ended, as far as this machine can tell: on Linux, no `/proc/<pid>`. Where there is
/// no `/proc` at all, every process counts as alive (nothing is removed on a guess).
pub fn process_is_gone(pid: u32) -> bool {
    let proc = Path::new("/proc");
    proc.join("self").exists() && !proc.join(pid.to_string()).exists()
}

/// The pid in a temporary name's `<prefix><pid>-<n>` tail, if `name` is one of `prefixes`'.
fn writer_pid(name: &str, prefixes: &[String]) -> Option<u32> {
    let tail = prefixes.iter().find_map(|p| name.strip_prefix(p.as_str()))?;
    let (pid, n) = tail.split_once('-')?;
    n.parse::<u64>().ok()?;
    pid.parse().ok()
}

/// Removes the files that writers of `index_path` which are gone left beside it; returns what was removed.
pub fn remove_index_leftovers(index_path: &Path) -> Vec<PathBuf> {
    let Some(name) = index_path.file_name().map(|n| n.to_string_lossy().into_owned()) else { return Vec::new() };
    let dir = match index_path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let prefixes: Vec<String> = ["tmp", "thumbs", "frames"].iter().map(|k| format!(".{name}.{k}-")).collect();
    let Ok(entries) = std::fs::read_dir(&dir) else { return Vec::new() };
    let mut removed = Vec::new();
    for e in entries.flatten() {
        let file_name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = writer_pid(&file_name, &prefixes) else { continue };
        if pid != std::process::id() && process_is_gone(pid) && std::fs::remove_file(e.path()).is_ok() {
            removed.push(e.path());
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pid no process has: above the kernel's pid_max (at most 2^22).
    const GONE: u32 = 9_999_999;

    #[test]
    fn a_gone_writers_files_go_and_a_living_ones_stay() {
        let dir = tempfile::tempdir().expect("tempdir");
        let index = dir.path().join("cell.fidx");
        std::fs::write(&index, b"index").expect("write");
        let gone: Vec<PathBuf> =
            ["tmp", "thumbs", "frames"].iter().map(|k| dir.path().join(format!(".cell.fidx.{k}-{GONE}-0"))).collect();
        let alive = dir.path().join(format!(".cell.fidx.tmp-{}-3", std::process::id()));
        let parent = std::os::unix::process::parent_id();
        let parents = dir.path().join(format!(".cell.fidx.tmp-{parent}-1"));
        let other_index = dir.path().join(format!(".other.fidx.tmp-{GONE}-0"));
        let not_ours = dir.path().join(format!(".cell.fidx.tmp-{GONE}"));
        for f in gone.iter().chain([&alive, &parents, &other_index, &not_ours]) {
            std::fs::write(f, b"partial").expect("write");
        }
        let mut removed = remove_index_leftovers(&index);
        removed.sort();
        let mut want = gone.clone();
        want.sort();
        assert_eq!(removed, want);
        for f in [&index, &alive, &parents, &other_index, &not_ours] {
            assert!(f.exists(), "{} was removed", f.display());
        }
    }
}
