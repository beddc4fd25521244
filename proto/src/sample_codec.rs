//! `Replay/Sample`'s batches on the wire, with their float columns
//! written and read as whole slices. A batch is mostly floats (72 of a
//! sample's ~86 values); prost encodes and decodes a packed float one value
//! at a time, which made the gRPC way out of replay the transport's limit
//! (BENCHMARKS.md). The bytes are ordinary protobuf: prost decodes what
//! [`encode_batch`] writes (the float fields come after the chunk's other
//! fields rather than in field order, which protobuf allows), and
//! [`decode_batch`] reads any encoding of a `SampleBatch`, falling back to
//! prost's decoder for everything but the layout [`encode_batch`] and prost
//! write (one occurrence of each packed float field), so every input gets
//! prost's answer.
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

/// `SampleBatch.samples`.
const SAMPLES_FIELD: u64 = 1;

/// The chunk's float columns by field number (samples.proto).
fn float_column(chunk: &mut TrajectoryChunk, field: u64) -> Option<&mut Vec<f32>> {
    match field {
        2 => Some(&mut chunk.observation),
        3 => Some(&mut chunk.action),
        4 => Some(&mut chunk.behaviour_log_prob),
        5 => Some(&mut chunk.reward),
        14 => Some(&mut chunk.style_distance),
        _ => None,
    }
}
const FLOAT_FIELDS: [u64; 5] = [2, 3, 4, 5, 14];

fn put_varint(mut value: u64, out: &mut impl BufMut) {
    while value >= 0x80 {
        out.put_u8(value as u8 | 0x80);
        value >>= 7;
    }
    out.put_u8(value as u8);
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

/// Bytes of a packed float field of `n` values, key and length included.
fn float_field_len(field: u64, n: usize) -> usize {
    if n == 0 { 0 } else { varint_len(field << 3) + varint_len(4 * n as u64) + 4 * n }
}

fn put_float_field(field: u64, values: &[f32], out: &mut impl BufMut) {
    if values.is_empty() {
        return;
    }
    put_varint(field << 3 | u64::from(LENGTH_DELIMITED), out);
    put_varint(4 * values.len() as u64, out);
    // Little-endian bytes a block at a time: one loop the compiler
    // vectorises, one copy into the buffer per block.
    let mut block = [0u8; 4096];
    for values in values.chunks(block.len() / 4) {
        let bytes = &mut block[..4 * values.len()];
        for (value, out) in values.iter().zip(bytes.chunks_exact_mut(4)) {
            out.copy_from_slice(&value.to_le_bytes());
        }
        out.put_slice(bytes);
    }
}

/// Writes `batch` as protobuf into `out`; as many bytes as
/// `batch.encoded_len()`. Fails only where `out` has no room for them.
pub fn encode_batch(mut batch: SampleBatch, out: &mut impl BufMut) -> Result<(), prost::EncodeError> {
    let Some(mut chunk) = batch.samples.take() else { return batch.encode(out) };
    let floats: Vec<(u64, Vec<f32>)> = FLOAT_FIELDS
        .iter()
        .map(|&field| (field, std::mem::take(float_column(&mut chunk, field).expect("a float field"))))
        .collect();
    let chunk_len = chunk.encoded_len() + floats.iter().map(|(f, v)| float_field_len(*f, v.len())).sum::<usize>();
    let head = varint_len(SAMPLES_FIELD << 3) + varint_len(chunk_len as u64);
    if out.remaining_mut() < head + chunk_len + batch.encoded_len() {
        // No room: prost's own encode says so, with its error.
        for (field, values) in floats {
            *float_column(&mut chunk, field).expect("a float field") = values;
        }
        batch.samples = Some(chunk);
        return batch.encode(out);
    }
    put_varint(SAMPLES_FIELD << 3 | u64::from(LENGTH_DELIMITED), out);
    put_varint(chunk_len as u64, out);
    chunk.encode(out)?;
    for (field, values) in &floats {
        put_float_field(*field, values, out);
    }
    batch.encode(out)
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

/// The chunk in `bytes` with its float columns copied whole, or None
/// where prost must decide (something but the usual layout).
fn fast_chunk(mut bytes: &[u8]) -> Option<TrajectoryChunk> {
    let mut rest = Vec::with_capacity(bytes.len() / 4);
    let mut floats: Vec<(u64, &[u8])> = Vec::with_capacity(FLOAT_FIELDS.len());
    while !bytes.is_empty() {
        let (whole, field, wire_type, payload) = take_field(&mut bytes)?;
        if FLOAT_FIELDS.contains(&field) {
            let once = !floats.iter().any(|&(f, _)| f == field);
            if wire_type != LENGTH_DELIMITED || payload.len() % 4 != 0 || !once {
                return None;
            }
            floats.push((field, payload));
        } else {
            rest.extend_from_slice(whole);
        }
    }
    let mut chunk = TrajectoryChunk::decode(rest.as_slice()).ok()?;
    for (field, payload) in floats {
        let values = payload.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect();
        *float_column(&mut chunk, field).expect("a float field") = values;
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
        encode_batch(batch, buf).map_err(|e| tonic::Status::internal(e.to_string()))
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
                agent_id: (0..n as u32).map(|i| i * 1000 + seed).collect(),
                episode_id: (0..n as u64).map(|i| i << 40).collect(),
                policy_version: vec![u64::MAX; n],
                style_distance: f(n),
                avoided: vec![true; n],
                ..Default::default()
            }),
            policy_lag_min: u64::from(seed),
            policy_lag_max: 7,
            policy_lag_mean: 2.5,
        }
    }

    fn encoded(b: &SampleBatch) -> Vec<u8> {
        let mut out = Vec::new();
        encode_batch(b.clone(), &mut out).unwrap();
        out
    }

    #[test]
    fn what_it_writes_prost_reads_and_its_length_is_prosts() {
        for (n, seed) in [(0, 0), (1, 1), (5, 2), (3000, 3)] {
            let b = batch(n, seed);
            let bytes = encoded(&b);
            assert_eq!(bytes.len(), b.encoded_len());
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
