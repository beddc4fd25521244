//! `cusgail bench transport`: samples/s and MB/s from actor processes into
//! replay's rollout table and out again to a learner, over iceoryx2 shared
//! memory and over gRPC on loopback, side by side in one run.
//!
//! For each transport (shared memory first, then gRPC) the bench starts a
//! fresh `cusgail-replay` (the binary next to this one) on 127.0.0.1 with a
//! random bearer token, shared-memory ingest on a service name of its own and
//! a rollout table of up to [`TABLE_SAMPLES`] samples whose inserts wait only
//! while it is full of unserved samples (see [`ReplayProcess::start`]): producers
//! are never held back by a sampling ratio, and nothing is overwritten.
//! K producer processes — this binary again, as the hidden
//! `bench transport-producer` — each build one chunk of realistic samples
//! (observations of the training segment's vehicles, one frame each, with
//! their actions, style and CIL command, a behaviour log-probability, flags,
//! ids and a policy version), open a `ShmSink` or a `GrpcSink` on it, and
//! send that chunk again and again. The consumer, in this process, takes the
//! samples back through gRPC `Sample` streams on the rollout table (one by
//! default, more in parallel on request, each on its own connection, in
//! large batches) until it has every sample the producers sent, decoding
//! every batch with prost as a learner would (from one contiguous buffer:
//! see [`SampleCodec`]).
//!
//! The clock starts once every producer has opened its stream and every
//! sample stream is open, when the producers are told to go, and stops at
//! the last batch received: end-to-end samples/s is all samples over that
//! time. MB/s is that rate times the bytes of one sample's columns as an
//! actor sends them (observation, action and the per-sample columns;
//! 1 MB = 10⁶ bytes). Beside it stand the producers' own send rate (all
//! samples over the slowest producer's sending time; over shared memory a
//! send returns once the message is queued for replay, over gRPC `finish`
//! returns once replay stored it) and how long the consumer took after the
//! last producer was done; a long tail means the way out is the limit.

use crate::process::{ChildProcess, random_token};
use anyhow::{Context, Result, anyhow, ensure};
use clap::{Args, ValueEnum};
use cusgail_actor::{GrpcSink, SampleSink, ShmSink};
use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::{
    InfoRequest, InfoResponse, SampleBatch, SampleRequest, StreamHeader, TrajectoryChunk, replay_client::ReplayClient,
};
use cusgail_sim::observation::{OBSERVATION_LEN, Terminal, observe};
use cusgail_sim::scenario::Scenario;
use cusgail_sim::traffic::{DT, Simulation};
use prost::Message as _;
use prost::bytes::Buf as _;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::PathBuf;
use std::process::{ChildStdin, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::codegen::http::uri::PathAndQuery;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

/// Largest chunk or batch replay takes or serves (its `MAX_CHUNK_SAMPLES`).
const MAX_SAMPLES_PER_MESSAGE: u32 = 65_536;
/// Policy version every producer stamps on its samples and the consumer
/// samples at (no lag, nothing stale).
const POLICY_VERSION: u64 = 1;
/// Simulated seconds before the producers observe, so the road is full.
const WARMUP_S: f64 = 60.0;
/// Most samples replay's rollout table holds (about 330 bytes each there).
const TABLE_SAMPLES: u64 = 1 << 21;
/// How long replay and the producers get to start, and replay to stop.
const START_TIMEOUT: Duration = Duration::from_secs(10);

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// iceoryx2 shared memory (`ShmSink`).
    Shm,
    /// gRPC client streaming on loopback (`GrpcSink`).
    Grpc,
}

#[derive(Args)]
pub struct TransportArgs {
    /// Producer processes (actors) sending at once.
    #[arg(long, default_value_t = 2)]
    producers: usize,
    /// Samples each producer sends over shared memory (rounded up to whole chunks).
    #[arg(long, default_value_t = 5_000_000)]
    shm_samples: u64,
    /// Samples each producer sends over gRPC (rounded up to whole chunks).
    #[arg(long, default_value_t = 3_000_000)]
    grpc_samples: u64,
    /// Samples per chunk a producer sends.
    #[arg(long, default_value_t = 1024)]
    chunk: u32,
    /// Samples per batch the consumer asks for.
    #[arg(long, default_value_t = 8192)]
    batch: u32,
    /// gRPC sample streams the consumer reads in parallel, each on its own connection.
    #[arg(long, default_value_t = 1)]
    streams: usize,
    /// Seconds each transport's run may take before the bench gives up.
    #[arg(long, default_value_t = 60)]
    timeout_s: u64,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// The hidden subcommand a producer process runs.
#[derive(Args)]
pub struct ProducerArgs {
    #[arg(long, value_enum)]
    transport: Transport,
    /// Replay's gRPC address (HOST:PORT), for `--transport grpc`.
    #[arg(long)]
    address: String,
    /// Replay's shared-memory service, for `--transport shm`.
    #[arg(long)]
    service: String,
    /// Chunks to send.
    #[arg(long)]
    chunks: u64,
    /// Samples per chunk.
    #[arg(long)]
    chunk: u32,
    /// This producer's actor id (the stream's sender and the samples' `actor_id`).
    #[arg(long)]
    actor_id: u32,
    #[arg(long, env = "CUSGAIL_TOKEN", hide_env_values = true)]
    token: String,
}

/// What a producer prints on its last line.
#[derive(Serialize, Deserialize)]
struct ProducerReport {
    samples: u64,
    /// Bytes of the samples' columns.
    bytes: u64,
    /// From the start signal until the sink finished.
    seconds: f64,
}

#[derive(Serialize)]
struct Report {
    /// UTC, YYYY-MM-DD.
    date: String,
    producers: usize,
    chunk_samples: u32,
    batch_samples: u32,
    consumer_streams: usize,
    observation_len: usize,
    /// Bytes of one sample's columns as an actor sends them.
    sample_bytes: f64,
    runs: Vec<Run>,
}

#[derive(Serialize)]
struct Run {
    transport: Transport,
    samples: u64,
    seconds: f64,
    samples_per_s: f64,
    mb_per_s: f64,
    producer_samples_per_s: f64,
    /// Seconds from the slowest producer's finish to the last batch.
    consumer_tail_s: f64,
}

pub fn run(args: &TransportArgs) -> Result<()> {
    let limit = 1..=MAX_SAMPLES_PER_MESSAGE;
    ensure!(args.producers >= 1, "--producers must be at least 1");
    ensure!(args.streams >= 1, "--streams must be at least 1");
    ensure!(
        limit.contains(&args.chunk) && limit.contains(&args.batch),
        "--chunk and --batch must be 1..={MAX_SAMPLES_PER_MESSAGE}"
    );
    ensure!(args.shm_samples >= 1 && args.grpc_samples >= 1, "--shm-samples and --grpc-samples must be at least 1");
    ensure!(args.timeout_s >= 1, "--timeout-s must be at least 1");
    let binaries = Binaries::find()?;
    let runtime = tokio::runtime::Runtime::new().context("cannot start the consumer's tokio runtime")?;
    let mut runs = Vec::new();
    let mut sample_bytes = 0.0;
    for (transport, per_producer) in [(Transport::Shm, args.shm_samples), (Transport::Grpc, args.grpc_samples)] {
        let (run, bytes) = measure(&runtime, &binaries, args, transport, per_producer.div_ceil(args.chunk.into()))
            .with_context(|| format!("{} run", name(transport)))?;
        runs.push(run);
        sample_bytes = bytes;
    }
    let report = Report {
        date: utc_date(SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs())),
        producers: args.producers,
        chunk_samples: args.chunk,
        batch_samples: args.batch,
        consumer_streams: args.streams,
        observation_len: OBSERVATION_LEN,
        sample_bytes,
        runs,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

fn name(transport: Transport) -> &'static str {
    match transport {
        Transport::Shm => "iceoryx2",
        Transport::Grpc => "gRPC",
    }
}

fn print_table(r: &Report) {
    println!(
        "{}, 127.0.0.1: {} producer process(es) → cusgail-replay rollout table → 1 consumer on {} gRPC Sample stream(s)",
        r.date, r.producers, r.consumer_streams
    );
    println!(
        "sample: {}-float observation + 2-float action + per-sample columns = {:.0} bytes; chunks of {}, batches of {}",
        r.observation_len, r.sample_bytes, r.chunk_samples, r.batch_samples
    );
    println!(
        "{:<10}{:>10}{:>12}{:>14}{:>10}{:>18}{:>14}",
        "transport", "producers", "samples", "samples/s", "MB/s", "producers' send/s", "consumer tail"
    );
    for run in &r.runs {
        println!(
            "{:<10}{:>10}{:>12}{:>14.0}{:>10.1}{:>18.0}{:>13.2}s",
            name(run.transport),
            r.producers,
            run.samples,
            run.samples_per_s,
            run.mb_per_s,
            run.producer_samples_per_s,
            run.consumer_tail_s
        );
    }
}

/// The two binaries the bench runs: replay and this one (as producer).
struct Binaries {
    cusgail: PathBuf,
    replay: PathBuf,
}

impl Binaries {
    fn find() -> Result<Self> {
        let cusgail = std::env::current_exe().context("cannot find the path of this executable")?;
        let replay = cusgail.with_file_name("cusgail-replay");
        ensure!(
            replay.is_file(),
            "{} is missing: the bench runs the replay binary next to this one; build it with `cargo build --release --workspace`",
            replay.display()
        );
        Ok(Self { cusgail, replay })
    }
}

/// One transport's run on a fresh replay; returns it with the bytes per sample.
fn measure(
    runtime: &tokio::runtime::Runtime,
    binaries: &Binaries,
    args: &TransportArgs,
    transport: Transport,
    chunks: u64,
) -> Result<(Run, f64)> {
    let total = args.producers as u64 * chunks * u64::from(args.chunk);
    eprintln!("{}: {} producers × {} samples", name(transport), args.producers, chunks * u64::from(args.chunk));
    let replay = ReplayProcess::start(&binaries.replay, total)?;
    let mut producers = Vec::with_capacity(args.producers);
    for k in 0..args.producers {
        producers.push(Producer::start(&binaries.cusgail, &replay, transport, chunks, args.chunk, k as u32 + 1)?);
    }
    for producer in &mut producers {
        producer.ready()?;
    }
    let timeout = Duration::from_secs(args.timeout_s);
    let consumed = runtime.block_on(async {
        wait_for_layout(client(&replay).await?).await?;
        let streams = open_streams(&replay, total, args.batch, args.streams, timeout).await?;
        let started = Instant::now();
        for producer in &mut producers {
            producer.go()?;
        }
        let received = tokio::select! {
            received = tokio::time::timeout(timeout, drain(streams)) => received
                .map_err(|_| anyhow!("the consumer had not received every sample within {} s (--timeout-s)", args.timeout_s))??,
            failed = first_exit(&mut producers) => return Err(failed),
        };
        Ok::<_, anyhow::Error>((started, received))
    });
    let (started, (received, last_batch)) = consumed?;
    ensure!(received == total, "the consumer received {received} samples, the producers were to send {total}");
    let mut sent = ProducerReport { samples: 0, bytes: 0, seconds: 0.0 };
    for producer in producers {
        let report = producer.finish()?;
        sent.samples += report.samples;
        sent.bytes += report.bytes;
        sent.seconds = sent.seconds.max(report.seconds);
    }
    ensure!(sent.samples == total, "the producers sent {} samples, {total} were planned", sent.samples);
    let info =
        runtime.block_on(async { client(&replay).await?.info(InfoRequest {}).await.context("Info") })?.into_inner();
    check_info(&info, total)?;
    replay.stop()?;
    let seconds = last_batch.duration_since(started).as_secs_f64();
    let sample_bytes = sent.bytes as f64 / sent.samples as f64;
    let samples_per_s = total as f64 / seconds;
    let run = Run {
        transport,
        samples: total,
        seconds,
        samples_per_s,
        mb_per_s: samples_per_s * sample_bytes / 1e6,
        producer_samples_per_s: total as f64 / sent.seconds,
        consumer_tail_s: (seconds - sent.seconds).max(0.0),
    };
    eprintln!("{}: {total} samples in {seconds:.2} s", name(transport));
    Ok((run, sample_bytes))
}

/// Replay stored and served every sample and refused nothing.
fn check_info(info: &InfoResponse, total: u64) -> Result<()> {
    ensure!(info.refused == 0, "replay refused {} messages", info.refused);
    let rollout = info.tables.iter().find(|t| t.name == "rollout").context("replay has no rollout table")?;
    ensure!(
        rollout.inserted == total && rollout.sampled == total && rollout.size == 0,
        "replay's rollout table inserted {}, served {} and holds {} samples; {total} were sent",
        rollout.inserted,
        rollout.sampled,
        rollout.size
    );
    Ok(())
}

/// A `cusgail-replay` serving on loopback, with shared-memory ingest and a
/// token of its own.
struct ReplayProcess {
    process: ChildProcess,
    address: String,
    service: String,
    token: String,
}

impl ReplayProcess {
    /// Starts replay for a run of `samples`. Its rollout table holds them
    /// all, up to [`TABLE_SAMPLES`]; beyond, inserts wait while the table is
    /// full of unserved samples — a samples-per-insert ratio of 1 with the
    /// whole table as slack, which never binds while the consumer keeps up,
    /// and keeps replay's memory bounded however long the run.
    fn start(binary: &std::path::Path, samples: u64) -> Result<Self> {
        let token = random_token()?;
        let service = format!("cusgail/bench/transport/{}-{token}", std::process::id());
        let dir = tempfile::tempdir().context("cannot create a temporary directory for replay's configuration")?;
        let config = dir.path().join("replay.toml");
        // At least 2: with the ratio, 1 sample could never be served.
        let capacity = samples.clamp(2, TABLE_SAMPLES);
        let toml = format!(
            "[rollout]\ncapacity = {capacity}\nsamples_per_insert = 1.0\nmin_size = 1\nerror_buffer = {}\n\n[shm]\nenabled = true\nservice = \"{service}\"\n",
            capacity - 1
        );
        std::fs::write(&config, toml).with_context(|| format!("cannot write {}", config.display()))?;
        let mut command = Command::new(binary);
        command
            .arg("--config")
            .arg(&config)
            .args(["--listen", "127.0.0.1:0"])
            .env("CUSGAIL_TOKEN", &token)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped());
        let mut process = ChildProcess::spawn("replay", &mut command, None)?;
        let line = process.read_line(START_TIMEOUT).context("waiting for replay's `listening on` line")?;
        let address = line
            .trim()
            .strip_prefix("listening on ")
            .with_context(|| format!("replay printed {line:?} instead of `listening on ADDR`"))?
            .to_string();
        Ok(Self { process, address, service, token })
    }

    fn stop(mut self) -> Result<()> {
        let (status, killed) = self.process.stop(libc::SIGTERM, START_TIMEOUT);
        ensure!(!killed, "replay did not stop within {} s of SIGTERM and was killed", START_TIMEOUT.as_secs());
        ensure!(status.success(), "replay exited with {status}");
        Ok(())
    }
}

/// A producer process, started and waiting for its start signal.
struct Producer {
    process: ChildProcess,
    stdin: Option<ChildStdin>,
}

impl Producer {
    fn start(
        binary: &std::path::Path,
        replay: &ReplayProcess,
        transport: Transport,
        chunks: u64,
        chunk: u32,
        actor_id: u32,
    ) -> Result<Self> {
        let mut command = Command::new(binary);
        command
            .args([
                "bench",
                "transport-producer",
                "--transport",
                transport.to_possible_value().expect("no skipped variants").get_name(),
            ])
            .args(["--address", &replay.address, "--service", &replay.service])
            .args(["--chunks", &chunks.to_string(), "--chunk", &chunk.to_string(), "--actor-id", &actor_id.to_string()])
            .env("CUSGAIL_TOKEN", &replay.token)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped());
        let mut process = ChildProcess::spawn(format!("producer {actor_id}"), &mut command, None)?;
        let stdin = process.take_stdin();
        Ok(Self { process, stdin })
    }

    /// Waits until the producer has opened its stream.
    fn ready(&mut self) -> Result<()> {
        let name = self.process.name().to_string();
        let line = self.process.read_line(START_TIMEOUT).with_context(|| format!("waiting for {name} to be ready"))?;
        ensure!(line.trim() == "ready", "{name} printed {line:?} instead of `ready`");
        Ok(())
    }

    /// Tells the ready producer to start sending.
    fn go(&mut self) -> Result<()> {
        let stdin = self.stdin.as_mut().expect("piped stdin");
        writeln!(stdin, "go")
            .and_then(|()| stdin.flush())
            .with_context(|| format!("cannot start {}", self.process.name()))
    }

    /// The producer's exit status, if it has exited.
    fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.process.try_exited()
    }

    /// Reads the producer's report, then lets it exit (closes its input)
    /// and waits for it.
    fn finish(mut self) -> Result<ProducerReport> {
        let what = self.process.name().to_string();
        let line = self.process.read_line(START_TIMEOUT).with_context(|| format!("reading {what}'s report"))?;
        drop(self.stdin.take());
        let (status, killed) = self.process.wait_or_kill(START_TIMEOUT);
        ensure!(!killed && status.success(), "{what} exited with {status}");
        serde_json::from_str(&line).with_context(|| format!("{what} printed {line:?} instead of its report"))
    }
}

/// Resolves when the first producer exits: before the consumer has every
/// sample that is a failure (a producer stays until [`Producer::finish`]).
async fn first_exit(producers: &mut [Producer]) -> anyhow::Error {
    loop {
        for producer in producers.iter_mut() {
            if let Some(status) = producer.exited() {
                let name = producer.process.name();
                return anyhow!("{name} exited ({status}) before the consumer had every sample");
            }
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The producer process: one chunk, sent `args.chunks` times after the bench says go.
pub fn produce(args: &ProducerArgs) -> Result<()> {
    let chunk = realistic_chunk(args.chunk, args.actor_id)?;
    let header = StreamHeader { sender: args.actor_id, ..cusgail_dataset::stream_header(1, "rollout") };
    // Declared before the sink, so that it is dropped after it.
    let runtime;
    let mut sink: Box<dyn SampleSink> = match args.transport {
        Transport::Shm => Box::new(ShmSink::new(&args.service)?),
        Transport::Grpc => {
            runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
            Box::new(GrpcSink::connect(runtime.handle().clone(), &format!("http://{}", args.address), &args.token)?)
        }
    };
    sink.open(&header)?;
    let mut stdout = std::io::stdout().lock();
    writeln!(stdout, "ready")?;
    stdout.flush()?;
    let mut line = String::new();
    std::io::stdin().read_line(&mut line)?;
    ensure!(line.trim() == "go", "the bench went away before the start");
    let started = Instant::now();
    for _ in 0..args.chunks {
        sink.send(&chunk)?;
    }
    let sent = sink.finish()?;
    let seconds = started.elapsed().as_secs_f64();
    let report = ProducerReport { samples: sent.samples, bytes: args.chunks * payload_bytes(&chunk), seconds };
    writeln!(stdout, "{}", serde_json::to_string(&report)?)?;
    stdout.flush()?;
    // Shared memory has no acknowledgement, and iceoryx2 loses messages in
    // a publisher's grown memory if the publisher leaves before replay has
    // mapped it: stay until the bench has received everything and hangs up.
    std::io::stdin().read_line(&mut line)?;
    Ok(())
}

/// `n` samples as an actor would send them: the training segment's vehicles
/// observed step after step (one frame each), with their actions, style, CIL
/// command and ids, and the log-probability a Gaussian policy centred on zero
/// would give their actions.
fn realistic_chunk(n: u32, actor_id: u32) -> Result<TrajectoryChunk> {
    let scenario = Scenario::load("merge")?;
    let mut sim = Simulation::new(&scenario, actor_id.into());
    for _ in 0..(WARMUP_S / DT).round() as u64 {
        sim.step();
        sim.drain_departures().for_each(drop);
    }
    let n = n as usize;
    let mut c =
        TrajectoryChunk { samples: n as u32, observation: vec![0.0; n * OBSERVATION_LEN], ..Default::default() };
    let (sigma_a, sigma_y) = (1.0f32, 0.1f32);
    let mut filled = 0;
    let mut episode = 0u64;
    while filled < n {
        sim.step();
        episode += sim.drain_departures().count() as u64;
        ensure!(!sim.vehicles().is_empty(), "the training segment emptied while building samples");
        for (i, v) in sim.vehicles().iter().enumerate().take(n - filled) {
            observe(
                &sim,
                i,
                Terminal::default(),
                &mut c.observation[filled * OBSERVATION_LEN..(filled + 1) * OBSERVATION_LEN],
            );
            let (a, y) = (v.motion.acceleration as f32, v.motion.yaw_rate as f32);
            c.action.extend([a, y]);
            let z2 = (a / sigma_a).powi(2) + (y / sigma_y).powi(2);
            c.behaviour_log_prob.push(-0.5 * z2 - (sigma_a * sigma_y * std::f32::consts::TAU).ln());
            c.done.push(false);
            c.truncated.push(false);
            c.agent_id.push(v.id);
            c.episode_id.push(u64::from(actor_id) << 32 | episode);
            c.style.push(v.style as u32);
            c.command.push(sim.road().road_type(v.lane, v.motion.s) as u32);
            c.policy_version.push(POLICY_VERSION);
            c.actor_id.push(actor_id);
            filled += 1;
        }
    }
    Ok(c)
}

/// Bytes of a chunk's columns (what its samples weigh, whatever the wire).
fn payload_bytes(c: &TrajectoryChunk) -> u64 {
    let floats = c.observation.len() + c.action.len() + c.behaviour_log_prob.len() + c.reward.len();
    let flags = c.done.len() + c.truncated.len();
    let words = c.agent_id.len() + c.style.len() + c.command.len() + c.actor_id.len();
    let longs = c.episode_id.len() + c.policy_version.len();
    (4 * floats + flags + 4 * words + 8 * longs) as u64
}

type Client = ReplayClient<InterceptedService<Channel, Bearer>>;

/// A connection of its own to replay, with flow-control windows large
/// enough for several batches in flight.
async fn connect(replay: &ReplayProcess) -> Result<InterceptedService<Channel, Bearer>> {
    let address = &replay.address;
    let channel = Endpoint::from_shared(format!("http://{address}"))?
        .tcp_nodelay(true)
        .initial_stream_window_size(32 << 20)
        .initial_connection_window_size(64 << 20)
        .connect()
        .await
        .with_context(|| format!("cannot connect to replay at {address}"))?;
    let bearer = Bearer::new(&replay.token).map_err(anyhow::Error::msg)?;
    Ok(InterceptedService::new(channel, bearer))
}

async fn client(replay: &ReplayProcess) -> Result<Client> {
    Ok(ReplayClient::new(connect(replay).await?))
}

/// `Replay/Sample` with prost, decoding each batch from one contiguous
/// slice: tonic's own decoder reads from a segmented buffer through a call
/// per float, which made decoding the consumer's largest cost.
#[derive(Clone, Copy)]
struct SampleCodec;

impl Codec for SampleCodec {
    type Encode = SampleRequest;
    type Decode = SampleBatch;
    type Encoder = SampleCodec;
    type Decoder = SampleCodec;

    fn encoder(&mut self) -> Self {
        *self
    }

    fn decoder(&mut self) -> Self {
        *self
    }
}

impl Encoder for SampleCodec {
    type Item = SampleRequest;
    type Error = tonic::Status;

    fn encode(&mut self, request: SampleRequest, buf: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
        request.encode(buf).map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

impl Decoder for SampleCodec {
    type Item = SampleBatch;
    type Error = tonic::Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<SampleBatch>, tonic::Status> {
        let bytes = buf.copy_to_bytes(buf.remaining());
        SampleBatch::decode(bytes.as_ref()).map(Some).map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

/// Waits until replay has taken a producer's stream header: only then can
/// its tables be sampled.
async fn wait_for_layout(mut client: Client) -> Result<()> {
    let deadline = Instant::now() + START_TIMEOUT;
    while client.info(InfoRequest {}).await.context("Info")?.into_inner().layout.is_none() {
        ensure!(
            Instant::now() < deadline,
            "replay had no stream header from the producers within {} s",
            START_TIMEOUT.as_secs()
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    Ok(())
}

/// Sample requests that together take exactly `total` samples: the full
/// batches spread over `streams` streams, and the remainder as one more.
fn plan(total: u64, batch: u32, streams: usize) -> Vec<(u32, u32)> {
    let full = total / u64::from(batch);
    let mut requests: Vec<(u32, u32)> = (0..streams as u64)
        .map(|k| (batch, (full / streams as u64 + u64::from(k < full % streams as u64)) as u32))
        .filter(|&(_, batches)| batches > 0)
        .collect();
    let rest = (total % u64::from(batch)) as u32;
    if rest > 0 {
        requests.push((rest, 1));
    }
    requests
}

/// Opens the consumer's sample streams on the rollout table.
async fn open_streams(
    replay: &ReplayProcess,
    total: u64,
    batch: u32,
    streams: usize,
    timeout: Duration,
) -> Result<Vec<tonic::Streaming<SampleBatch>>> {
    let header = cusgail_dataset::stream_header(1, "rollout");
    let mut opened = Vec::new();
    for (batch_size, batches) in plan(total, batch, streams) {
        let request = SampleRequest {
            header: Some(header.clone()),
            batch_size,
            batches,
            timeout_ms: u32::try_from(timeout.as_millis()).unwrap_or(u32::MAX),
            policy_version: POLICY_VERSION,
        };
        let mut grpc = tonic::client::Grpc::new(connect(replay).await?).max_decoding_message_size(usize::MAX);
        grpc.ready().await.context("connecting a sample stream")?;
        let path = PathAndQuery::from_static("/cusgail.v1.Replay/Sample");
        opened.push(
            grpc.server_streaming(tonic::Request::new(request), path, SampleCodec)
                .await
                .context("opening a sample stream")?
                .into_inner(),
        );
    }
    Ok(opened)
}

/// Reads every stream to its end, in parallel; returns the samples received
/// and when the last batch arrived. Dropped early (a timeout, a failed
/// producer), it cancels the reads, which closes the streams, so that
/// replay can stop.
async fn drain(streams: Vec<tonic::Streaming<SampleBatch>>) -> Result<(u64, Instant)> {
    let mut reads = tokio::task::JoinSet::new();
    for mut stream in streams {
        reads.spawn(async move {
            let (mut samples, mut last) = (0u64, Instant::now());
            while let Some(batch) = stream.message().await.context("sampling the rollout table")? {
                samples += u64::from(batch.samples.map_or(0, |s| s.samples));
                last = Instant::now();
            }
            Ok::<_, anyhow::Error>((samples, last))
        });
    }
    let (mut samples, mut last) = (0, Instant::now());
    while let Some(read) = reads.join_next().await {
        let (n, at) = read??;
        samples += n;
        last = last.max(at);
    }
    Ok((samples, last))
}

/// The UTC date of a Unix time, YYYY-MM-DD (Hinnant's civil-from-days).
fn utc_date(unix_s: u64) -> String {
    let z = (unix_s / 86_400) as i64 + 719_468;
    let (era, doe) = (z / 146_097, z % 146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates_are_utc_calendar_days() {
        assert_eq!(utc_date(0), "1970-01-01");
        assert_eq!(utc_date(951_782_400), "2000-02-29");
        assert_eq!(utc_date(1_709_164_800 + 86_399), "2024-02-29");
        assert_eq!(utc_date(1_735_689_600), "2025-01-01");
    }

    #[test]
    fn producers_send_one_finite_value_per_sample_in_every_column() {
        let c = realistic_chunk(300, 7).unwrap();
        assert_eq!((c.samples, c.observation.len(), c.action.len()), (300, 300 * OBSERVATION_LEN, 600));
        let per_sample =
            [c.behaviour_log_prob.len(), c.done.len(), c.truncated.len(), c.agent_id.len(), c.episode_id.len()];
        let more = [c.style.len(), c.command.len(), c.policy_version.len(), c.actor_id.len()];
        assert!(per_sample.iter().chain(&more).all(|&n| n == 300) && c.reward.is_empty(), "{per_sample:?} {more:?}");
        assert!(c.observation.iter().chain(&c.action).chain(&c.behaviour_log_prob).all(|v| v.is_finite()));
        assert_eq!(payload_bytes(&c), 300 * (4 * (OBSERVATION_LEN as u64 + 3) + 2 + 4 * 4 + 8 * 2));
    }

    #[test]
    fn the_sample_requests_take_exactly_what_was_sent() {
        for (total, batch, streams) in [(16_384, 8192, 2), (20_000, 8192, 2), (5_000, 8192, 3), (8192 * 7, 8192, 3)] {
            let requests = plan(total, batch, streams);
            let taken: u64 = requests.iter().map(|&(size, batches)| u64::from(size) * u64::from(batches)).sum();
            assert_eq!(taken, total, "{requests:?}");
            assert!(
                requests.iter().all(|&(size, batches)| size > 0 && batches > 0),
                "0 batches would mean an endless stream"
            );
        }
    }
}
