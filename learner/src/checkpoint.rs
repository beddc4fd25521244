//! Checkpoint files: `<dir>/checkpoint-<iteration>/` holding `tensors.ot`
//! (every variable and optimiser moment, libtorch's format) and
//! `state.json` (config, counters, normaliser, shuffler). A checkpoint is
//! written atomically (`cusgail_dataset::atomic::AtomicDir`), so a
//! crash never leaves a half-written one under the final name; reading takes
//! the newest that loads, reporting any newer one that does not.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use cusgail_dataset::atomic::AtomicDir;
use tch::Tensor;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot write tensors to {path}: {source}")]
    Save { path: PathBuf, source: tch::TchError },
    #[error("checkpoint {path} is unusable: {reason}")]
    Corrupt { path: PathBuf, reason: String },
}

const PREFIX: &str = "checkpoint-";

pub fn write(
    dir: &Path,
    iteration: u64,
    tensors: &[(String, Tensor)],
    state: &[u8],
) -> Result<PathBuf, CheckpointError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| CheckpointError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    // Checkpoints are named by iteration, so one cut short by a crash is
    // never written over: its temporary goes here.
    cusgail_dataset::atomic::remove_abandoned_temporaries(dir);
    let target = dir.join(format!("{PREFIX}{iteration:010}"));
    let written = AtomicDir::create(&target).map_err(io(dir))?;
    let tensors_path = written.path().join("tensors.ot");
    let cpu: Vec<(String, Tensor)> =
        tensors.iter().map(|(n, t)| (n.clone(), t.to_device(tch::Device::Cpu).contiguous())).collect();
    // Serialised in memory, then written by Rust: libtorch writing a file
    // itself aborts the process when a write fails (its zip writer throws
    // from a destructor on a full disk), where this is an error to report.
    let buffer = SharedBuffer::default();
    Tensor::save_multi_to_stream(&cpu, buffer.clone())
        .map_err(|source| CheckpointError::Save { path: tensors_path.clone(), source })?;
    std::fs::write(&tensors_path, buffer.take()).map_err(io(&tensors_path))?;
    let state_path = written.path().join("state.json");
    std::fs::write(&state_path, state).map_err(io(&state_path))?;
    written.commit().map_err(io(&target))?;
    Ok(target)
}

/// Bytes written through clones of one buffer (libtorch takes its stream
/// by value and keeps it until it is done).
#[derive(Clone, Default)]
struct SharedBuffer(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

impl SharedBuffer {
    fn take(&self) -> Vec<u8> {
        std::mem::take(&mut self.0.lock().unwrap())
    }
}

impl std::io::Write for SharedBuffer {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

pub struct Loaded {
    pub path: PathBuf,
    pub tensors: BTreeMap<String, Tensor>,
    pub state: Vec<u8>,
}

/// The newest checkpoint under `dir` that reads back whole.
pub fn read_latest(dir: &Path) -> Result<Option<Loaded>, CheckpointError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(CheckpointError::Io { path: dir.to_path_buf(), source }),
    };
    let mut candidates: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(PREFIX)))
        .collect();
    candidates.sort();
    while let Some(path) = candidates.pop() {
        match read(&path) {
            Ok(loaded) => return Ok(Some(loaded)),
            Err(e) => tracing::warn!("skipping checkpoint: {e}"),
        }
    }
    Ok(None)
}

fn read(path: &Path) -> Result<Loaded, CheckpointError> {
    let corrupt = |reason: String| CheckpointError::Corrupt { path: path.to_path_buf(), reason };
    let state = std::fs::read(path.join("state.json")).map_err(|e| corrupt(format!("state.json: {e}")))?;
    let tensors = Tensor::load_multi(path.join("tensors.ot")).map_err(|e| corrupt(format!("tensors.ot: {e}")))?;
    Ok(Loaded { path: path.to_path_buf(), tensors: tensors.into_iter().collect(), state })
}
