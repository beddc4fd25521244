//! Each codec on the way from an actor to the learner, alone on one
//! thread and on the producers' realistic samples: shared memory's encode
//! (the actor's `ShmSink`) and decode (replay's intake), then a
//! `SampleBatch`'s encode (replay's gRPC `Sample` server) and decode from
//! one contiguous buffer (the learner's side), by prost and by
//! `cusgail_proto::sample_codec`, which replay and the learner use. The
//! end-to-end run shares the cores among all of them; these say what each
//! costs by itself.

use anyhow::Result;
use cusgail_proto::cusgail::v1::SampleBatch;
use cusgail_proto::{sample_codec, shm};
use prost::Message as _;
use serde::Serialize;
use std::time::Instant;

use super::producer::realistic_chunk;

/// Samples/s of each codec on one thread.
#[derive(Serialize)]
pub(super) struct CodecSpeeds {
    pub(super) shm_encode: f64,
    pub(super) shm_decode: f64,
    pub(super) prost_batch_encode: f64,
    pub(super) prost_batch_decode: f64,
    pub(super) batch_encode: f64,
    pub(super) batch_decode: f64,
}

/// How long each codec is timed, at least.
const TIMED_S: f64 = 0.5;
/// Batches the whole-column encoder is timed on (it takes each by value).
const OWNED_BATCHES: usize = 16;

pub(super) fn measure(chunk_samples: u32, batch_samples: u32) -> Result<CodecSpeeds> {
    // One simulation's samples: the batch, and its first samples as the chunk.
    let samples = realistic_chunk(chunk_samples.max(batch_samples), 1)?;
    let first = |n: u32| cusgail_proto::chunk::select(&samples, &(0..n as usize).collect::<Vec<_>>());
    let chunk = first(chunk_samples);
    let mut message = vec![0u8; shm::chunk_len(&chunk)?];
    let shm_encode = rate(chunk_samples, || shm::encode_chunk_into(&chunk, 1, &mut message).expect("it fits"));
    let shm_decode = rate(chunk_samples, || {
        std::hint::black_box(shm::decode_chunk(&message).expect("a chunk it encoded"));
    });
    let batch = SampleBatch { samples: Some(first(batch_samples)), ..Default::default() };
    let mut bytes = Vec::with_capacity(batch.encoded_len());
    let prost_batch_encode = rate(batch_samples, || {
        bytes.clear();
        batch.encode(&mut bytes).expect("the buffer grows");
    });
    let prost_batch_decode = rate(batch_samples, || {
        std::hint::black_box(SampleBatch::decode(bytes.as_slice()).expect("a batch it encoded"));
    });
    // Replay's server hands the codec batches it owns: copies made before
    // the clock starts.
    bytes.clear();
    sample_codec::encode_batch(&batch, &mut bytes).expect("the buffer grows"); // warm-up
    let owned: Vec<SampleBatch> = (0..OWNED_BATCHES).map(|_| batch.clone()).collect();
    // Each batch is freed once written, as on the server: that is timed too.
    let start = Instant::now();
    for owned in owned {
        bytes.clear();
        sample_codec::encode_batch(&owned, &mut bytes).expect("the buffer grows");
        drop(owned);
    }
    let batch_encode = (OWNED_BATCHES * batch_samples as usize) as f64 / start.elapsed().as_secs_f64();
    let batch_decode = rate(batch_samples, || {
        std::hint::black_box(sample_codec::decode_batch(&bytes).expect("a batch it encoded"));
    });
    Ok(CodecSpeeds { shm_encode, shm_decode, prost_batch_encode, prost_batch_decode, batch_encode, batch_decode })
}

/// Samples/s of `work` on `samples` samples, run for at least [`TIMED_S`]
/// after one warm-up call.
fn rate(samples: u32, mut work: impl FnMut()) -> f64 {
    work();
    let (start, mut calls) = (Instant::now(), 0u64);
    while calls == 0 || start.elapsed().as_secs_f64() < TIMED_S {
        work();
        calls += 1;
    }
    (calls * u64::from(samples)) as f64 / start.elapsed().as_secs_f64()
}
