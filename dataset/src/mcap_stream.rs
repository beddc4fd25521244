//! The messages of an MCAP file, read as they come, with every size the
//! file states checked before anything is allocated for it.
//!
//! mcap's own `MessageReader` bounds each record by a length limit, but its
//! record parser (binrw) reserves a string's stated u32 length before it
//! reads the string, so one mangled length in a schema or channel record
//! reserved up to 4 GiB. This reader drives mcap's `LinearReader` itself
//! (chunks, decompression, CRCs and the end magic stay mcap's), checks that
//! every string of a schema or channel record fits inside that record, and
//! parses only the records a message needs: schemas, channels and messages.
//! Attachments, metadata and the summary's indexes are skipped unread.

use mcap::McapError;
use mcap::read::ChannelAccumulator;
use mcap::records::{Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use std::borrow::Cow;
use std::io::Read;

/// The longest record (a message, or one inside a chunk) read from an MCAP
/// file: a mangled length beyond it is refused before anything is allocated
/// for it. Cusgail's data sets and checkpoints hold records of a few MB.
pub const RECORD_LENGTH_LIMIT: usize = 64 << 20;

/// The messages of the MCAP file at `path`, each record at most
/// [`RECORD_LENGTH_LIMIT`] long. The error is opening's.
pub fn mcap_messages(path: &std::path::Path) -> std::io::Result<McapMessages<std::io::BufReader<std::fs::File>>> {
    let file = std::io::BufReader::with_capacity(1 << 20, std::fs::File::open(path)?);
    Ok(McapMessages::new(file))
}

/// Why an MCAP stream could not be read on.
#[derive(Debug, thiserror::Error)]
pub enum McapReadError {
    #[error(transparent)]
    Mcap(#[from] McapError),
    #[error("a {record} record's {field} claims {claimed} bytes, but only {left} are left in the record")]
    Overlong { record: &'static str, field: &'static str, claimed: u64, left: usize },
}

/// An iterator over an MCAP stream's messages; it ends at the first error.
pub struct McapMessages<R> {
    source: R,
    reader: LinearReader,
    channels: ChannelAccumulator<'static>,
    done: bool,
}

impl<R: Read> McapMessages<R> {
    pub fn new(source: R) -> Self {
        let options = LinearReaderOptions::default().with_record_length_limit(RECORD_LENGTH_LIMIT);
        Self {
            source,
            reader: LinearReader::new_with_options(options),
            channels: ChannelAccumulator::default(),
            done: false,
        }
    }

    fn next_message(&mut self) -> Option<Result<mcap::Message<'static>, McapReadError>> {
        loop {
            let (opcode, data) = match self.reader.next_event()? {
                Err(e) => return Some(Err(e.into())),
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    // `Read` says retry on `Interrupted`; a read of 0 tells
                    // the reader the stream has ended.
                    let read = loop {
                        match self.source.read(self.reader.insert(need)) {
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                            result => break result,
                        }
                    };
                    match read {
                        Ok(n) => self.reader.notify_read(n),
                        Err(e) => return Some(Err(McapError::from(e).into())),
                    }
                    continue;
                }
                Ok(LinearReadEvent::Record { opcode, data }) => (opcode, data),
            };
            if !matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
                continue;
            }
            if let Err(e) = strings_fit(opcode, data) {
                return Some(Err(e));
            }
            let added = match mcap::parse_record(opcode, data) {
                Err(e) => Err(e),
                Ok(Record::Schema { header, data }) => self.channels.add_schema_from_slice(header, &data),
                Ok(Record::Channel(channel)) => self.channels.add_channel(channel),
                Ok(Record::Message { header, data }) => {
                    return Some(match self.channels.get(header.channel_id) {
                        Some(channel) => Ok(mcap::Message {
                            channel,
                            sequence: header.sequence,
                            log_time: header.log_time,
                            publish_time: header.publish_time,
                            data: Cow::Owned(data.into_owned()),
                        }),
                        None => Err(McapError::UnknownChannel(header.sequence, header.channel_id).into()),
                    });
                }
                Ok(_) => Ok(()),
            };
            if let Err(e) = added {
                return Some(Err(e.into()));
            }
        }
    }
}

impl<R: Read> Iterator for McapMessages<R> {
    type Item = Result<mcap::Message<'static>, McapReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let next = self.next_message();
        self.done = !matches!(next, Some(Ok(_)));
        next
    }
}

/// Checks that each length-prefixed string of a schema or channel record
/// (and its channel's metadata map) lies inside the record, in the order
/// the MCAP specification lays them out.
fn strings_fit(opcode: u8, record: &[u8]) -> Result<(), McapReadError> {
    let (what, ids) = match opcode {
        op::SCHEMA => ("schema", 2),
        op::CHANNEL => ("channel", 4),
        _ => return Ok(()),
    };
    let mut fields = Fields { rest: record, what };
    fields.take("ids", ids)?;
    fields.string("name or topic")?;
    fields.string("encoding")?;
    if opcode == op::CHANNEL {
        // The metadata map: a byte length, then keys and values as strings.
        let mut map = Fields { rest: fields.string("metadata")?, what };
        while !map.rest.is_empty() {
            map.string("metadata key or value")?;
        }
    }
    Ok(())
}

/// The fields of a record not yet checked.
struct Fields<'a> {
    rest: &'a [u8],
    what: &'static str,
}

impl<'a> Fields<'a> {
    fn take(&mut self, field: &'static str, len: u64) -> Result<&'a [u8], McapReadError> {
        let Some(n) = usize::try_from(len).ok().filter(|&n| n <= self.rest.len()) else {
            return Err(McapReadError::Overlong { record: self.what, field, claimed: len, left: self.rest.len() });
        };
        let (taken, rest) = self.rest.split_at(n);
        self.rest = rest;
        Ok(taken)
    }

    /// A u32 length, then that many bytes.
    fn string(&mut self, field: &'static str) -> Result<&'a [u8], McapReadError> {
        let len = self.take(field, 4)?;
        let len = u32::from_le_bytes(len.try_into().expect("4 bytes"));
        self.take(field, len.into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn string(s: &str) -> Vec<u8> {
        [&(s.len() as u32).to_le_bytes()[..], s.as_bytes()].concat()
    }

    fn channel_record(topic: &[u8], metadata: &[u8]) -> Vec<u8> {
        [&[1, 0, 1, 0][..], topic, &string("protobuf"), &(metadata.len() as u32).to_le_bytes(), metadata].concat()
    }

    #[test]
    fn strings_inside_their_record_pass_and_a_claimed_length_beyond_it_is_refused() {
        let schema = [&[1, 0][..], &string("cusgail.v1.Frame"), &string("protobuf"), &[0, 0, 0, 0]].concat();
        assert!(strings_fit(op::SCHEMA, &schema).is_ok());
        let metadata = [string("key"), string("value")].concat();
        assert!(strings_fit(op::CHANNEL, &channel_record(&string("/topic"), &metadata)).is_ok());

        let mut huge_name = schema.clone();
        huge_name[2..6].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = strings_fit(op::SCHEMA, &huge_name).unwrap_err().to_string();
        assert!(e.contains("schema record's name or topic claims 4294967295 bytes"), "{e}");
        let huge_topic = channel_record(&[&u32::MAX.to_le_bytes()[..], b"/t"].concat(), &metadata);
        assert!(strings_fit(op::CHANNEL, &huge_topic).is_err());
        let mut huge_value = metadata.clone();
        huge_value[7..11].copy_from_slice(&1_000_000u32.to_le_bytes());
        assert!(strings_fit(op::CHANNEL, &channel_record(&string("/t"), &huge_value)).is_err());
        let mut huge_map = channel_record(&string("/t"), &metadata);
        let at = huge_map.len() - metadata.len() - 4;
        huge_map[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(strings_fit(op::CHANNEL, &huge_map).is_err());
        assert!(strings_fit(op::SCHEMA, &[1]).is_err(), "cut inside the ids");
    }
}
