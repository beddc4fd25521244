//! Shared-memory payloads: the bytes of one message on replay's iceoryx2
//! ingest service, layout version 3.
//!
//! iceoryx2 moves opaque `[u8]` slices between processes of one host without
//! copying them. This module says what those bytes mean, so that publishers
//! (actors) and the subscriber (replay) agree without depending on each other,
//! and it stays pure Rust: no iceoryx2 here. A message is either a *stream
//! header*, which opens a publisher's stream exactly as the `StreamHeader`
//! opens a gRPC `Insert`, or one `TrajectoryChunk`, which replay validates and
//! stores exactly as over gRPC. The publisher writes the message straight into
//! the slice it loaned from iceoryx2 ([`chunk_len`] to size the loan,
//! [`encode_chunk_into`] to fill it); the subscriber decodes the slice it
//! received ([`decode`]).
//!
//! # Fixed header: 32 bytes, little-endian
//!
//! | offset | bytes | field              | value                                               |
//! |-------:|------:|--------------------|-----------------------------------------------------|
//! |      0 |     4 | magic              | `b"CSHM"`                                           |
//! |      4 |     2 | layout version     | [`VERSION`]                                         |
//! |      6 |     2 | kind               | 1 stream header, 2 chunk ([`Kind`])                 |
//! |      8 |     4 | sender             | `StreamHeader.sender` of the publishing stream      |
//! |     12 |     4 | samples            | N (0 in a stream header)                            |
//! |     16 |     4 | observation length | O floats per sample (0 in a stream header)          |
//! |     20 |     4 | action width       | A floats per sample (0 in a stream header)          |
//! |     24 |     4 | flags              | bit i set: optional column i is present             |
//! |     28 |     4 | body length        | bytes after the header; the message ends there      |
//!
//! # Body
//!
//! A stream header's body is the protobuf (prost) encoding of `StreamHeader`.
//!
//! A chunk's body is its columns as packed little-endian arrays in this fixed
//! order. Each column starts at an offset from the start of the message that
//! is a multiple of 8 (zero bytes pad the gaps; the services are created with
//! 8-byte payload alignment, so a reader may view a column in place), and the
//! message ends with the last byte of its last column.
//!
//! | column               | type | values | present        |
//! |----------------------|------|--------|----------------|
//! | `observation`        | f32  | N × O  | always         |
//! | `action`             | f32  | N × A  | always         |
//! | `behaviour_log_prob` | f32  | N      | flags bit 0    |
//! | `reward`             | f32  | N      | flags bit 1    |
//! | `done`               | u8   | N      | flags bit 2    |
//! | `truncated`          | u8   | N      | flags bit 3    |
//! | `agent_id`           | u32  | N      | flags bit 4    |
//! | `episode_id`         | u64  | N      | flags bit 5    |
//! | `style`              | u32  | N      | flags bit 6    |
//! | `command`            | u32  | N      | flags bit 7    |
//! | `policy_version`     | u64  | N      | flags bit 8    |
//! | `actor_id`           | u32  | N      | flags bit 9    |
//! | `style_distance`     | f32  | N      | flags bit 10   |
//! | `latent`             | u32  | N      | flags bit 11   |
//! | `avoided`            | u8   | N      | flags bit 12   |
//!
//! Booleans are one byte, 0 or 1. An optional column is written exactly when
//! the chunk's field is non-empty, and an absent column decodes as an empty
//! field, so every chunk whose columns are empty or one value per sample
//! round-trips unchanged. Other chunks cannot be represented and are refused
//! by the encoder ([`ShmError::Ragged`]); replay would refuse them anyway.
//!
//! Readers refuse, with an error saying which: a message shorter than the
//! header, another magic, another layout version, an unknown kind, unknown
//! flag bits, a body length that differs from the bytes that follow or from
//! what the columns need, a boolean other than 0 or 1, and a stream header
//! that does not decode. Any change to this layout is a new [`VERSION`].
//!
//! The iceoryx2 services themselves (payload type `[u8]`, the settings below)
//! must be opened identically by both ends, so their settings live here too.

use crate::cusgail::v1::{StreamHeader, TrajectoryChunk};
use prost::Message as _;

/// First four bytes of every message.
pub const MAGIC: [u8; 4] = *b"CSHM";
/// The layout version this module writes and the only one it reads.
pub const VERSION: u16 = 3;
/// Bytes of the fixed header; the first column starts right after it.
pub const HEADER_LEN: usize = 32;
/// Every column starts at a multiple of this, counted from the message start.
pub const ALIGNMENT: usize = 8;

/// The optional columns in wire order with their bytes per value; flags bit
/// `i` says whether `OPTIONAL_COLUMNS[i]` is present.
pub const OPTIONAL_COLUMNS: [(&str, usize); 13] = [
    ("behaviour_log_prob", 4),
    ("reward", 4),
    ("done", 1),
    ("truncated", 1),
    ("agent_id", 4),
    ("episode_id", 8),
    ("style", 4),
    ("command", 4),
    ("policy_version", 8),
    ("actor_id", 4),
    ("style_distance", 4),
    ("latent", 4),
    ("avoided", 1),
];
const KNOWN_FLAGS: u32 = (1 << OPTIONAL_COLUMNS.len()) - 1;

/// Name of replay's ingest services (publish–subscribe and event) unless
/// configured otherwise.
pub const DEFAULT_SERVICE: &str = "cusgail/replay/ingest";
/// Publishers (actors) one ingest service admits at once.
pub const MAX_PUBLISHERS: usize = 128;
/// Subscribers (replay processes) one ingest service admits at once.
pub const MAX_SUBSCRIBERS: usize = 4;
/// Nodes one ingest service admits: one per publisher and subscriber.
pub const MAX_NODES: usize = MAX_PUBLISHERS + MAX_SUBSCRIBERS;
/// Messages queued per publisher before it waits for replay. Replay waits on
/// its rate limiter instead of dropping, so the queue never overflows: a
/// full queue makes the publisher wait (back-pressure, as over gRPC).
pub const SUBSCRIBER_BUFFER: usize = 16;

/// What a message carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    StreamHeader = 1,
    Chunk = 2,
}

/// A decoded message.
// The chunk is a few more `Vec` headers than the stream header; boxing it
// would only add an allocation per message.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq)]
pub enum Message {
    StreamHeader(StreamHeader),
    Chunk(TrajectoryChunk),
}

/// Why bytes could not be encoded or decoded.
#[derive(Clone, Debug, PartialEq)]
pub enum ShmError {
    /// Fewer bytes than the fixed header.
    Truncated {
        len: usize,
    },
    BadMagic {
        found: [u8; 4],
    },
    UnsupportedVersion {
        found: u16,
    },
    UnknownKind {
        found: u16,
    },
    /// Flag bits beyond the optional columns this version knows.
    UnknownFlags {
        flags: u32,
    },
    /// The header's body length differs from the bytes that follow it.
    LengthMismatch {
        declared: u32,
        actual: usize,
    },
    /// The columns the header describes need a different number of bytes
    /// than the body has (`needed` is None where the sizes overflow).
    ColumnsMismatch {
        samples: u32,
        observation_len: u32,
        action_width: u32,
        needed: Option<usize>,
        body: u32,
    },
    BadBool {
        column: &'static str,
        sample: usize,
        value: u8,
    },
    StreamHeader(prost::DecodeError),
    /// `decode_chunk` got a stream header.
    NotAChunk,
    /// A column that is neither one value per sample (per sample × width for
    /// observation and action) nor, if optional, empty.
    Ragged {
        column: &'static str,
        len: usize,
        samples: u32,
    },
    /// The message would exceed the 4 GiB a body length can describe.
    TooLarge {
        bytes: usize,
    },
    /// The buffer to encode into is not exactly the message's length.
    BufferSize {
        needed: usize,
        got: usize,
    },
    /// A column of expert samples only (`synthesized`): actors never send
    /// one, so the layout has no place for it.
    ExpertOnly {
        column: &'static str,
    },
}

impl std::fmt::Display for ShmError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Truncated { len } => write!(f, "message of {len} bytes is shorter than the {HEADER_LEN}-byte header"),
            Self::BadMagic { found } => {
                write!(f, "not a Cusgail shared-memory message: magic {found:02x?}, expected {MAGIC:02x?} (\"CSHM\")")
            }
            Self::UnsupportedVersion { found } => {
                write!(f, "shared-memory layout version {found} is not supported; this build reads version {VERSION}")
            }
            Self::UnknownKind { found } => write!(f, "unknown message kind {found} (1: stream header, 2: chunk)"),
            Self::UnknownFlags { flags } => {
                write!(
                    f,
                    "flags {flags:#x} name columns that layout version {VERSION} does not have (known: {KNOWN_FLAGS:#x})"
                )
            }
            Self::LengthMismatch { declared, actual } => {
                write!(f, "the header declares a body of {declared} bytes but {actual} bytes follow it")
            }
            Self::ColumnsMismatch { samples, observation_len, action_width, needed, body } => {
                let needed = needed.map_or_else(|| "more than addressable".to_string(), |n| n.to_string());
                write!(
                    f,
                    "{samples} samples of observation length {observation_len} and action width {action_width} \
                     with these columns need {needed} body bytes, the body has {body}"
                )
            }
            Self::BadBool { column, sample, value } => {
                write!(f, "column `{column}` holds {value} at sample {sample}; booleans are 0 or 1")
            }
            Self::StreamHeader(e) => write!(f, "the stream header does not decode: {e}"),
            Self::NotAChunk => write!(f, "expected a chunk, got a stream header"),
            Self::ExpertOnly { column } => {
                write!(f, "column `{column}` belongs to expert samples, which shared memory does not carry")
            }
            Self::Ragged { column, len, samples } => write!(
                f,
                "column `{column}` has {len} values, which is not one per sample (or per sample × width) \
                 of {samples} samples; such a chunk cannot be sent"
            ),
            Self::TooLarge { bytes } => {
                write!(f, "a message of {bytes} bytes exceeds the 4 GiB a body length describes")
            }
            Self::BufferSize { needed, got } => {
                write!(f, "the message needs a buffer of exactly {needed} bytes, got {got}")
            }
        }
    }
}

impl std::error::Error for ShmError {}

/// The header fields that describe a chunk's columns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Shape {
    samples: u32,
    observation_len: u32,
    action_width: u32,
    flags: u32,
}

fn align(offset: usize) -> Option<usize> {
    offset.checked_next_multiple_of(ALIGNMENT)
}

impl Shape {
    /// Bytes from the start of the message to the end of its last column;
    /// None if that overflows. Encoder and decoder both size messages here.
    fn message_len(&self) -> Option<usize> {
        let n = self.samples as usize;
        let mut end = HEADER_LEN;
        let mut column = |values: usize, size: usize| -> Option<()> {
            end = align(end)?.checked_add(values.checked_mul(size)?)?;
            Some(())
        };
        column(n.checked_mul(self.observation_len as usize)?, 4)?;
        column(n.checked_mul(self.action_width as usize)?, 4)?;
        for (i, (_, size)) in OPTIONAL_COLUMNS.iter().enumerate() {
            if self.flags & (1 << i) != 0 {
                column(n, *size)?;
            }
        }
        Some(end)
    }

    /// The shape of a chunk, refusing columns the layout cannot carry.
    fn of(chunk: &TrajectoryChunk) -> Result<Self, ShmError> {
        let samples = chunk.samples;
        let n = samples as usize;
        let width = |column: &'static str, len: usize| -> Result<u32, ShmError> {
            let ragged = ShmError::Ragged { column, len, samples };
            match (len, n) {
                (0, _) => Ok(0),
                (_, 0) => Err(ragged),
                _ if !len.is_multiple_of(n) => Err(ragged),
                _ => u32::try_from(len / n).map_err(|_| ragged),
            }
        };
        let mut flags = 0;
        for (i, (&(column, _), len)) in OPTIONAL_COLUMNS.iter().zip(optional_lens(chunk)).enumerate() {
            match len {
                0 => {}
                _ if len == n => flags |= 1 << i,
                _ => return Err(ShmError::Ragged { column, len, samples }),
            }
        }
        Ok(Self {
            samples,
            observation_len: width("observation", chunk.observation.len())?,
            action_width: width("action", chunk.action.len())?,
            flags,
        })
    }
}

/// Lengths of the optional columns, in [`OPTIONAL_COLUMNS`] order.
fn optional_lens(c: &TrajectoryChunk) -> [usize; OPTIONAL_COLUMNS.len()] {
    [
        c.behaviour_log_prob.len(),
        c.reward.len(),
        c.done.len(),
        c.truncated.len(),
        c.agent_id.len(),
        c.episode_id.len(),
        c.style.len(),
        c.command.len(),
        c.policy_version.len(),
        c.actor_id.len(),
        c.style_distance.len(),
        c.latent.len(),
        c.avoided.len(),
    ]
}

/// A value of a column: its little-endian bytes.
trait Scalar: Copy {
    const SIZE: usize;
    fn put(self, out: &mut [u8]);
    /// None where the bytes are not a value of the type.
    fn get(bytes: &[u8]) -> Option<Self>;
    /// A whole column of `bytes` (a multiple of SIZE long), or the index of
    /// its first value that is not one.
    fn column(bytes: &[u8]) -> Result<Vec<Self>, usize> {
        bytes.chunks_exact(Self::SIZE).enumerate().map(|(i, b)| Self::get(b).ok_or(i)).collect()
    }
}

macro_rules! le_scalar {
    ($($t:ty),*) => {$(
        impl Scalar for $t {
            const SIZE: usize = std::mem::size_of::<$t>();
            fn put(self, out: &mut [u8]) {
                out.copy_from_slice(&self.to_le_bytes());
            }
            fn get(bytes: &[u8]) -> Option<Self> {
                bytes.try_into().ok().map(<$t>::from_le_bytes)
            }
            // Every bit pattern is a value: one pass with nothing to check,
            // which the compiler turns into a copy of the whole column.
            fn column(bytes: &[u8]) -> Result<Vec<Self>, usize> {
                Ok(bytes
                    .chunks_exact(Self::SIZE)
                    .map(|b| <$t>::from_le_bytes(b.try_into().expect("chunks_exact gives SIZE bytes")))
                    .collect())
            }
        }
    )*};
}
le_scalar!(f32, u32, u64);

impl Scalar for bool {
    const SIZE: usize = 1;
    fn put(self, out: &mut [u8]) {
        out[0] = self as u8;
    }
    fn get(bytes: &[u8]) -> Option<Self> {
        match bytes {
            [0] => Some(false),
            [1] => Some(true),
            _ => None,
        }
    }
}

fn write_header(out: &mut [u8], kind: Kind, sender: u32, shape: Shape, body_len: u32) {
    out[0..4].copy_from_slice(&MAGIC);
    out[4..6].copy_from_slice(&VERSION.to_le_bytes());
    out[6..8].copy_from_slice(&(kind as u16).to_le_bytes());
    let words = [sender, shape.samples, shape.observation_len, shape.action_width, shape.flags, body_len];
    for (k, word) in words.iter().enumerate() {
        out[8 + 4 * k..12 + 4 * k].copy_from_slice(&word.to_le_bytes());
    }
}

fn body_len(message_len: usize) -> Result<u32, ShmError> {
    u32::try_from(message_len - HEADER_LEN).map_err(|_| ShmError::TooLarge { bytes: message_len })
}

fn check_buffer(needed: usize, out: &[u8]) -> Result<(), ShmError> {
    if out.len() == needed { Ok(()) } else { Err(ShmError::BufferSize { needed, got: out.len() }) }
}

/// The shape of `chunk` and the length of its message.
fn sized(chunk: &TrajectoryChunk) -> Result<(Shape, usize), ShmError> {
    if !chunk.synthesized.is_empty() {
        return Err(ShmError::ExpertOnly { column: "synthesized" });
    }
    let shape = Shape::of(chunk)?;
    let len = shape.message_len().ok_or(ShmError::TooLarge { bytes: usize::MAX })?;
    body_len(len)?;
    Ok((shape, len))
}

/// Bytes of the message that carries `chunk`: the length to loan.
pub fn chunk_len(chunk: &TrajectoryChunk) -> Result<usize, ShmError> {
    sized(chunk).map(|(_, len)| len)
}

/// Writes the message carrying `chunk` from stream `sender` into `out`,
/// which must be exactly [`chunk_len`] bytes (e.g. a loaned slice). Every
/// byte is written, padding included.
pub fn encode_chunk_into(chunk: &TrajectoryChunk, sender: u32, out: &mut [u8]) -> Result<(), ShmError> {
    let (shape, len) = sized(chunk)?;
    check_buffer(len, out)?;
    write_header(out, Kind::Chunk, sender, shape, body_len(len)?);
    let mut w = Writer { out, at: HEADER_LEN };
    w.column(&chunk.observation);
    w.column(&chunk.action);
    // Empty optional columns write nothing, matching their clear flag bits.
    w.column(&chunk.behaviour_log_prob);
    w.column(&chunk.reward);
    w.column(&chunk.done);
    w.column(&chunk.truncated);
    w.column(&chunk.agent_id);
    w.column(&chunk.episode_id);
    w.column(&chunk.style);
    w.column(&chunk.command);
    w.column(&chunk.policy_version);
    w.column(&chunk.actor_id);
    w.column(&chunk.style_distance);
    w.column(&chunk.latent);
    w.column(&chunk.avoided);
    debug_assert_eq!(w.at, len, "Shape::message_len and the writer disagree");
    Ok(())
}

/// Bytes of the message that opens a stream with `header`.
pub fn stream_header_len(header: &StreamHeader) -> usize {
    HEADER_LEN + header.encoded_len()
}

/// Writes the message opening a stream with `header` into `out`, which must
/// be exactly [`stream_header_len`] bytes.
pub fn encode_stream_header_into(header: &StreamHeader, out: &mut [u8]) -> Result<(), ShmError> {
    let len = stream_header_len(header);
    check_buffer(len, out)?;
    let shape = Shape { samples: 0, observation_len: 0, action_width: 0, flags: 0 };
    write_header(out, Kind::StreamHeader, header.sender, shape, body_len(len)?);
    let mut body = &mut out[HEADER_LEN..];
    header.encode(&mut body).expect("the buffer was sized by encoded_len");
    Ok(())
}

struct Writer<'a> {
    out: &'a mut [u8],
    at: usize,
}

impl Writer<'_> {
    fn column<T: Scalar>(&mut self, values: &[T]) {
        if values.is_empty() {
            return;
        }
        let start = self.at.next_multiple_of(ALIGNMENT);
        self.out[self.at..start].fill(0);
        let end = start + values.len() * T::SIZE;
        for (value, out) in values.iter().zip(self.out[start..end].chunks_exact_mut(T::SIZE)) {
            value.put(out);
        }
        self.at = end;
    }
}

/// Decodes one message, refusing anything but a well-formed version-1
/// message of exactly the right length. Never panics, whatever the bytes.
pub fn decode(bytes: &[u8]) -> Result<Message, ShmError> {
    let header: &[u8; HEADER_LEN] =
        bytes.get(..HEADER_LEN).and_then(|h| h.try_into().ok()).ok_or(ShmError::Truncated { len: bytes.len() })?;
    let u16_at = |at: usize| u16::from_le_bytes([header[at], header[at + 1]]);
    let u32_at = |at: usize| u32::from_le_bytes([header[at], header[at + 1], header[at + 2], header[at + 3]]);
    let magic = [header[0], header[1], header[2], header[3]];
    if magic != MAGIC {
        return Err(ShmError::BadMagic { found: magic });
    }
    if u16_at(4) != VERSION {
        return Err(ShmError::UnsupportedVersion { found: u16_at(4) });
    }
    let body = &bytes[HEADER_LEN..];
    let declared = u32_at(28);
    if declared as usize != body.len() {
        return Err(ShmError::LengthMismatch { declared, actual: body.len() });
    }
    match u16_at(6) {
        1 => StreamHeader::decode(body).map(Message::StreamHeader).map_err(ShmError::StreamHeader),
        2 => {
            let shape =
                Shape { samples: u32_at(12), observation_len: u32_at(16), action_width: u32_at(20), flags: u32_at(24) };
            decode_columns(bytes, shape, declared).map(Message::Chunk)
        }
        found => Err(ShmError::UnknownKind { found }),
    }
}

/// Decodes a message that must be a chunk.
pub fn decode_chunk(bytes: &[u8]) -> Result<TrajectoryChunk, ShmError> {
    match decode(bytes)? {
        Message::Chunk(chunk) => Ok(chunk),
        Message::StreamHeader(_) => Err(ShmError::NotAChunk),
    }
}

/// Decodes a chunk's columns; `body` is the (checked) body length.
fn decode_columns(message: &[u8], shape: Shape, body: u32) -> Result<TrajectoryChunk, ShmError> {
    if shape.flags & !KNOWN_FLAGS != 0 {
        return Err(ShmError::UnknownFlags { flags: shape.flags });
    }
    let needed = shape.message_len();
    if needed != Some(message.len()) {
        let Shape { samples, observation_len, action_width, .. } = shape;
        return Err(ShmError::ColumnsMismatch {
            samples,
            observation_len,
            action_width,
            needed: needed.map(|n| n - HEADER_LEN),
            body,
        });
    }
    // From here on every column lies within `message`: its total length was
    // checked above with the same arithmetic the reader uses.
    let n = shape.samples as usize;
    let mut r = Reader { message, at: HEADER_LEN, flags: shape.flags, next_optional: 0, samples: n };
    // Fields are evaluated in the order written, which is the wire order.
    Ok(TrajectoryChunk {
        samples: shape.samples,
        observation: r.column("observation", n * shape.observation_len as usize)?,
        action: r.column("action", n * shape.action_width as usize)?,
        behaviour_log_prob: r.optional()?,
        reward: r.optional()?,
        done: r.optional()?,
        truncated: r.optional()?,
        agent_id: r.optional()?,
        episode_id: r.optional()?,
        style: r.optional()?,
        command: r.optional()?,
        policy_version: r.optional()?,
        actor_id: r.optional()?,
        style_distance: r.optional()?,
        latent: r.optional()?,
        avoided: r.optional()?,
        synthesized: Vec::new(),
    })
}

struct Reader<'a> {
    message: &'a [u8],
    at: usize,
    flags: u32,
    /// Index into [`OPTIONAL_COLUMNS`] of the next optional column.
    next_optional: usize,
    samples: usize,
}

impl Reader<'_> {
    fn column<T: Scalar>(&mut self, name: &'static str, count: usize) -> Result<Vec<T>, ShmError> {
        if count == 0 {
            return Ok(Vec::new());
        }
        let start = self.at.next_multiple_of(ALIGNMENT);
        let end = start + count * T::SIZE;
        self.at = end;
        let bytes = &self.message[start..end];
        T::column(bytes).map_err(|sample| ShmError::BadBool { column: name, sample, value: bytes[sample * T::SIZE] })
    }

    fn optional<T: Scalar>(&mut self) -> Result<Vec<T>, ShmError> {
        let i = self.next_optional;
        self.next_optional += 1;
        let (name, size) = OPTIONAL_COLUMNS[i];
        debug_assert_eq!(size, T::SIZE, "OPTIONAL_COLUMNS disagrees with the decoder about `{name}`");
        let present = self.flags & (1 << i) != 0;
        self.column(name, if present { self.samples } else { 0 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cusgail::v1::{ObservationFeature, ObservationSchema};

    fn full_chunk() -> TrajectoryChunk {
        let n = 3;
        TrajectoryChunk {
            samples: n,
            observation: (0..n * 5).map(|v| v as f32 * 0.5 - 1.0).collect(),
            action: (0..n * 2).map(|v| -(v as f32)).collect(),
            behaviour_log_prob: vec![-0.1, -0.2, -0.3],
            reward: vec![1.0, f32::MIN_POSITIVE, -0.0],
            done: vec![false, true, false],
            truncated: vec![true, false, false],
            agent_id: vec![1, 2, u32::MAX],
            episode_id: vec![u64::MAX, 0, 7],
            style: vec![1, 2, 3],
            command: vec![0, 4, 2],
            policy_version: vec![9, 9, 10],
            actor_id: vec![5, 5, 5],
            style_distance: vec![0.5, 0.0, 2.25],
            latent: vec![0, 3, 1],
            avoided: vec![false, false, true],
            synthesized: Vec::new(),
        }
    }

    fn encode(chunk: &TrajectoryChunk, sender: u32) -> Vec<u8> {
        let mut out = vec![0xAA; chunk_len(chunk).unwrap()];
        encode_chunk_into(chunk, sender, &mut out).unwrap();
        out
    }

    #[test]
    fn chunks_round_trip_with_and_without_optional_columns() {
        let full = full_chunk();
        assert_eq!(decode(&encode(&full, 7)).unwrap(), Message::Chunk(full.clone()));
        let bare = TrajectoryChunk {
            samples: 3,
            observation: full.observation.clone(),
            action: full.action.clone(),
            ..Default::default()
        };
        assert_eq!(decode_chunk(&encode(&bare, 7)).unwrap(), bare);
        let some =
            TrajectoryChunk { done: full.done.clone(), policy_version: full.policy_version.clone(), ..bare.clone() };
        assert_eq!(decode_chunk(&encode(&some, 7)).unwrap(), some);
        let empty = TrajectoryChunk::default();
        assert_eq!(decode_chunk(&encode(&empty, 0)).unwrap(), empty);
    }

    #[test]
    fn expert_only_columns_are_refused_rather_than_dropped() {
        let expert = TrajectoryChunk { synthesized: vec![true; 3], ..full_chunk() };
        assert!(matches!(chunk_len(&expert), Err(ShmError::ExpertOnly { column: "synthesized" })));
    }

    #[test]
    fn stream_headers_round_trip() {
        let features = vec![ObservationFeature { name: "speed".into(), unit: "m/s".into(), group: "ego".into() }];
        let header = StreamHeader {
            schema: Some(ObservationSchema { features, history_frames: 4, hash: 0xDEAD_BEEF_0123_4567 }),
            action_width: 2,
            sender: 11,
            table: "rollout".into(),
        };
        let mut out = vec![0; stream_header_len(&header)];
        encode_stream_header_into(&header, &mut out).unwrap();
        assert_eq!(decode(&out).unwrap(), Message::StreamHeader(header));
        assert_eq!(decode_chunk(&out), Err(ShmError::NotAChunk));
    }

    /// Pins the wire contract byte by byte: 1 sample, observation length 1,
    /// action width 2, `done` present (flags bit 2).
    #[test]
    fn the_layout_is_what_the_module_documents() {
        let chunk = TrajectoryChunk {
            samples: 1,
            observation: vec![1.0],
            action: vec![2.0, -2.0],
            done: vec![true],
            ..Default::default()
        };
        let mut expected = Vec::new();
        expected.extend_from_slice(b"CSHM");
        expected.extend_from_slice(&3u16.to_le_bytes()); // version
        expected.extend_from_slice(&2u16.to_le_bytes()); // kind: chunk
        for word in [9u32, 1, 1, 2, 0b100, 17] {
            // sender, samples, observation length, action width, flags, body length
            expected.extend_from_slice(&word.to_le_bytes());
        }
        expected.extend_from_slice(&1.0f32.to_le_bytes()); // observation at 32
        expected.extend_from_slice(&[0; 4]); // pad to 40
        expected.extend_from_slice(&2.0f32.to_le_bytes()); // action at 40
        expected.extend_from_slice(&(-2.0f32).to_le_bytes());
        expected.push(1); // done at 48
        assert_eq!(encode(&chunk, 9), expected);
    }

    #[test]
    fn the_encoder_refuses_what_the_layout_cannot_carry() {
        let mut chunk = full_chunk();
        chunk.episode_id.pop();
        assert_eq!(chunk_len(&chunk), Err(ShmError::Ragged { column: "episode_id", len: 2, samples: 3 }));
        let mut chunk = full_chunk();
        chunk.observation.pop();
        assert!(matches!(chunk_len(&chunk), Err(ShmError::Ragged { column: "observation", .. })));
        let chunk = TrajectoryChunk { samples: 0, action: vec![1.0], ..Default::default() };
        assert!(matches!(chunk_len(&chunk), Err(ShmError::Ragged { column: "action", .. })));
        let chunk = full_chunk();
        let mut short = vec![0; chunk_len(&chunk).unwrap() - 1];
        assert!(matches!(encode_chunk_into(&chunk, 0, &mut short), Err(ShmError::BufferSize { .. })));
    }

    #[test]
    fn bad_headers_are_refused_with_the_reason() {
        let good = encode(&full_chunk(), 1);
        let with = |at: usize, bytes: &[u8]| {
            let mut m = good.clone();
            m[at..at + bytes.len()].copy_from_slice(bytes);
            decode(&m).unwrap_err()
        };
        assert!(matches!(with(0, b"XSHM"), ShmError::BadMagic { .. }));
        assert_eq!(with(4, &1u16.to_le_bytes()), ShmError::UnsupportedVersion { found: 1 });
        assert_eq!(with(6, &3u16.to_le_bytes()), ShmError::UnknownKind { found: 3 });
        assert_eq!(with(24, &(1u32 << 13 | 1).to_le_bytes()), ShmError::UnknownFlags { flags: 1 << 13 | 1 });
        assert!(matches!(with(12, &4u32.to_le_bytes()), ShmError::ColumnsMismatch { samples: 4, .. }));
        assert!(matches!(with(12, &u32::MAX.to_le_bytes()), ShmError::ColumnsMismatch { .. }));
        assert!(matches!(with(28, &1u32.to_le_bytes()), ShmError::LengthMismatch { declared: 1, .. }));
        // `done` starts at 152: header 32, observation 60 → 92, action at 96
        // (24) → 120, behaviour_log_prob 120 → 132, reward at 136 → 148.
        let message = with(152 + 1, &[2]);
        assert!(message.to_string().contains("`done` holds 2 at sample 1"), "{message}");
        let message = with(0, b"XSHM").to_string();
        assert!(message.contains("not a Cusgail shared-memory message"), "{message}");
    }

    /// A tiny xorshift, so the fuzz below is deterministic without a dependency.
    fn xorshift(state: &mut u64) -> u64 {
        *state ^= *state << 13;
        *state ^= *state >> 7;
        *state ^= *state << 17;
        *state
    }

    #[test]
    fn truncated_corrupted_and_random_bytes_never_panic() {
        let good = encode(&full_chunk(), 3);
        for len in 0..good.len() {
            assert!(decode(&good[..len]).is_err(), "a prefix of {len} bytes decoded");
        }
        let mut longer = good.clone();
        longer.push(0);
        assert!(decode(&longer).is_err());
        let mut state = 0x9E37_79B9_7F4A_7C15;
        for _ in 0..20_000 {
            // Flip a few bytes of a valid message: most must still be caught,
            // none may panic.
            let mut m = good.clone();
            for _ in 0..1 + xorshift(&mut state) % 3 {
                let at = (xorshift(&mut state) % m.len() as u64) as usize;
                m[at] = xorshift(&mut state) as u8;
            }
            let _ = decode(&m);
            // Random bytes behind a valid magic and version, so that the
            // deeper checks are reached too.
            let len = (xorshift(&mut state) % 160) as usize;
            let mut r: Vec<u8> = (0..len).map(|_| xorshift(&mut state) as u8).collect();
            if r.len() >= 6 && xorshift(&mut state).is_multiple_of(2) {
                r[..4].copy_from_slice(&MAGIC);
                r[4..6].copy_from_slice(&VERSION.to_le_bytes());
            }
            let _ = decode(&r);
        }
    }
}
