//! The file side of TensorBoard event files: TFRecord framing of encoded
//! [`Event`]s, as TensorFlow writes and TensorBoard reads them. The learner
//! writes its scalars with [`write_record`]; `cusgail study` reads a run's
//! curves back with [`read_scalars`].
//!
//! A record is the data's length (u64 LE) and its masked CRC, then the data
//! and its masked CRC, both CRCs u32 LE.

use super::Event;
use super::event::What;
use super::summary::value;
use prost::Message;
use std::collections::BTreeMap;
use std::io::{self, Write};
use std::path::Path;

/// Bytes of a record's framing around its data.
const FRAMING: usize = 8 + 4 + 4;
/// The largest record read back: TensorBoard summaries of scalars are a
/// few hundred bytes, so a length beyond this is a damaged file, not data.
const MAX_RECORD: u64 = 64 << 20;

/// Writes one TFRecord holding `data`.
pub fn write_record(out: &mut impl Write, data: &[u8]) -> io::Result<()> {
    let len = (data.len() as u64).to_le_bytes();
    out.write_all(&len)?;
    out.write_all(&masked_crc(&len).to_le_bytes())?;
    out.write_all(data)?;
    out.write_all(&masked_crc(data).to_le_bytes())
}

/// TFRecord's masked CRC32C: TensorFlow rotates and offsets the checksum
/// because a CRC computed over data that itself embeds CRCs is weak.
pub fn masked_crc(data: &[u8]) -> u32 {
    // ((crc >> 15) | (crc << 17)) + 0xa282ead8, in TensorFlow's words.
    crc32c::crc32c(data).rotate_right(15).wrapping_add(0xa282_ead8)
}

/// Splits an event file into its records' data, checking both CRCs of each.
/// A record cut short at the end (a writer still running, or killed) ends
/// the file; a wrong CRC or an impossible length is an error naming the
/// byte offset.
pub fn read_records(bytes: &[u8]) -> Result<Vec<&[u8]>, String> {
    let mut records = Vec::new();
    let mut at = 0;
    while bytes.len() - at >= FRAMING {
        let len_bytes = &bytes[at..at + 8];
        let len_crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().expect("4 bytes"));
        if masked_crc(len_bytes) != len_crc {
            return Err(format!("byte {at}: the record length's CRC does not match"));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes"));
        if len > MAX_RECORD {
            return Err(format!("byte {at}: a record of {len} bytes (at most {MAX_RECORD} are read)"));
        }
        let end = at + FRAMING + len as usize;
        if end > bytes.len() {
            break;
        }
        let data = &bytes[at + 12..end - 4];
        let data_crc = u32::from_le_bytes(bytes[end - 4..end].try_into().expect("4 bytes"));
        if masked_crc(data) != data_crc {
            return Err(format!("byte {at}: the record's data CRC does not match"));
        }
        records.push(data);
        at = end;
    }
    Ok(records)
}

/// Every scalar of the event files (`events.out.tfevents.*`) in `dir`, by
/// tag, as (step, value) in step order; where files repeat a step (a run
/// resumed from a checkpoint), the later file's value is kept.
pub fn read_scalars(dir: &Path) -> Result<BTreeMap<String, Vec<(i64, f64)>>, String> {
    let listing = std::fs::read_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut files = Vec::new();
    for entry in listing {
        let path = entry.map_err(|e| format!("{}: {e}", dir.display()))?.path();
        if path.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("events.out.tfevents.")) {
            files.push(path);
        }
    }
    // The name holds the creation second, so name order is creation order
    // (ties: two writers of one second, which one learner never makes).
    files.sort();
    let mut by_tag: BTreeMap<String, BTreeMap<i64, f64>> = BTreeMap::new();
    for path in files {
        let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        for record in read_records(&bytes).map_err(|e| format!("{}: {e}", path.display()))? {
            let event = Event::decode(record).map_err(|e| format!("{}: not an Event ({e})", path.display()))?;
            let Some(What::Summary(summary)) = event.what else { continue };
            for v in summary.value {
                if let Some(value::Value::SimpleValue(x)) = v.value {
                    by_tag.entry(v.tag).or_default().insert(event.step, f64::from(x));
                }
            }
        }
    }
    Ok(by_tag.into_iter().map(|(tag, steps)| (tag, steps.into_iter().collect())).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensorboard::Summary;
    use crate::tensorboard::summary::Value;

    #[test]
    fn crc32c_is_castagnoli() {
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn record_framing_matches_tensorboard() {
        // Bytes from TensorBoard's own Python framing (struct.pack with its
        // masked_crc32c) of the same data.
        let mut record = Vec::new();
        write_record(&mut record, b"cusgail").unwrap();
        let expected: [u8; 23] =
            [7, 0, 0, 0, 0, 0, 0, 0, 187, 215, 159, 17, 99, 117, 115, 103, 97, 105, 108, 109, 229, 107, 187];
        assert_eq!(record, expected);
        assert_eq!(read_records(&record).unwrap(), [b"cusgail"]);
    }

    #[test]
    fn a_cut_last_record_ends_the_file_and_a_damaged_one_is_named() {
        let mut bytes = Vec::new();
        write_record(&mut bytes, b"one").unwrap();
        write_record(&mut bytes, b"two").unwrap();
        let whole = bytes.len();
        assert_eq!(read_records(&bytes[..whole - 2]).unwrap(), [b"one"]);
        bytes[whole - 5] ^= 1;
        let error = read_records(&bytes).unwrap_err();
        assert!(error.contains(&format!("byte {}", FRAMING + 3)), "{error}");
    }

    fn scalar_event(step: i64, tag: &str, x: f32) -> Vec<u8> {
        let value = vec![Value { tag: tag.into(), value: Some(value::Value::SimpleValue(x)) }];
        let event = Event { wall_time: 0.0, step, what: Some(What::Summary(Summary { value })) };
        let mut bytes = Vec::new();
        write_record(&mut bytes, &event.encode_to_vec()).unwrap();
        bytes
    }

    #[test]
    fn scalars_of_every_file_merge_by_step_the_later_file_winning() {
        let dir = tempfile::tempdir().unwrap();
        let first = [scalar_event(1, "a", 1.0), scalar_event(2, "a", 2.0)].concat();
        let second = [scalar_event(2, "a", 20.0), scalar_event(3, "a", 3.0), scalar_event(3, "b", 0.5)].concat();
        std::fs::write(dir.path().join("events.out.tfevents.100.h.1.cusgail"), first).unwrap();
        std::fs::write(dir.path().join("events.out.tfevents.200.h.2.cusgail"), second).unwrap();
        std::fs::write(dir.path().join("weights-latest.pb"), b"not events").unwrap();
        let scalars = read_scalars(dir.path()).unwrap();
        assert_eq!(scalars["a"], [(1, 1.0), (2, 20.0), (3, 3.0)]);
        assert_eq!(scalars["b"], [(3, 0.5)]);
    }
}
