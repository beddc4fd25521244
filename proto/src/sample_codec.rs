//! `Replay/Sample`'s batches on the wire, every column of the chunk written
//! and read a block at a time. A batch is thousands of samples of ~86
//! values each; prost encodes and decodes a packed field a value at a time
//! through the buffer's trait, which made the gRPC way out of replay the
//! transport's limit (BENCHMARKS.md). The bytes are prost's own, byte for
//! byte (fields in number order, every repeated field packed), and
//! [`decode_batch`] reads any encoding of a `SampleBatch`, falling back to
//! prost's decoder for everything but that layout (one packed occurrence
//! of each column, its varints well formed), so every input gets prost's
//! answer.
//!
//! The tonic codecs: [`SampleServerCodec`] for replay's `Sample` server
//! and [`SampleClientCodec`] for the learner's and the bench's client.

use prost::Message;
use prost::bytes::{Buf, BufMut};
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};

use crate::cusgail::v1::{SampleBatch, SampleRequest, TrajectoryChunk};

/// Wire types of protobuf's fields.
const VARINT: u8 = 0;
const FIXED64: u8 = 1;
const LENGTH_DELIMITED: u8 = 2;
const FIXED32: u8 = 5;

/// `SampleBatch.samples`, and `TrajectoryChunk.samples`.
const SAMPLES_FIELD: u64 = 1;

/// One repeated field of a chunk: its values, packed on the wire.
#[derive(Clone, Copy)]
enum Column<'a> {
    Floats(&'a [f32]),
    Bools(&'a [bool]),
    U32s(&'a [u32]),
    U64s(&'a [u64]),
}

/// The same, to fill.
enum ColumnMut<'a> {
    Floats(&'a mut Vec<f32>),
    Bools(&'a mut Vec<bool>),
    U32s(&'a mut Vec<u32>),
    U64s(&'a mut Vec<u64>),
}

/// The chunk's columns by field number (samples.proto), from one list:
/// [`columns`] in field order, [`is_column`] and [`column_mut`] by number. The list must
/// name every field of the message but `samples`, or nothing compiles.
macro_rules! chunk_columns {
    ($($field:literal => $name:ident: $kind:ident),* $(,)?) => {
        const FIELDS: [u64; COLUMNS] = [$($field),*];
        const COLUMNS: usize = [$($field),*].len();

        fn columns(chunk: &TrajectoryChunk) -> [(u64, Column<'_>); COLUMNS] {
            let TrajectoryChunk { samples: _, $($name: _),* } = chunk;
            [$(($field, Column::$kind(&chunk.$name))),*]
        }

        fn is_column(field: u64) -> bool {
            FIELDS.contains(&field)
        }

        fn column_mut(chunk: &mut TrajectoryChunk, field: u64) -> Option<ColumnMut<'_>> {
            match field {
                $($field => Some(ColumnMut::$kind(&mut chunk.$name)),)*
                _ => None,
            }
        }
    };
}

chunk_columns! {
    2 => observation: Floats,
    3 => action: Floats,
    4 => behaviour_log_prob: Floats,
    5 => reward: Floats,
    6 => done: Bools,
    7 => truncated: Bools,
    8 => agent_id: U32s,
    9 => episode_id: U64s,
    10 => style: U32s,
    11 => command: U32s,
    12 => policy_version: U64s,
    13 => actor_id: U32s,
    14 => style_distance: Floats,
    15 => latent: U32s,
    16 => avoided: Bools,
    17 => synthesized: Bools,
}

fn varint_len(value: u64) -> usize {
    (64 - (value | 1).leading_zeros() as usize).div_ceil(7)
}

/// A varint from the front of `bytes`; None where it is cut, or longer
/// or larger than a u64 (as prost refuses it).
fn take_varint(bytes: &mut &[u8]) -> Option<u64> {
    let mut value = 0u64;
    for shift in (0..64).step_by(7) {
        let (&byte, rest) = bytes.split_first()?;
        *bytes = rest;
        if shift == 63 && byte > 1 {
            return None;
        }
        value |= u64::from(byte & 0x7f) << shift;
        if byte < 0x80 {
            return Some(value);
        }
    }
    None
}

impl Column<'_> {
    /// Bytes of the packed values, key and length not included: 0 for
    /// none, which protobuf leaves out (every value takes a byte at least).
    fn payload_len(self) -> usize {
        match self {
            Column::Floats(v) => 4 * v.len(),
            Column::Bools(v) => v.len(),
            Column::U32s(v) => v.iter().map(|&x| varint_len(u64::from(x))).sum(),
            Column::U64s(v) => v.iter().map(|&x| varint_len(x)).sum(),
        }
    }

    fn put_payload(self, out: &mut Blocks<'_, impl BufMut>) {
        match self {
            Column::Floats(v) => out.put_each(v, |x, bytes: &mut [u8; 4]| *bytes = x.to_le_bytes()),
            Column::Bools(v) => out.put_each(v, |&x, byte: &mut [u8; 1]| byte[0] = u8::from(x)),
            Column::U32s(v) => v.iter().for_each(|&x| out.put_varint(u64::from(x))),
            Column::U64s(v) => v.iter().for_each(|&x| out.put_varint(x)),
        }
    }
}

/// Bytes gathered into a block and handed to the buffer a block at a time:
/// one call of the buffer's trait per 4 KiB instead of one per value.
struct Blocks<'o, B: BufMut> {
    block: [u8; 4096],
    len: usize,
    out: &'o mut B,
}

impl<'o, B: BufMut> Blocks<'o, B> {
    /// Room left in a block before it is handed on: a varint's most.
    const MARGIN: usize = 10;

    fn new(out: &'o mut B) -> Self {
        Self { block: [0; 4096], len: 0, out }
    }

    fn make_room(&mut self) {
        if self.len + Self::MARGIN > self.block.len() {
            self.out.put_slice(&self.block[..self.len]);
            self.len = 0;
        }
    }

    /// Fixed-width values, a block's worth per loop (which the compiler
    /// vectorises).
    fn put_each<T, const W: usize>(&mut self, values: &[T], write: impl Fn(&T, &mut [u8; W])) {
        let mut values = values;
        while !values.is_empty() {
            self.make_room();
            let n = values.len().min((self.block.len() - self.len) / W);
            let (now, later) = values.split_at(n);
            let bytes = &mut self.block[self.len..self.len + W * n];
            for (value, bytes) in now.iter().zip(bytes.chunks_exact_mut(W)) {
                write(value, bytes.try_into().expect("W bytes"));
            }
            self.len += W * n;
            values = later;
        }
    }

    #[inline]
    fn put_varint(&mut self, mut value: u64) {
        self.make_room();
        while value >= 0x80 {
            self.block[self.len] = value as u8 | 0x80;
            self.len += 1;
            value >>= 7;
        }
        self.block[self.len] = value as u8;
        self.len += 1;
    }

    fn finish(self) {
        self.out.put_slice(&self.block[..self.len]);
    }
}

/// Bytes of a length-delimited field whose payload is `payload` bytes.
fn field_len(field: u64, payload: usize) -> usize {
    varint_len(field << 3) + varint_len(payload as u64) + payload
}

/// A batch measured for writing: each column's payload length and the
/// chunk's, so that replay's server can reserve the message and write it
/// on one pass over the columns' lengths.
struct Measured<'a> {
    batch: &'a SampleBatch,
    /// The chunk, its columns' payload lengths and its own encoded length.
    chunk: Option<(&'a TrajectoryChunk, [usize; COLUMNS], usize)>,
    /// The batch's other fields alone.
    rest: SampleBatch,
}

impl<'a> Measured<'a> {
    fn new(batch: &'a SampleBatch) -> Self {
        let chunk = batch.samples.as_ref().map(|chunk| {
            let columns = columns(chunk);
            let payloads = columns.map(|(_, column)| column.payload_len());
            let samples =
                if chunk.samples == 0 { 0 } else { varint_len(SAMPLES_FIELD << 3) + varint_len(chunk.samples.into()) };
            let fields =
                columns.iter().zip(payloads).filter(|&(_, p)| p > 0).map(|((field, _), p)| field_len(*field, p));
            (chunk, payloads, samples + fields.sum::<usize>())
        });
        Self { batch, chunk, rest: SampleBatch { samples: None, ..*batch } }
    }

    /// `batch.encoded_len()`.
    fn len(&self) -> usize {
        self.rest.encoded_len() + self.chunk.map_or(0, |(_, _, chunk_len)| field_len(SAMPLES_FIELD, chunk_len))
    }

    /// Writes the batch as prost would, byte for byte. Fails only where
    /// `out` has no room for [`Self::len`] bytes.
    fn write(&self, out: &mut impl BufMut) -> Result<(), prost::EncodeError> {
        let Some((chunk, payloads, chunk_len)) = self.chunk else { return self.batch.encode(out) };
        if out.remaining_mut() < self.len() {
            // No room: prost's own encode says so, with its error.
            return self.batch.encode(out);
        }
        let mut blocks = Blocks::new(out);
        blocks.put_varint(SAMPLES_FIELD << 3 | u64::from(LENGTH_DELIMITED));
        blocks.put_varint(chunk_len as u64);
        if chunk.samples != 0 {
            blocks.put_varint(SAMPLES_FIELD << 3 | u64::from(VARINT));
            blocks.put_varint(chunk.samples.into());
        }
        for ((field, column), payload) in columns(chunk).into_iter().zip(payloads) {
            if payload > 0 {
                blocks.put_varint(field << 3 | u64::from(LENGTH_DELIMITED));
                blocks.put_varint(payload as u64);
                column.put_payload(&mut blocks);
            }
        }
        blocks.finish();
        self.rest.encode(out)
    }
}

/// `batch.encoded_len()`, measured a column at a time.
pub fn encoded_len(batch: &SampleBatch) -> usize {
    Measured::new(batch).len()
}

/// Writes `batch` as prost would, byte for byte, into `out`. Fails only
/// where `out` has no room for `batch.encoded_len()` bytes.
pub fn encode_batch(batch: &SampleBatch, out: &mut impl BufMut) -> Result<(), prost::EncodeError> {
    Measured::new(batch).write(out)
}

/// Values of a packed varint field, `from` each; None where a varint is
/// cut or malformed (prost then gives the error).
fn read_varints<T>(payload: &[u8], from: impl Fn(u64) -> T) -> Option<Vec<T>> {
    // Every value ends in the one byte of it under 0x80.
    let count = payload.iter().filter(|&&b| b < 0x80).count();
    if count == payload.len() {
        // One byte a value: one loop the compiler vectorises.
        return Some(payload.iter().map(|&b| from(u64::from(b))).collect());
    }
    let mut values = Vec::with_capacity(count);
    let mut bytes = payload;
    while !bytes.is_empty() {
        values.push(from(take_varint(&mut bytes)?));
    }
    Some(values)
}

impl ColumnMut<'_> {
    /// Fills the column from a packed payload as prost reads it (a u32 keeps
    /// a varint's low 32 bits, a bool is any varint but 0); None where
    /// prost must decide.
    fn read(self, payload: &[u8]) -> Option<()> {
        match self {
            ColumnMut::Floats(values) => {
                if !payload.len().is_multiple_of(4) {
                    return None;
                }
                *values = payload.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect();
            }
            ColumnMut::Bools(values) => *values = read_varints(payload, |v| v != 0)?,
            ColumnMut::U32s(values) => *values = read_varints(payload, |v| v as u32)?,
            ColumnMut::U64s(values) => *values = read_varints(payload, |v| v)?,
        }
        Some(())
    }
}

/// The extent of the field at the front of `bytes` (key included) and its
/// number, wire type and, for a length-delimited one, its payload; None
/// where it is malformed (prost then gives the error).
fn take_field<'a>(bytes: &mut &'a [u8]) -> Option<(&'a [u8], u64, u8, &'a [u8])> {
    let start = *bytes;
    let key = take_varint(bytes)?;
    let (field, wire_type) = (key >> 3, (key & 7) as u8);
    let payload: &[u8] = match wire_type {
        VARINT => {
            take_varint(bytes)?;
            &[]
        }
        FIXED64 | FIXED32 => {
            let n = if wire_type == FIXED64 { 8 } else { 4 };
            let (_, rest) = (bytes.len() >= n).then(|| bytes.split_at(n))?;
            *bytes = rest;
            &[]
        }
        LENGTH_DELIMITED => {
            let n = usize::try_from(take_varint(bytes)?).ok()?;
            let (payload, rest) = (bytes.len() >= n).then(|| bytes.split_at(n))?;
            *bytes = rest;
            payload
        }
        _ => return None,
    };
    Some((&start[..start.len() - bytes.len()], field, wire_type, payload))
}

/// The chunk in `bytes` with its columns read a block at a time, or None
/// where prost must decide (something but the usual layout).
fn fast_chunk(mut bytes: &[u8]) -> Option<TrajectoryChunk> {
    let mut rest = Vec::new();
    let mut packed: Vec<(u64, &[u8])> = Vec::with_capacity(COLUMNS);
    while !bytes.is_empty() {
        let (whole, field, wire_type, payload) = take_field(&mut bytes)?;
        if is_column(field) {
            // Unpacked values, or a field twice (prost concatenates): prost's business.
            if wire_type != LENGTH_DELIMITED || packed.iter().any(|&(f, _)| f == field) {
                return None;
            }
            packed.push((field, payload));
        } else {
            rest.extend_from_slice(whole);
        }
    }
    let mut chunk = TrajectoryChunk::decode(rest.as_slice()).ok()?;
    for (field, payload) in packed {
        column_mut(&mut chunk, field).expect("a column").read(payload)?;
    }
    Some(chunk)
}

fn fast_batch(mut bytes: &[u8]) -> Option<SampleBatch> {
    let mut rest = Vec::new();
    let mut chunk = None;
    while !bytes.is_empty() {
        let (whole, field, wire_type, payload) = take_field(&mut bytes)?;
        if field == SAMPLES_FIELD {
            // A second chunk would merge with the first: prost's business.
            if wire_type != LENGTH_DELIMITED || chunk.is_some() {
                return None;
            }
            chunk = Some(fast_chunk(payload)?);
        } else {
            rest.extend_from_slice(whole);
        }
    }
    let mut batch = SampleBatch::decode(rest.as_slice()).ok()?;
    batch.samples = chunk;
    Some(batch)
}

/// A `SampleBatch` from its protobuf bytes, as prost decodes it.
pub fn decode_batch(bytes: &[u8]) -> Result<SampleBatch, prost::DecodeError> {
    match fast_batch(bytes) {
        Some(batch) => Ok(batch),
        None => SampleBatch::decode(bytes),
    }
}

/// Replay's side of `Replay/Sample`: requests by prost, batches by [`encode_batch`].
#[derive(Clone, Copy, Debug, Default)]
pub struct SampleServerCodec;

/// The client's side: requests by prost, batches by [`decode_batch`] from
/// the message's bytes as one slice (prost would read them through the
/// `Buf` trait, a call per value).
#[derive(Clone, Copy, Debug, Default)]
pub struct SampleClientCodec;

impl Codec for SampleServerCodec {
    type Encode = SampleBatch;
    type Decode = SampleRequest;
    type Encoder = Self;
    type Decoder = Self;
    fn encoder(&mut self) -> Self {
        *self
    }
    fn decoder(&mut self) -> Self {
        *self
    }
}

impl Encoder for SampleServerCodec {
    type Item = SampleBatch;
    type Error = tonic::Status;
    fn encode(&mut self, batch: SampleBatch, buf: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
        // Room for the whole batch at once: grown a block at a time, the
        // buffer would be reallocated and copied a dozen times.
        let measured = Measured::new(&batch);
        buf.reserve(measured.len());
        measured.write(buf).map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

impl Decoder for SampleServerCodec {
    type Item = SampleRequest;
    type Error = tonic::Status;
    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<SampleRequest>, tonic::Status> {
        SampleRequest::decode(buf).map(Some).map_err(|e| tonic::Status::invalid_argument(e.to_string()))
    }
}

impl Codec for SampleClientCodec {
    type Encode = SampleRequest;
    type Decode = SampleBatch;
    type Encoder = Self;
    type Decoder = Self;
    fn encoder(&mut self) -> Self {
        *self
    }
    fn decoder(&mut self) -> Self {
        *self
    }
}

impl Encoder for SampleClientCodec {
    type Item = SampleRequest;
    type Error = tonic::Status;
    fn encode(&mut self, request: SampleRequest, buf: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
        request.encode(buf).map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

impl Decoder for SampleClientCodec {
    type Item = SampleBatch;
    type Error = tonic::Status;
    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<SampleBatch>, tonic::Status> {
        let bytes = buf.copy_to_bytes(buf.remaining());
        decode_batch(&bytes).map(Some).map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn put_varint(value: u64, out: &mut Vec<u8>) {
        let mut blocks = Blocks::new(out);
        blocks.put_varint(value);
        blocks.finish();
    }

    fn batch(n: usize, seed: u32) -> SampleBatch {
        let f = |k: usize| (0..k).map(|i| (i as f32 * 0.37 + seed as f32).sin() * 1e3).collect::<Vec<f32>>();
        SampleBatch {
            samples: Some(TrajectoryChunk {
                samples: n as u32,
                observation: f(n * 7),
                action: f(n * 2),
                behaviour_log_prob: f(n),
                reward: if seed.is_multiple_of(2) { f(n) } else { Vec::new() },
                done: (0..n).map(|i| i % 3 == 0).collect(),
                truncated: (0..n).map(|i| i % 5 == 1).collect(),
                agent_id: (0..n as u32).map(|i| i * 1000 + seed).collect(),
                episode_id: (0..n as u64).map(|i| i << 40).collect(),
                style: (0..n as u32).map(|i| i % 4).collect(),
                command: (0..n as u32).map(|i| (i % 3) << (7 * (i % 5))).collect(),
                policy_version: vec![u64::MAX; n],
                actor_id: vec![seed; n],
                style_distance: f(n),
                latent: if seed.is_multiple_of(2) { Vec::new() } else { vec![u32::MAX; n] },
                avoided: vec![true; n],
                synthesized: (0..n).map(|i| i % 2 == 0).collect(),
            }),
            policy_lag_min: u64::from(seed),
            policy_lag_max: 7,
            policy_lag_mean: 2.5,
        }
    }

    fn encoded(b: &SampleBatch) -> Vec<u8> {
        let mut out = Vec::new();
        encode_batch(b, &mut out).unwrap();
        out
    }

    #[test]
    fn what_it_writes_is_prosts_bytes_and_it_reads_them_back() {
        for (n, seed) in [(0, 0), (1, 1), (5, 2), (3000, 3)] {
            let b = batch(n, seed);
            let bytes = encoded(&b);
            assert_eq!(bytes, b.encode_to_vec());
            assert_eq!(encoded_len(&b), b.encoded_len());
            assert_eq!(SampleBatch::decode(bytes.as_slice()).unwrap(), b);
            assert_eq!(decode_batch(&bytes).unwrap(), b);
            assert_eq!(decode_batch(&b.encode_to_vec()).unwrap(), b);
        }
        let empty = SampleBatch::default();
        assert_eq!(encoded(&empty), empty.encode_to_vec());
    }

    #[test]
    fn what_prost_would_merge_is_left_to_prost() {
        // The chunk twice, and a float field twice: prost concatenates.
        let (a, b) = (batch(2, 1), batch(3, 2));
        let twice = [a.encode_to_vec(), b.encode_to_vec()].concat();
        assert_eq!(decode_batch(&twice).unwrap(), SampleBatch::decode(twice.as_slice()).unwrap());
        let chunk = TrajectoryChunk { action: vec![1.0, 2.0], ..Default::default() };
        let doubled = [chunk.encode_to_vec(), chunk.encode_to_vec()].concat();
        let mut message = vec![0x0a];
        put_varint(doubled.len() as u64, &mut message);
        message.extend_from_slice(&doubled);
        assert_eq!(decode_batch(&message).unwrap().samples.unwrap().action, vec![1.0, 2.0, 1.0, 2.0]);
    }

    #[test]
    fn varints_longer_than_they_need_and_u64s_in_u32_columns_read_as_prost_reads_them() {
        // style = [1 in two bytes, 2^33 + 5 (a u32 keeps 5)], done = [3 in two bytes, 0].
        let mut chunk = vec![0x08, 0x02];
        chunk.extend([0x52, 2 + varint_len((1 << 33) + 5) as u8, 0x81, 0x00]);
        put_varint((1 << 33) + 5, &mut chunk);
        chunk.extend([0x32, 0x03, 0x83, 0x00, 0x00]);
        let mut message = vec![0x0a];
        put_varint(chunk.len() as u64, &mut message);
        message.extend_from_slice(&chunk);
        let prosts = SampleBatch::decode(message.as_slice()).unwrap();
        let ours = decode_batch(&message).unwrap();
        assert_eq!(ours, prosts);
        let samples = ours.samples.unwrap();
        assert_eq!((samples.style, samples.done), (vec![1, 5], vec![true, false]));
    }

    proptest! {
        /// Whatever the bytes: cut, flipped or random, the answer is prost's.
        #[test]
        fn any_bytes_get_prosts_answer(cut in 0usize..400, flips in prop::collection::vec((0usize..400, any::<u8>()), 0..4), random in prop::collection::vec(any::<u8>(), 0..64)) {
            let mut bytes = encoded(&batch(4, 3));
            bytes.truncate(cut.min(bytes.len()));
            for (at, value) in flips {
                if let Some(b) = bytes.get_mut(at) { *b ^= value; }
            }
            for candidate in [bytes, random] {
                let ours = decode_batch(&candidate);
                let prosts = SampleBatch::decode(candidate.as_slice());
                prop_assert_eq!(ours.is_ok(), prosts.is_ok());
                if let (Ok(ours), Ok(prosts)) = (ours, prosts) {
                    // Bytes, not values: a flipped float may be NaN.
                    prop_assert_eq!(ours.encode_to_vec(), prosts.encode_to_vec());
                }
            }
        }
    }
}
