//! TensorBoard event files: the learner's scalars (losses, rewards, traffic
//! metrics) written so that `tensorboard --logdir` plots them while training
//! runs, without TensorFlow or Python on the learner's side.
//!
//! A file is a sequence of TFRecords (framed by
//! `cusgail_proto::tensorboard::records`), each an encoded
//! `tensorboard.Event` (TensorFlow's field numbers). The first
//! record carries the file version readers check; every later one is one
//! step's [`Summary`] of simple values. The file name follows TensorFlow's
//! `events.out.tfevents.<secs>.<host>` pattern, which TensorBoard lists by.

use cusgail_proto::prost::Message;
use cusgail_proto::tensorboard::event::What;
use cusgail_proto::tensorboard::records::write_record;
use cusgail_proto::tensorboard::summary::{Value, value};
use cusgail_proto::tensorboard::{Event, Summary};
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// The version string of TensorFlow's event format 2: TensorBoard reads the
/// first record of a file for it.
const FILE_VERSION: &str = "brain.Event:2";

/// Appends scalar summaries to one new event file.
///
/// Writes are buffered: call [`EventWriter::flush`] after each step's
/// scalars so a running TensorBoard sees them (dropping the writer flushes
/// too, but can only ignore an error there).
pub struct EventWriter {
    // BufWriter flushes itself on drop, which is the flush-on-drop promised
    // above.
    out: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// Creates `dir` if needed and, in it, a new file
    /// `events.out.tfevents.<unix secs>.<hostname>.<pid>.cusgail` starting
    /// with the file-version record.
    ///
    /// Fails with [`io::ErrorKind::AlreadyExists`] rather than overwrite a
    /// file, which only a second writer on the same directory from the same
    /// process in the same second would meet.
    pub fn create(dir: &Path) -> io::Result<Self> {
        fs::create_dir_all(dir)?;
        let secs = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
        let path = dir.join(format!("events.out.tfevents.{secs}.{}.{}.cusgail", hostname(), std::process::id()));
        let file = OpenOptions::new().write(true).create_new(true).open(&path)?;
        let mut writer = Self { out: BufWriter::new(file), path };
        writer.write_event(0, What::FileVersion(FILE_VERSION.to_owned()))?;
        Ok(writer)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Records one scalar `value` under `tag` at `step`.
    pub fn scalar(&mut self, tag: &str, step: i64, value: f64) -> io::Result<()> {
        self.scalars(step, &[(tag, value)])
    }

    /// Records several scalars at `step` in one event. Values are stored as
    /// f32, the only precision TensorBoard's simple values have.
    pub fn scalars(&mut self, step: i64, values: &[(&str, f64)]) -> io::Result<()> {
        let value = values
            .iter()
            .map(|&(tag, v)| Value { tag: tag.to_owned(), value: Some(value::Value::SimpleValue(v as f32)) })
            .collect();
        self.write_event(step, What::Summary(Summary { value }))
    }

    /// Hands everything buffered to the operating system.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    fn write_event(&mut self, step: i64, what: What) -> io::Result<()> {
        let wall_time = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        let event = Event { wall_time, step, what: Some(what) };
        write_record(&mut self.out, &event.encode_to_vec())
    }
}

/// The host's name for the file name, as TensorFlow puts it there. std has
/// no hostname call and the learner runs on Linux, so it is read from procfs.
fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|name| name.trim().to_owned())
        .filter(|name| !name.is_empty())
        .unwrap_or_else(|| "localhost".to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;
    use cusgail_proto::tensorboard::records::read_records;
    use std::process::Command;

    #[test]
    fn tensorboard_file_starts_with_version_then_summaries() {
        let dir = tempfile::tempdir().unwrap();
        let mut writer = EventWriter::create(dir.path()).unwrap();
        writer.scalars(4, &[("a", 0.0), ("b", 2.5)]).unwrap();
        writer.flush().unwrap();
        let name = writer.path().file_name().unwrap().to_str().unwrap().to_owned();
        assert!(name.starts_with("events.out.tfevents.") && name.ends_with(".cusgail"), "{name}");

        let bytes = fs::read(writer.path()).unwrap();
        let events: Vec<Event> = read_records(&bytes).unwrap().into_iter().map(|r| Event::decode(r).unwrap()).collect();
        assert_eq!(events.len(), 2);
        assert_eq!(events[0].what, Some(What::FileVersion(FILE_VERSION.to_owned())));
        assert_eq!(events[1].step, 4);
        let Some(What::Summary(summary)) = &events[1].what else { panic!("{:?}", events[1]) };
        let values: Vec<_> = summary.value.iter().map(|v| (v.tag.as_str(), v.value)).collect();
        // The 0.0 is on the wire: the oneof keeps proto3 from dropping it.
        assert_eq!(values, [("a", Some(value::Value::SimpleValue(0.0))), ("b", Some(value::Value::SimpleValue(2.5)))]);
    }

    #[test]
    fn tensorboard_reads_back_scalars() {
        let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
        if !python.exists() {
            eprintln!("skipped: {} is missing (the tensorboard Python package lives there)", python.display());
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        {
            let mut writer = EventWriter::create(dir.path()).unwrap();
            for step in 0..3 {
                writer.scalar("loss/policy", step, 1.5 - step as f64).unwrap();
            }
            writer.scalars(3, &[("loss/policy", -0.25), ("reward/mean", 7.0)]).unwrap();
            // No flush: dropping the writer must flush.
        }
        let script = "import json, sys\n\
            from tensorboard.backend.event_processing.event_accumulator import EventAccumulator\n\
            acc = EventAccumulator(sys.argv[1])\n\
            acc.Reload()\n\
            print(json.dumps({'version': acc.file_version, 'scalars': {t: [[e.step, e.value] for e in \
            acc.Scalars(t)] for t in acc.Tags()['scalars']}}))\n";
        let output = Command::new(&python).arg("-c").arg(script).arg(dir.path()).output().unwrap();
        assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
        let read: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        assert_eq!(
            read,
            serde_json::json!({
                "version": 2.0,
                "scalars": {
                    "loss/policy": [[0, 1.5], [1, 0.5], [2, -0.5], [3, -0.25]],
                    "reward/mean": [[3, 7.0]],
                },
            })
        );
    }
}
