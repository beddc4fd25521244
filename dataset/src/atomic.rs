//! The one way Cusgail writes a file or a directory: into a temporary
//! beside the destination, synced, then renamed over it, so that a reader
//! (or a crash) sees the old version or the new one, never half of one.
//! Data sets, recordings, replay's checkpoints, the learner's checkpoints
//! and published weights all go through here.

use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// `err` with the path it concerns in its message (the kind is kept).
fn at(path: &Path, what: &str, err: std::io::Error) -> std::io::Error {
    std::io::Error::new(err.kind(), format!("{}: {what}: {err}", path.display()))
}

/// `<dir>/.<name>.<pid>.<n>.tmp` for a destination `<dir>/<name>`: hidden,
/// never taken for a finished file by listings that match names, and its
/// own for every writer (two processes, or two threads, writing one
/// destination never share a temporary).
fn temporary_of(destination: &Path) -> std::io::Result<PathBuf> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let name = destination
        .file_name()
        .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, "is not a file path"))
        .map_err(|e| at(destination, "cannot write", e))?;
    let mut temporary = std::ffi::OsString::from(".");
    temporary.push(name);
    temporary.push(format!(".{}.{}.tmp", std::process::id(), NEXT.fetch_add(1, Ordering::Relaxed)));
    Ok(destination.with_file_name(temporary))
}

/// The destination a temporary's `name` is for (see [`temporary_of`]), or
/// none if the name is not one of this module's temporaries.
fn destination_of(name: &std::ffi::OsStr) -> Option<&str> {
    let inner = name.to_str()?.strip_prefix('.')?.strip_suffix(".tmp")?;
    let mut parts = inner.rsplitn(3, '.');
    let numbered = |part: Option<&str>| part.is_some_and(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_digit()));
    (numbered(parts.next()) && numbered(parts.next())).then_some(())?;
    parts.next().filter(|destination| !destination.is_empty())
}

/// Removes the temporaries in `dir` (of the destination named `of`, or all)
/// that no writer holds: each writer holds an exclusive lock on its
/// temporary until it is in place, and the kernel drops the lock of a
/// process that dies, so what can be locked was left by a crash. Returns
/// what was removed, with its size in bytes.
fn remove_abandoned(dir: &Path, of: Option<&std::ffi::OsStr>) -> Vec<(PathBuf, u64)> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut removed = Vec::new();
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(destination) = destination_of(&name) else { continue };
        if of.is_some_and(|of| of.to_str() != Some(destination)) {
            continue;
        }
        let path = entry.path();
        let Ok(held) = File::open(&path) else { continue };
        if held.try_lock().is_err() {
            continue;
        }
        let bytes = size_of(&path);
        let gone = if path.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) };
        if gone.is_ok() {
            removed.push((path, bytes));
        }
    }
    removed
}

/// Removes every temporary in `dir` that a writer abandoned by crashing
/// (a checkpoint cut by kill -9), each reported with its size as a warning;
/// returns what was removed, with its size in bytes.
pub fn remove_abandoned_temporaries(dir: &Path) -> Vec<(PathBuf, u64)> {
    let removed = remove_abandoned(dir, None);
    for (path, bytes) in &removed {
        tracing::warn!(path = %path.display(), bytes, "removed what a write cut short by a crash left");
    }
    removed
}

/// Bytes of a file, or of the files under a directory.
fn size_of(path: &Path) -> u64 {
    match std::fs::read_dir(path) {
        Ok(entries) => entries.flatten().map(|e| size_of(&e.path())).sum(),
        Err(_) => std::fs::metadata(path).map_or(0, |m| m.len()),
    }
}

/// Opens `temporary` (a file or directory just made) and locks it, so that
/// [`remove_abandoned`] leaves it alone while this process lives.
fn hold(temporary: &Path) -> std::io::Result<File> {
    let held = File::open(temporary).map_err(|e| at(temporary, "cannot open", e))?;
    lock(&held, temporary)?;
    Ok(held)
}

/// Takes the exclusive lock that marks `file` (the temporary at `path`) as
/// being written.
fn lock(file: &File, path: &Path) -> std::io::Result<()> {
    file.try_lock().map_err(|e| at(path, "cannot lock", std::io::Error::other(e.to_string())))
}

/// The directory `path` is in (`.` for a bare name).
fn parent_of(path: &Path) -> &Path {
    path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."))
}

/// Refuses a destination that cannot be written before any work is done
/// for it: a directory, or a path whose directory does not exist. The
/// error says why; the caller names the path.
pub fn check_destination(destination: &Path) -> std::io::Result<()> {
    if destination.is_dir() {
        return Err(std::io::Error::other("is a directory; name a file"));
    }
    if destination.file_name().is_none() {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, "is not a file path"));
    }
    let parent = parent_of(destination);
    if !parent.is_dir() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::NotFound,
            format!("its directory {} does not exist", parent.display()),
        ));
    }
    Ok(())
}

fn sync_parent(path: &Path) -> std::io::Result<()> {
    let parent = parent_of(path);
    File::open(parent).and_then(|d| d.sync_all()).map_err(|e| at(parent, "cannot sync the directory", e))
}

/// A file being written: [`Write`] and [`Seek`] go to the temporary;
/// [`Self::commit`] moves it into place; dropped uncommitted, it is removed
/// and the destination is untouched.
pub struct AtomicFile {
    file: Option<File>,
    temporary: PathBuf,
    destination: PathBuf,
}

impl AtomicFile {
    /// Starts writing `destination`, whose directory must exist (a
    /// mistyped directory is an error, never created silently). Temporaries
    /// of the same destination that crashed writers left are removed.
    pub fn create(destination: &Path) -> std::io::Result<Self> {
        check_destination(destination).map_err(|e| at(destination, "cannot write", e))?;
        remove_abandoned(parent_of(destination), destination.file_name());
        let temporary = temporary_of(destination)?;
        let file = File::create_new(&temporary).map_err(|e| at(&temporary, "cannot create", e))?;
        lock(&file, &temporary)?;
        Ok(Self { file: Some(file), temporary, destination: destination.to_path_buf() })
    }

    /// The file the data goes to until [`Self::commit`].
    pub fn temporary(&self) -> &Path {
        &self.temporary
    }

    fn file(&mut self) -> &mut File {
        self.file.as_mut().expect("open until committed")
    }

    /// Syncs the data and renames it onto the destination; the file stays
    /// locked until it is in place. On failure the temporary is removed
    /// (by drop) and the destination is untouched.
    pub fn commit(mut self) -> std::io::Result<()> {
        self.file().sync_all().map_err(|e| at(&self.temporary, "cannot sync", e))?;
        std::fs::rename(&self.temporary, &self.destination)
            .map_err(|e| at(&self.destination, "cannot move the finished file into place", e))?;
        self.file = None;
        sync_parent(&self.destination)
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file().write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file().flush()
    }
}

impl Seek for AtomicFile {
    fn seek(&mut self, position: SeekFrom) -> std::io::Result<u64> {
        self.file().seek(position)
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.temporary);
        }
    }
}

/// Writes `bytes` to `destination` atomically.
pub fn write_file(destination: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut file = AtomicFile::create(destination)?;
    file.write_all(bytes).map_err(|e| at(file.temporary(), "cannot write", e))?;
    file.commit()
}

/// A directory being filled: files go under [`Self::path`] (a temporary
/// directory); [`Self::commit`] syncs them and renames the directory onto
/// the destination, replacing an existing one; dropped uncommitted, it is
/// removed.
pub struct AtomicDir {
    temporary: PathBuf,
    destination: PathBuf,
    /// The lock on the temporary, held until it is in place.
    held: Option<File>,
}

impl AtomicDir {
    /// Starts filling `destination`, whose parent directory must exist.
    /// Temporaries of the same destination that crashed writers left are
    /// removed.
    pub fn create(destination: &Path) -> std::io::Result<Self> {
        let parent = parent_of(destination);
        remove_abandoned(parent, destination.file_name());
        let temporary = temporary_of(destination)?;
        std::fs::create_dir(&temporary).map_err(|e| at(&temporary, "cannot create", e))?;
        let held = match hold(&temporary) {
            Ok(held) => held,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&temporary);
                return Err(e);
            }
        };
        Ok(Self { temporary, destination: destination.to_path_buf(), held: Some(held) })
    }

    pub fn path(&self) -> &Path {
        &self.temporary
    }

    pub fn commit(mut self) -> std::io::Result<()> {
        let entries = std::fs::read_dir(&self.temporary).map_err(|e| at(&self.temporary, "cannot list", e))?;
        for entry in entries {
            let path = entry.map_err(|e| at(&self.temporary, "cannot list", e))?.path();
            File::open(&path).and_then(|f| f.sync_all()).map_err(|e| at(&path, "cannot sync", e))?;
        }
        if self.destination.exists() {
            std::fs::remove_dir_all(&self.destination).map_err(|e| at(&self.destination, "cannot replace", e))?;
        }
        std::fs::rename(&self.temporary, &self.destination)
            .map_err(|e| at(&self.destination, "cannot move the finished directory into place", e))?;
        self.held = None;
        sync_parent(&self.destination)
    }
}

impl Drop for AtomicDir {
    fn drop(&mut self) {
        if self.held.take().is_some() {
            let _ = std::fs::remove_dir_all(&self.temporary);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_appears_whole_on_commit_and_not_at_all_when_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        assert!(write_file(&dir.path().join("no/such/dir/x"), b"").is_err(), "directories are not made up");
        write_file(&path, b"old").unwrap();
        let mut file = AtomicFile::create(&path).unwrap();
        file.write_all(b"new, half").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"old", "the destination is untouched while writing");
        drop(file);
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        let names: Vec<_> =
            std::fs::read_dir(path.parent().unwrap()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["out.bin"], "no temporary is left behind");
        write_file(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
    }

    #[test]
    fn writers_of_one_destination_never_share_a_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("weights.bin");
        let mut first = AtomicFile::create(&path).unwrap();
        let mut second = AtomicFile::create(&path).unwrap();
        assert_ne!(first.temporary(), second.temporary());
        first.write_all(b"first").unwrap();
        second.write_all(b"second").unwrap();
        first.commit().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"first");
        second.commit().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary is left behind");
    }

    #[test]
    fn temporaries_a_crash_left_are_removed_and_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        // What a writer killed mid-write leaves: a temporary nobody holds.
        let crashed = dir.path().join(".replay-1.mcap.4242.0.tmp");
        std::fs::write(&crashed, vec![0u8; 1000]).unwrap();
        let crashed_dir = dir.path().join(".checkpoint-7.4242.1.tmp");
        std::fs::create_dir(&crashed_dir).unwrap();
        std::fs::write(crashed_dir.join("model.pt"), b"half").unwrap();
        // Hidden files of other programs are not ours to remove.
        let foreign = dir.path().join(".notes.tmp");
        std::fs::write(&foreign, b"mine").unwrap();
        let mut live = AtomicFile::create(&dir.path().join("replay-2.mcap")).unwrap();
        live.write_all(b"being written").unwrap();
        let mut removed = remove_abandoned_temporaries(dir.path());
        removed.sort();
        assert_eq!(removed, vec![(crashed_dir, 4), (crashed, 1000)]);
        assert!(live.temporary().exists() && foreign.exists());
        live.commit().unwrap();
        // Creating a destination removes its own abandoned temporaries.
        let again = dir.path().join(".replay-2.mcap.4242.9.tmp");
        std::fs::write(&again, b"x").unwrap();
        write_file(&dir.path().join("replay-2.mcap"), b"new").unwrap();
        assert!(!again.exists());
    }

    #[test]
    fn a_destination_that_is_a_directory_is_refused_before_writing() {
        let dir = tempfile::tempdir().unwrap();
        let error = check_destination(dir.path()).unwrap_err().to_string();
        assert!(error.contains("is a directory"), "{error}");
        let error = check_destination(&dir.path().join("no/such/x.mcap")).unwrap_err().to_string();
        assert!(error.contains("no/such does not exist"), "{error}");
        assert!(AtomicFile::create(dir.path()).is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "nothing was made");
    }

    #[test]
    fn a_directory_replaces_the_old_one_on_commit_only() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("checkpoint-1");
        let first = AtomicDir::create(&target).unwrap();
        std::fs::write(first.path().join("a"), b"1").unwrap();
        first.commit().unwrap();
        let second = AtomicDir::create(&target).unwrap();
        std::fs::write(second.path().join("b"), b"2").unwrap();
        drop(second);
        assert!(target.join("a").exists() && !target.join("b").exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary is left behind");
    }
}
