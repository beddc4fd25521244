//! The flooders of `bench transport --flooders K`: processes that send replay
//! only messages it must refuse, at a fixed rate, while the valid producers
//! run, so the bench can say what a flood costs them.
//!
//! Each flooder opens a valid stream (the valid producers' layout) and then
//! sends, in turn, one message of each kind of its transport:
//!
//! | transport | wrong layout | corrupt | oversized |
//! |---|---|---|---|
//! | gRPC | a chunk with one float too many per observation | bytes that are not protobuf | one byte over replay's `max_message_bytes` |
//! | iceoryx2 | the same chunk, well encoded | a chunk with another magic | a chunk header claiming 2³² − 1 samples |
//!
//! Replay must refuse every one, count it in `InfoResponse.refused`, and
//! store nothing of it. Over gRPC a refusal ends the insert stream, so each
//! flood message rides a stream of its own (header, then the message);
//! over shared memory the stream stays open and the refusals follow one
//! another on it. Replay slows a gRPC client whose streams it keeps
//! refusing (`cusgail_replay::backoff`); with `--reconnect` each message
//! goes out on a new connection, as a client trying to escape that would
//! (the back-off counts it with every connection never accepted).

use super::Transport;
use super::worker::{self, Worker};
use anyhow::{Context, Result, bail, ensure};
use clap::Args;
use cusgail_actor::ShmPublisher;
use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::{InsertRequest, InsertResponse, StreamHeader, TrajectoryChunk, insert_request::Item};
use cusgail_proto::shm;
use cusgail_sim::observation::OBSERVATION_LEN;
use prost::Message as _;
use prost::bytes::{Buf as _, BufMut as _, Bytes};
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::codegen::http::uri::PathAndQuery;

/// Samples in a flood chunk (small: a flood is many messages, not big ones).
const FLOOD_SAMPLES: u32 = 64;

/// The hidden subcommand a flooder process runs.
#[derive(Args)]
pub struct FlooderArgs {
    #[arg(long, value_enum)]
    transport: Transport,
    /// Replay's gRPC address (HOST:PORT), for `--transport grpc`.
    #[arg(long)]
    address: String,
    /// Replay's shared-memory service, for `--transport shm`.
    #[arg(long)]
    service: String,
    /// Replay's `max_message_bytes` (the oversized message is one byte more).
    #[arg(long)]
    max_message_bytes: usize,
    /// Flood messages per second (0: as fast as it can).
    #[arg(long)]
    rate: f64,
    /// gRPC: a new connection for every message.
    #[arg(long)]
    reconnect: bool,
    /// This flooder's stream sender id.
    #[arg(long)]
    actor_id: u32,
    #[arg(long, env = "CUSGAIL_TOKEN", hide_env_values = true)]
    token: String,
}

/// What a flooder prints on its last line.
#[derive(Serialize, Deserialize)]
pub(super) struct FlooderReport {
    /// Flood messages sent (each one replay must refuse).
    pub(super) messages: u64,
    /// gRPC only: flood messages replay answered with success (must be 0).
    pub(super) accepted: u64,
    pub(super) seconds: f64,
}

/// Starts a flooder process; it waits for its start signal.
pub(super) fn start_flooder(
    binary: &std::path::Path,
    replay: &super::consumer::ReplayProcess,
    transport: Transport,
    rate: f64,
    reconnect: bool,
    actor_id: u32,
) -> Result<Worker> {
    let mut command = worker::command(binary, "transport-flooder", transport, replay);
    command.args(["--max-message-bytes", &replay.max_message_bytes.to_string()]).args([
        "--rate",
        &rate.to_string(),
        "--actor-id",
        &actor_id.to_string(),
    ]);
    if reconnect {
        command.arg("--reconnect");
    }
    Worker::spawn(format!("flooder {actor_id}"), command, replay)
}

/// A chunk of the valid producers' layout, zeros throughout, with
/// `observation_len` floats per observation.
fn chunk_of_width(observation_len: usize) -> TrajectoryChunk {
    let n = FLOOD_SAMPLES as usize;
    TrajectoryChunk {
        samples: FLOOD_SAMPLES,
        observation: vec![0.0; n * observation_len],
        action: vec![0.0; 2 * n],
        ..Default::default()
    }
}

/// The flood messages of one transport, in the order they are sent.
fn flood_messages(transport: Transport, sender: u32, max_message_bytes: usize) -> Result<Vec<Bytes>> {
    let wrong_layout = chunk_of_width(OBSERVATION_LEN + 1);
    let messages: Vec<Vec<u8>> = match transport {
        Transport::Grpc => vec![
            InsertRequest { item: Some(Item::Chunk(wrong_layout)) }.encode_to_vec(),
            // Field 31 with wire type 7, which does not exist.
            vec![0xff; 4096],
            vec![0xff; max_message_bytes + 1],
        ],
        Transport::Shm => {
            let encoded = |chunk: &TrajectoryChunk| -> Result<Vec<u8>> {
                let mut out = vec![0; shm::chunk_len(chunk)?];
                shm::encode_chunk_into(chunk, sender, &mut out)?;
                Ok(out)
            };
            let mut corrupt = encoded(&chunk_of_width(OBSERVATION_LEN))?;
            corrupt[..4].copy_from_slice(b"XXXX");
            let mut claims_too_many = encoded(&chunk_of_width(OBSERVATION_LEN))?;
            claims_too_many[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
            vec![encoded(&wrong_layout)?, corrupt, claims_too_many]
        }
    };
    Ok(messages.into_iter().map(Bytes::from).collect())
}

/// `Replay/Insert` with messages sent as the bytes given: the flood is
/// whatever bytes a broken or hostile client would send.
#[derive(Clone, Copy)]
struct RawInsertCodec;

impl Codec for RawInsertCodec {
    type Encode = Bytes;
    type Decode = InsertResponse;
    type Encoder = Self;
    type Decoder = Self;

    fn encoder(&mut self) -> Self {
        *self
    }

    fn decoder(&mut self) -> Self {
        *self
    }
}

impl Encoder for RawInsertCodec {
    type Item = Bytes;
    type Error = tonic::Status;

    fn encode(&mut self, bytes: Bytes, buf: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
        buf.put_slice(&bytes);
        Ok(())
    }
}

impl Decoder for RawInsertCodec {
    type Item = InsertResponse;
    type Error = tonic::Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<InsertResponse>, tonic::Status> {
        let bytes = buf.copy_to_bytes(buf.remaining());
        InsertResponse::decode(bytes.as_ref()).map(Some).map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

/// Where a flooder sends.
// One per flooder process: its size does not matter.
#[allow(clippy::large_enum_variant)]
enum Port {
    Shm(ShmPublisher),
    Grpc {
        runtime: tokio::runtime::Runtime,
        endpoint: tonic::transport::Endpoint,
        bearer: Bearer,
        /// The connection, or `None` when each message opens its own.
        grpc: Option<GrpcClient>,
        header: Bytes,
    },
}

type GrpcClient =
    tonic::client::Grpc<tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Bearer>>;

async fn connect(endpoint: &tonic::transport::Endpoint, bearer: &Bearer) -> Result<GrpcClient> {
    let channel = endpoint.connect().await.context("connecting to replay")?;
    Ok(tonic::client::Grpc::new(tonic::service::interceptor::InterceptedService::new(channel, bearer.clone())))
}

impl Port {
    fn open(args: &FlooderArgs, header: &StreamHeader) -> Result<Self> {
        Ok(match args.transport {
            Transport::Shm => {
                let publisher = ShmPublisher::new(&args.service, || false)?;
                publisher.publish(shm::stream_header_len(header), |out| shm::encode_stream_header_into(header, out))?;
                Self::Shm(publisher)
            }
            Transport::Grpc => {
                let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
                let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{}", args.address))?;
                let bearer = Bearer::new(&args.token).map_err(anyhow::Error::msg)?;
                let grpc = if args.reconnect { None } else { Some(runtime.block_on(connect(&endpoint, &bearer))?) };
                let header = InsertRequest { item: Some(Item::Header(header.clone())) }.encode_to_vec().into();
                Self::Grpc { runtime, endpoint, bearer, grpc, header }
            }
        })
    }

    /// Sends one flood message; returns whether replay accepted it.
    fn send(&mut self, message: &Bytes) -> Result<bool> {
        match self {
            Self::Shm(publisher) => {
                publisher.publish(message.len(), |out| {
                    out.copy_from_slice(message);
                    Ok(())
                })?;
                Ok(false)
            }
            Self::Grpc { runtime, endpoint, bearer, grpc, header } => runtime.block_on(async {
                let mut own;
                let grpc = match grpc {
                    Some(grpc) => grpc,
                    None => {
                        own = connect(endpoint, bearer).await?;
                        &mut own
                    }
                };
                grpc.ready().await.context("replay's connection")?;
                let stream = tokio_stream::iter([header.clone(), message.clone()]);
                let path = PathAndQuery::from_static("/cusgail.v1.Replay/Insert");
                Ok(grpc.client_streaming(tonic::Request::new(stream), path, RawInsertCodec).await.is_ok())
            }),
        }
    }
}

/// The flooder process: after the bench says go, flood messages at
/// `args.rate` until it says stop.
pub fn flood(args: &FlooderArgs) -> Result<()> {
    ensure!(args.rate >= 0.0 && args.rate.is_finite(), "--rate must be 0 or more");
    let header = StreamHeader { sender: args.actor_id, ..cusgail_dataset::stream_header(1, "rollout") };
    let messages = flood_messages(args.transport, args.actor_id, args.max_message_bytes)?;
    let mut port = Port::open(args, &header)?;
    let mut stdout = std::io::stdout().lock();
    writeln!(stdout, "ready")?;
    stdout.flush()?;
    let stop = Arc::new(AtomicBool::new(false));
    // Reads `go`, then `stop`, then waits for the bench to hang up (see below).
    let (went, go) = std::sync::mpsc::channel();
    let listener = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut lines = std::io::stdin().lock().lines();
            let _ = went.send(lines.next().and_then(Result::ok));
            let _ = lines.next();
            stop.store(true, Ordering::Relaxed);
            for _ in lines {}
        })
    };
    match go.recv() {
        Ok(Some(line)) if line.trim() == "go" => {}
        _ => bail!("the bench went away before the start"),
    }
    let started = Instant::now();
    let interval = (args.rate > 0.0).then(|| Duration::from_secs_f64(1.0 / args.rate));
    let (mut sent, mut accepted) = (0u64, 0u64);
    while !stop.load(Ordering::Relaxed) {
        accepted += u64::from(port.send(&messages[sent as usize % messages.len()])?);
        sent += 1;
        if let Some(interval) = interval {
            let due = started + interval.mul_f64(sent as f64);
            std::thread::sleep(due.saturating_duration_since(Instant::now()));
        }
    }
    let report = FlooderReport { messages: sent, accepted, seconds: started.elapsed().as_secs_f64() };
    writeln!(stdout, "{}", serde_json::to_string(&report)?)?;
    stdout.flush()?;
    // As the producers do: shared memory has no acknowledgement, so stay
    // until the bench has counted the refusals and hangs up.
    listener.join().map_err(|_| anyhow::anyhow!("the stdin thread panicked"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use cusgail_proto::shm::Message;

    #[test]
    fn every_shared_memory_flood_message_is_refused_by_the_decoder_or_by_its_layout() {
        let messages = flood_messages(Transport::Shm, 9, 1 << 20).unwrap();
        match shm::decode(&messages[0]).unwrap() {
            Message::Chunk(chunk) => assert_eq!(chunk.observation.len(), 64 * (OBSERVATION_LEN + 1)),
            other => panic!("the wrong-layout message decodes as a chunk, not {other:?}"),
        }
        assert!(shm::decode(&messages[1]).is_err() && shm::decode(&messages[2]).is_err());
    }

    #[test]
    fn grpc_flood_messages_are_a_wrong_layout_garbage_and_one_byte_too_many() {
        let messages = flood_messages(Transport::Grpc, 9, 1 << 20).unwrap();
        assert!(matches!(InsertRequest::decode(&messages[0][..]).unwrap().item, Some(Item::Chunk(_))));
        assert!(InsertRequest::decode(&messages[1][..]).is_err());
        assert_eq!(messages[2].len(), (1 << 20) + 1);
    }
}
