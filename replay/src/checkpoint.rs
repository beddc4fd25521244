//! Checkpoints of the tables to MCAP, written atomically, and restoring the
//! newest good one on start.
//!
//! A checkpoint is `replay-<millis>.mcap` in the checkpoint directory: the
//! layout (`/replay/layout`, a `StreamHeader`) and the expert and generated
//! tables' samples in order (`/replay/<table>`, `TrajectoryChunk`s of up to
//! 4096 samples), then `/replay/end` with the sample counts, so a file cut
//! short anywhere is recognised as incomplete. Files are written atomically
//! (`cusgail_dataset::atomic`), so a crash mid-write never hides the
//! previous good checkpoint.
//!
//! The rollout table is not kept: the learner takes its samples once, and
//! those it took after the checkpoint would come back from it and be
//! trained on twice. On-policy rollouts are at most `max_policy_lag`
//! versions from being dropped anyway; the actors refill the table.

use crate::state::{State, Table, layout_of};
use crate::store::Store;
use crate::tables::ExpertTable;
use cusgail_dataset::atomic::AtomicFile;
use cusgail_proto::cusgail::v1::{CheckpointResponse, StreamHeader, TrajectoryChunk};
use cusgail_proto::prost::Message;
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

const LAYOUT_TOPIC: &str = "/replay/layout";
const END_TOPIC: &str = "/replay/end";
const CHUNK_SAMPLES: usize = 4096;
/// Checkpoints kept in the directory; older ones are removed.
const KEEP: usize = 3;

#[derive(Debug, thiserror::Error)]
#[error("checkpoint {path}: {message}")]
pub struct CheckpointError {
    pub path: String,
    pub message: String,
}

fn fail(path: &Path, message: impl std::fmt::Display) -> CheckpointError {
    CheckpointError { path: path.display().to_string(), message: message.to_string() }
}

/// [`fail`] with the error's causes: an MCAP write error hides the I/O
/// error (a full disk, a file too large) in its source.
fn failed(path: &Path, error: &dyn std::error::Error) -> CheckpointError {
    fail(path, cusgail_proto::tls::chain(error))
}

/// Chunks covering a store, oldest first: at most [`CHUNK_SAMPLES`], and
/// short enough for a reader's record length limit at any layout.
fn chunks_of(store: &Store) -> impl Iterator<Item = TrajectoryChunk> + '_ {
    let per_chunk = CHUNK_SAMPLES.min(cusgail_dataset::RECORD_LENGTH_LIMIT / 2 / store.layout().sample_bytes()).max(1);
    (0..store.len()).step_by(per_chunk).map(move |start| {
        let indices: Vec<usize> = (start..(start + per_chunk).min(store.len())).collect();
        store.gather(&indices)
    })
}

/// The tables as they were under the lock, so writing does not hold it:
/// the expert table is shared (it never changes), the generated one copied.
pub struct Snapshot {
    header: Option<StreamHeader>,
    expert: Option<Arc<ExpertTable>>,
    generated: Option<Store>,
}

impl Snapshot {
    pub fn of(state: &State) -> Self {
        Self {
            header: state.header.clone(),
            expert: state.expert.clone(),
            generated: state.generated.as_ref().map(|t| t.store().clone()),
        }
    }

    fn tables(&self) -> [(Table, Option<&Store>); 2] {
        [(Table::Expert, self.expert.as_deref().map(ExpertTable::store)), (Table::Generated, self.generated.as_ref())]
    }
}

/// Writes a snapshot of the tables to a new checkpoint in `dir`.
pub fn write(state: &Snapshot, dir: &Path) -> Result<CheckpointResponse, CheckpointError> {
    std::fs::create_dir_all(dir).map_err(|e| fail(dir, format!("cannot create the directory: {e}")))?;
    // A kill -9 mid-write leaves the temporary, never a file under a checkpoint's name.
    cusgail_dataset::atomic::remove_abandoned_temporaries(dir);
    let millis = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis());
    let path = dir.join(format!("replay-{millis:016}.mcap"));
    let samples = write_file(state, &path)?;
    prune(dir);
    Ok(CheckpointResponse { path: path.display().to_string(), samples })
}

fn write_file(state: &Snapshot, path: &Path) -> Result<u64, CheckpointError> {
    let file = AtomicFile::create(path).map_err(|e| failed(path, &e))?;
    let mut writer = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Lz4))
        .create(BufWriter::new(file))
        .map_err(|e| failed(path, &e))?;
    let no_metadata = BTreeMap::new();
    let mut channel = |topic: &str, message: &str| -> Result<u16, CheckpointError> {
        let schema =
            writer.add_schema(message, "protobuf", cusgail_proto::DESCRIPTORS).map_err(|e| failed(path, &e))?;
        writer.add_channel(schema, topic, "protobuf", &no_metadata).map_err(|e| failed(path, &e))
    };
    let layout = channel(LAYOUT_TOPIC, "cusgail.v1.StreamHeader")?;
    let end = channel(END_TOPIC, "cusgail.v1.CheckpointResponse")?;
    let tables = state.tables();
    let mut ids = Vec::new();
    for (table, _) in &tables {
        ids.push(channel(&table_topic(*table), "cusgail.v1.TrajectoryChunk")?);
    }
    let mut sequence = 0u32;
    let mut put = |channel_id: u16, message: &dyn Fn() -> Vec<u8>| {
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time: sequence as u64,
            publish_time: sequence as u64,
        };
        sequence += 1;
        writer.write_to_known_channel(&header, &message()).map_err(|e| failed(path, &e))
    };
    let Some(header) = &state.header else { return Err(fail(path, "replay holds no data yet")) };
    put(layout, &|| header.encode_to_vec())?;
    let mut samples = 0u64;
    for ((_, store), &id) in tables.iter().zip(&ids) {
        if let Some(store) = store {
            for chunk in chunks_of(store) {
                samples += chunk.samples as u64;
                put(id, &|| chunk.encode_to_vec())?;
            }
        }
    }
    put(end, &|| CheckpointResponse { path: String::new(), samples }.encode_to_vec())?;
    writer.finish().map_err(|e| failed(path, &e))?;
    let file = writer.into_inner().into_inner().map_err(|e| fail(path, e.error()))?;
    file.commit().map_err(|e| failed(path, &e))?;
    Ok(samples)
}

fn checkpoints(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("replay-") && n.ends_with(".mcap"))
        })
        .collect();
    files.sort();
    files
}

fn prune(dir: &Path) {
    let files = checkpoints(dir);
    for old in &files[..files.len().saturating_sub(KEEP)] {
        let _ = std::fs::remove_file(old);
    }
}

fn table_topic(table: Table) -> String {
    format!("/replay/{}", table.name())
}

/// What a checkpoint holds.
pub struct Restored {
    pub path: PathBuf,
    pub header: StreamHeader,
    pub tables: BTreeMap<Table, Vec<TrajectoryChunk>>,
    pub samples: u64,
}

impl Restored {
    /// Rebuilds `state`'s tables from this checkpoint. Rollout samples
    /// (which checkpoints of earlier versions hold) are left out: some of
    /// them were served after the checkpoint was written.
    pub fn restore_into(&self, state: &mut State) -> anyhow::Result<()> {
        state.adopt(&self.header)?;
        let none = Vec::new();
        let chunks = |table: Table| self.tables.get(&table).unwrap_or(&none);
        if !chunks(Table::Expert).is_empty() {
            state.set_expert(&self.header, chunks(Table::Expert))?;
        }
        for chunk in chunks(Table::Generated) {
            state.generated.as_mut().expect("adopted above").insert(chunk)?;
        }
        Ok(())
    }
}

/// Reads one checkpoint completely, or says what is wrong with it.
pub fn read(path: &Path) -> Result<Restored, CheckpointError> {
    let stream = cusgail_dataset::mcap_messages(path).map_err(|e| fail(path, format!("cannot read: {e}")))?;
    let (mut header, mut end) = (None, None);
    let mut tables: BTreeMap<Table, Vec<TrajectoryChunk>> = BTreeMap::new();
    for message in stream {
        let message =
            message.map_err(|e| fail(path, format!("not a readable MCAP file, truncated or corrupt: {e}")))?;
        let data = &*message.data;
        let corrupt = |e: cusgail_proto::prost::DecodeError| {
            fail(path, format!("corrupt message on {}: {e}", message.channel.topic))
        };
        match message.channel.topic.as_str() {
            LAYOUT_TOPIC => header = Some(StreamHeader::decode(data).map_err(corrupt)?),
            END_TOPIC => end = Some(CheckpointResponse::decode(data).map_err(corrupt)?),
            topic => {
                let name = topic.strip_prefix("/replay/").unwrap_or(topic);
                let table = Table::parse(name, &Table::ALL).map_err(|e| fail(path, format!("topic {topic}: {e}")))?;
                tables.entry(table).or_default().push(TrajectoryChunk::decode(data).map_err(corrupt)?);
            }
        }
    }
    let header = header.ok_or_else(|| fail(path, "no layout record"))?;
    let end = end.ok_or_else(|| fail(path, "incomplete: no end record"))?;
    let samples: u64 = tables.values().flatten().map(|c| c.samples as u64).sum();
    if samples != end.samples {
        return Err(fail(path, format!("incomplete: {samples} samples, the end record says {}", end.samples)));
    }
    let layout = layout_of(&header);
    for chunk in tables.values().flatten() {
        crate::store::validate(chunk, layout).map_err(|e| fail(path, e))?;
    }
    Ok(Restored { path: path.to_path_buf(), header, tables, samples })
}

/// The newest checkpoint in `dir` that reads completely; the bad ones met
/// on the way are returned too, so the caller can report them.
pub fn latest(dir: &Path) -> (Option<Restored>, Vec<CheckpointError>) {
    let mut errors = Vec::new();
    for path in checkpoints(dir).iter().rev() {
        match read(path) {
            Ok(restored) => return (Some(restored), errors),
            Err(e) => errors.push(e),
        }
    }
    (None, errors)
}
