//! The temporary files of [`crate::batch::write_atomically`]: short names that fit any
//! output name, and a registry of the ones alive, so that a program stopped by a signal
//! can remove them ([`remove_all`]) before it exits.

use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};

/// The temporary files being written now.
static LIVE: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());
/// Tells apart the temporaries of one process (threads may write at once).
static NEXT: AtomicU64 = AtomicU64::new(0);

fn live() -> MutexGuard<'static, Vec<PathBuf>> {
    // A panic while the lock was held leaves the list itself intact.
    LIVE.lock().unwrap_or_else(|e| e.into_inner())
}

/// A fresh temporary name in `dir` for the output `name`: `.mtft-` and 16 hex digits of
/// a hash of the name, the process and a counter, `.tmp`: 26 bytes whatever the output's
/// name is, so an output name of up to NAME_MAX (255) bytes has a temporary beside it.
pub fn name_in(dir: &Path, name: &std::ffi::OsStr) -> PathBuf {
    let mut h = DefaultHasher::new();
    name.hash(&mut h);
    std::process::id().hash(&mut h);
    NEXT.fetch_add(1, Ordering::Relaxed).hash(&mut h);
    dir.join(format!(".mtft-{:016x}.tmp", h.finish()))
}

/// A temporary file, registered until dropped; dropping it removes the file unless
/// [`Temporary::keep`] said it was renamed into place.
#[derive(Debug)]
pub struct Temporary {
    path: PathBuf,
    kept: bool,
}

impl Temporary {
    /// Creates the file at `path` (which must not exist) and registers it. The
    /// registry's lock is held while the file is created, so that [`remove_all`] never
    /// misses a file that is being created.
    pub fn create(path: PathBuf) -> std::io::Result<(Temporary, std::fs::File)> {
        let mut live = live();
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)?;
        live.push(path.clone());
        Ok((Temporary { path, kept: false }, file))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Renames the file to `to` and unregisters it.
    pub fn rename_to(mut self, to: &Path) -> std::io::Result<()> {
        let mut live = live();
        std::fs::rename(&self.path, to)?;
        live.retain(|p| p != &self.path);
        self.kept = true;
        Ok(())
    }
}

impl Drop for Temporary {
    fn drop(&mut self) {
        if self.kept {
            return;
        }
        let mut live = live();
        let _ = std::fs::remove_file(&self.path);
        live.retain(|p| p != &self.path);
    }
}

/// Removes every temporary file being written, and keeps the lock: no new one is
/// created after this (the caller is about to exit).
pub fn remove_all() {
    let live = live();
    for p in live.iter() {
        let _ = std::fs::remove_file(p);
    }
    std::mem::forget(live);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_short_and_distinct() {
        let long = "x".repeat(255);
        let a = name_in(Path::new("d"), long.as_ref());
        let b = name_in(Path::new("d"), long.as_ref());
        assert_ne!(a, b);
        assert_eq!(a.file_name().unwrap().len(), 26, "{a:?}");
    }

    #[test]
    fn a_dropped_temporary_is_removed() {
        let dir = tempfile::tempdir().unwrap();
        let p = name_in(dir.path(), "out.csv".as_ref());
        let (t, _f) = Temporary::create(p.clone()).unwrap();
        assert!(p.exists());
        assert!(live().contains(&p));
        drop(t);
        assert!(!p.exists());
        assert!(!live().contains(&p));
    }
}
