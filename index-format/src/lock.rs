//! The one lock every writer of an index file takes: a read-modify-rename (teaching a label, `index add`, `index
//! remove`) and a rebuild (`index build`) at the same moment would otherwise lose one of the changes while both report
//! success. The lock is an advisory exclusive lock (`flock`) on a file beside the index, `.<name>.lock`, held from
//! before the index is read to after the new file is renamed into place; readers (the agent's reloader, search) never
//! take it, since a rename is atomic for them.

use std::fs::{File, OpenOptions, TryLockError};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Why the lock was not taken.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("cannot open the index's lock file {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("another writer has held {path} for {waited_s:.0} s (a label, `index add`, `remove` or `build` of the same index); try again when it is done")]
    Busy { path: PathBuf, waited_s: f64 },
}

/// The writer's lock of one index path; released when dropped (and by the kernel if the process dies).
#[derive(Debug)]
pub struct WriteLock {
    _file: File,
    path: PathBuf,
    leftovers: Vec<PathBuf>,
}

impl WriteLock {
    /// The lock file of `index_path`: `.<file name>.lock` in the same folder.
    pub fn path_for(index_path: &Path) -> PathBuf {
        let name = index_path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "index".into());
        index_path.with_file_name(format!(".{name}.lock"))
    }

    /// Takes the lock of `index_path`, waiting up to `wait` for another writer to finish.
    pub fn acquire(index_path: &Path, wait: Duration) -> Result<Self, LockError> {
        let path = Self::path_for(index_path);
        // flock needs no write access: a lock file another user made (root running `index add` by hand) is opened
        // read-only by the service account and locks all the same.
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .or_else(|e| if e.kind() == std::io::ErrorKind::PermissionDenied { File::open(&path) } else { Err(e) })
            .map_err(|source| LockError::Io { path: path.clone(), source })?;
        let started = Instant::now();
        loop {
            match file.try_lock() {
                Ok(()) => {
                    // The lock's holder is the one writer of this index now: what gone ones left can go.
                    let leftovers = crate::leftovers::remove_index_leftovers(index_path);
                    return Ok(Self { _file: file, path, leftovers });
                }
                Err(TryLockError::WouldBlock) if started.elapsed() < wait => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(TryLockError::WouldBlock) => {
                    return Err(LockError::Busy { path, waited_s: started.elapsed().as_secs_f64() })
                }
                Err(TryLockError::Error(source)) => return Err(LockError::Io { path, source }),
            }
        }
    }

    /// The lock file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The files of killed writers this lock's taking removed ([`crate::leftovers`]), for the holder to log.
    pub fn leftovers_removed(&self) -> &[PathBuf] {
        &self.leftovers
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_writer_at_a_time_and_the_lock_goes_with_its_holder() {
        let dir = tempfile::tempdir().expect("tempdir");
        let index = dir.path().join("cell.fidx");
        let first = WriteLock::acquire(&index, Duration::ZERO).expect("free");
        assert_eq!(first.path(), dir.path().join(".cell.fidx.lock"));
        let busy = WriteLock::acquire(&index, Duration::from_millis(60)).expect_err("held");
        assert!(matches!(busy, LockError::Busy { .. }) && busy.to_string().contains("another writer"), "{busy}");
        // A lock file without write permission (another user's) still locks.
        let read_only = dir.path().join("ro.fidx");
        drop(WriteLock::acquire(&read_only, Duration::ZERO).expect("made"));
        let lock_file = WriteLock::path_for(&read_only);
        std::fs::set_permissions(&lock_file, std::os::unix::fs::PermissionsExt::from_mode(0o444)).expect("chmod");
        let held = WriteLock::acquire(&read_only, Duration::ZERO).expect("read-only lock file");
        assert!(matches!(WriteLock::acquire(&read_only, Duration::ZERO), Err(LockError::Busy { .. })));
        drop(held);
        // Another index in the same folder has its own lock.
        drop(WriteLock::acquire(&dir.path().join("other.fidx"), Duration::ZERO).expect("other index"));
        // A waiting writer gets it as soon as the holder is done.
        let waiter = std::thread::spawn({
            let index = index.clone();
            move || WriteLock::acquire(&index, Duration::from_secs(10)).map(|_| ())
        });
        std::thread::sleep(Duration::from_millis(100));
        drop(first);
        waiter.join().expect("thread").expect("taken after release");
    }
}
