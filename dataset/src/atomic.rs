//! The one way Cusgail writes a file or a directory: into a temporary
//! beside the destination, synced, then renamed over it, so that a reader
//! (or a crash) sees the old version or the new one, never half of one.
//! Data sets, recordings, replay's checkpoints, the learner's checkpoints
//! and published weights all go through here.

use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// `err` with the path it concerns in its message (the kind is kept).
fn at(path: &Path, what: &str, err: std::io::Error) -> std::io::Error {
    std::io::Error::new(err.kind(), format!("{}: {what}: {err}", path.display()))
}

/// `<dir>/.<name>.tmp` for a destination `<dir>/<name>`: hidden, and never
/// taken for a finished file by directory listings that match names.
fn temporary_of(destination: &Path) -> std::io::Result<PathBuf> {
    let name = destination
        .file_name()
        .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, "is not a file path"))
        .map_err(|e| at(destination, "cannot write", e))?;
    let mut temporary = std::ffi::OsString::from(".");
    temporary.push(name);
    temporary.push(".tmp");
    Ok(destination.with_file_name(temporary))
}

fn sync_parent(path: &Path) -> std::io::Result<()> {
    let parent = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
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
    /// mistyped directory is an error, never created silently).
    pub fn create(destination: &Path) -> std::io::Result<Self> {
        let temporary = temporary_of(destination)?;
        let file = File::create(&temporary).map_err(|e| at(&temporary, "cannot create", e))?;
        Ok(Self { file: Some(file), temporary, destination: destination.to_path_buf() })
    }

    /// The file the data goes to until [`Self::commit`].
    pub fn temporary(&self) -> &Path {
        &self.temporary
    }

    fn file(&mut self) -> &mut File {
        self.file.as_mut().expect("open until committed")
    }

    /// Syncs the data and renames it onto the destination.
    pub fn commit(mut self) -> std::io::Result<()> {
        let file = self.file.take().expect("committed once");
        file.sync_all().map_err(|e| at(&self.temporary, "cannot sync", e))?;
        drop(file);
        std::fs::rename(&self.temporary, &self.destination)
            .map_err(|e| at(&self.destination, "cannot move the finished file into place", e))?;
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
    committed: bool,
}

impl AtomicDir {
    /// Starts filling `destination`, whose parent directory must exist.
    pub fn create(destination: &Path) -> std::io::Result<Self> {
        let temporary = temporary_of(destination)?;
        // A leftover of a crash mid-write is garbage by construction.
        let _ = std::fs::remove_dir_all(&temporary);
        std::fs::create_dir(&temporary).map_err(|e| at(&temporary, "cannot create", e))?;
        Ok(Self { temporary, destination: destination.to_path_buf(), committed: false })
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
        self.committed = true;
        sync_parent(&self.destination)
    }
}

impl Drop for AtomicDir {
    fn drop(&mut self) {
        if !self.committed {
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
