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
//! every batch as a learner does (`cusgail_proto::sample_codec`).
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
//!
//! After the runs, each codec on the way is timed alone on one thread
//! ([`codecs`]): shared memory's encode and decode, and a sample batch's
//! encode and decode by prost and by `cusgail_proto::sample_codec`.
//!
//! With `--flooders K`, each transport runs a second time on a fresh replay
//! with K flooder processes beside the producers, sending replay only
//! messages it must refuse (a wrong layout, corrupt bytes, oversized; see
//! [`flooder`]) at `--flood-rate` messages/s each, from the start signal
//! until the consumer has every valid sample. The table then shows both
//! runs and what the flood took from the valid producers; the bench fails
//! unless replay refused and counted every flood message and stored only
//! the valid samples.

use anyhow::{Context, Result, anyhow, ensure};
use clap::{Args, ValueEnum};
use cusgail_proto::cusgail::v1::{InfoRequest, InfoResponse};
use cusgail_sim::observation::OBSERVATION_LEN;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

mod codecs;
mod consumer;
mod flooder;
mod producer;
mod worker;

use consumer::{ReplayProcess, client, drain, open_streams, wait_for_layout};
pub use flooder::{FlooderArgs, flood};
use flooder::{FlooderReport, start_flooder};
pub use producer::{ProducerArgs, produce};
use producer::{ProducerReport, first_exit, start_producer};
use worker::Worker;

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
    /// Also run each transport with this many flooder processes sending
    /// only messages replay must refuse.
    #[arg(long, default_value_t = 0)]
    flooders: usize,
    /// Flood messages per second of each flooder (0: as fast as it can).
    #[arg(long, default_value_t = 1000.0)]
    flood_rate: f64,
    /// gRPC flooders open a new connection for every flood message, as a
    /// client trying to escape replay's back-off would.
    #[arg(long)]
    flood_reconnect: bool,
    /// Runs of each transport (alone, then flooded with `--flooders`),
    /// taken in turn, so that the machine's drift falls on both alike.
    #[arg(long, default_value_t = 1)]
    rounds: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Report {
    /// UTC, YYYY-MM-DD.
    date: String,
    producers: usize,
    chunk_samples: u32,
    batch_samples: u32,
    consumer_streams: usize,
    flood_rate: f64,
    /// gRPC flooders opened a connection per message.
    flood_reconnect: bool,
    observation_len: usize,
    /// Bytes of one sample's columns as an actor sends them.
    sample_bytes: f64,
    runs: Vec<Run>,
    /// Each codec alone on one thread, samples/s.
    codecs: codecs::CodecSpeeds,
}

#[derive(Serialize)]
struct Run {
    transport: Transport,
    /// Which of the `--rounds` this run belongs to, from 0.
    round: usize,
    samples: u64,
    seconds: f64,
    samples_per_s: f64,
    mb_per_s: f64,
    producer_samples_per_s: f64,
    /// Seconds from the slowest producer's finish to the last batch.
    consumer_tail_s: f64,
    flooders: usize,
    /// Flood messages sent, each refused and counted by replay.
    flood_messages: u64,
    flood_messages_per_s: f64,
    /// CPU seconds replay used from the start signal to the last batch.
    replay_cpu_s: f64,
    /// CPU seconds the flooders used, all together.
    flooders_cpu_s: f64,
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
    ensure!(args.rounds >= 1, "--rounds must be at least 1");
    ensure!(args.flood_rate >= 0.0 && args.flood_rate.is_finite(), "--flood-rate must be 0 or more");
    let binaries = Binaries::find()?;
    let runtime = tokio::runtime::Runtime::new().context("cannot start the consumer's tokio runtime")?;
    let mut runs = Vec::new();
    let mut sample_bytes = 0.0;
    let floods = if args.flooders > 0 { vec![0, args.flooders] } else { vec![0] };
    for (transport, per_producer) in [(Transport::Shm, args.shm_samples), (Transport::Grpc, args.grpc_samples)] {
        for round in 0..args.rounds {
            for &flooders in &floods {
                let chunks = per_producer.div_ceil(args.chunk.into());
                let (run, bytes) = measure(&runtime, &binaries, args, transport, chunks, flooders, round)
                    .with_context(|| format!("{} run with {flooders} flooders", name(transport)))?;
                runs.push(run);
                sample_bytes = bytes;
            }
        }
    }
    let report = Report {
        date: utc_date(SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs())),
        producers: args.producers,
        chunk_samples: args.chunk,
        batch_samples: args.batch,
        consumer_streams: args.streams,
        flood_rate: args.flood_rate,
        flood_reconnect: args.flood_reconnect,
        observation_len: OBSERVATION_LEN,
        sample_bytes,
        runs,
        codecs: codecs::measure(args.chunk, args.batch)?,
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
        "{:<10}{:>10}{:>12}{:>14}{:>10}{:>18}{:>14}{:>10}{:>16}",
        "transport",
        "producers",
        "samples",
        "samples/s",
        "MB/s",
        "producers' send/s",
        "consumer tail",
        "flooders",
        "refused/s"
    );
    for run in &r.runs {
        println!(
            "{:<10}{:>10}{:>12}{:>14.0}{:>10.1}{:>18.0}{:>13.2}s{:>10}{:>16.0}",
            name(run.transport),
            r.producers,
            run.samples,
            run.samples_per_s,
            run.mb_per_s,
            run.producer_samples_per_s,
            run.consumer_tail_s,
            run.flooders,
            run.flood_messages_per_s
        );
    }
    let c = &r.codecs;
    println!(
        "each codec alone on one thread, samples/s: shared memory encode {:.0} / decode {:.0} (chunks of {}); \
         SampleBatch (batches of {}) encode {:.0} / decode {:.0} (prost {:.0} / {:.0})",
        c.shm_encode,
        c.shm_decode,
        r.chunk_samples,
        r.batch_samples,
        c.batch_encode,
        c.batch_decode,
        c.prost_batch_encode,
        c.prost_batch_decode
    );
    for flooded in r.runs.iter().filter(|run| run.flooders > 0) {
        let Some(alone) = r
            .runs
            .iter()
            .find(|run| run.transport == flooded.transport && run.round == flooded.round && run.flooders == 0)
        else {
            continue;
        };
        print!("round {}: ", flooded.round + 1);
        println!(
            "{} under a flood of {} × {} messages/s{} (all refused and counted): valid samples/s {:+.1} %, producers' send/s {:+.1} %; \
             CPU per second of the run: replay {:.2} (alone {:.2}), the flooders {:.2}",
            name(flooded.transport),
            flooded.flooders,
            r.flood_rate,
            if r.flood_reconnect && flooded.transport == Transport::Grpc { ", a connection each" } else { "" },
            100.0 * (flooded.samples_per_s / alone.samples_per_s - 1.0),
            100.0 * (flooded.producer_samples_per_s / alone.producer_samples_per_s - 1.0),
            flooded.replay_cpu_s / flooded.seconds,
            alone.replay_cpu_s / alone.seconds,
            flooded.flooders_cpu_s / flooded.seconds
        );
    }
    if r.runs.iter().any(|run| run.round > 0) {
        for transport in [Transport::Shm, Transport::Grpc] {
            let median_of = |flooded: bool| {
                median(
                    r.runs
                        .iter()
                        .filter(|run| run.transport == transport && (run.flooders > 0) == flooded)
                        .map(|run| run.samples_per_s),
                )
            };
            let (alone, flooded) = (median_of(false), median_of(true));
            print!("{}: median samples/s alone {alone:.0}", name(transport));
            if flooded.is_nan() {
                println!();
            } else {
                println!(", flooded {flooded:.0} ({:+.1} %)", 100.0 * (flooded / alone - 1.0));
            }
        }
    }
}

/// The median of `values` (the mean of the middle two for an even count);
/// NaN for none.
fn median(values: impl Iterator<Item = f64>) -> f64 {
    let mut values: Vec<f64> = values.collect();
    values.sort_by(f64::total_cmp);
    match values.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => values[n / 2],
        n => (values[n / 2 - 1] + values[n / 2]) / 2.0,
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
    flooders: usize,
    round: usize,
) -> Result<(Run, f64)> {
    let total = args.producers as u64 * chunks * u64::from(args.chunk);
    eprintln!(
        "{}: {} producers × {} samples, {flooders} flooders",
        name(transport),
        args.producers,
        chunks * u64::from(args.chunk)
    );
    let replay = ReplayProcess::start(&binaries.replay, total, args.chunk)?;
    let mut producers = Vec::with_capacity(args.producers);
    for k in 0..args.producers {
        producers.push(start_producer(&binaries.cusgail, &replay, transport, chunks, args.chunk, k as u32 + 1)?);
    }
    for producer in &mut producers {
        producer.ready()?;
    }
    let mut flood = Vec::with_capacity(flooders);
    for k in 0..flooders {
        let id = (args.producers + k) as u32 + 1;
        flood.push(start_flooder(&binaries.cusgail, &replay, transport, args.flood_rate, args.flood_reconnect, id)?);
    }
    for flooder in &mut flood {
        flooder.ready()?;
    }
    let timeout = Duration::from_secs(args.timeout_s);
    let consumed = runtime.block_on(async {
        wait_for_layout(client(&replay).await?).await?;
        let streams = open_streams(&replay, total, args.batch, args.streams, timeout).await?;
        let started = (Instant::now(), replay.cpu_seconds());
        for producer in &mut producers {
            producer.tell("go")?;
        }
        for flooder in &mut flood {
            flooder.tell("go")?;
        }
        let mut workers = [&mut producers, &mut flood];
        let received = tokio::select! {
            received = tokio::time::timeout(timeout, drain(streams)) => received
                .map_err(|_| anyhow!("the consumer had not received every sample within {} s (--timeout-s)", args.timeout_s))??,
            failed = first_exit(&mut workers) => return Err(failed),
        };
        Ok::<_, anyhow::Error>((started, received))
    });
    let ((started, replay_cpu_at_start), (received, last_batch)) = consumed?;
    let replay_cpu_s = replay.cpu_seconds() - replay_cpu_at_start;
    let flooders_cpu_s: f64 = flood.iter().map(Worker::cpu_seconds).sum();
    ensure!(received == total, "the consumer received {received} samples, the producers were to send {total}");
    let mut sent = ProducerReport { samples: 0, bytes: 0, seconds: 0.0 };
    for producer in producers {
        let report: ProducerReport = producer.report()?;
        sent.samples += report.samples;
        sent.bytes += report.bytes;
        sent.seconds = sent.seconds.max(report.seconds);
    }
    ensure!(sent.samples == total, "the producers sent {} samples, {total} were planned", sent.samples);
    let (mut flood_messages, mut flood_seconds) = (0u64, 0f64);
    for mut flooder in flood {
        let name = flooder.name().to_string();
        flooder.tell("stop")?;
        let report: FlooderReport = flooder.report()?;
        ensure!(report.accepted == 0, "replay accepted {} of {name}'s flood messages", report.accepted);
        flood_messages += report.messages;
        flood_seconds = flood_seconds.max(report.seconds);
    }
    let info = runtime.block_on(refusals_counted(&replay, flood_messages))?;
    check_info(&info, total, flood_messages)?;
    replay.stop()?;
    let seconds = last_batch.duration_since(started).as_secs_f64();
    let sample_bytes = sent.bytes as f64 / sent.samples as f64;
    let samples_per_s = total as f64 / seconds;
    let run = Run {
        round,
        transport,
        samples: total,
        seconds,
        samples_per_s,
        mb_per_s: samples_per_s * sample_bytes / 1e6,
        producer_samples_per_s: total as f64 / sent.seconds,
        consumer_tail_s: (seconds - sent.seconds).max(0.0),
        flooders,
        flood_messages,
        flood_messages_per_s: if flood_seconds > 0.0 { flood_messages as f64 / flood_seconds } else { 0.0 },
        replay_cpu_s,
        flooders_cpu_s,
    };
    eprintln!("{}: {total} samples in {seconds:.2} s", name(transport));
    Ok((run, sample_bytes))
}

/// Replay's Info once it has counted `flood` refusals (shared memory has no
/// acknowledgement: the last flood messages may still be queued when the
/// flooders stop), or after [`START_TIMEOUT`] whatever it counted.
async fn refusals_counted(replay: &ReplayProcess, flood: u64) -> Result<InfoResponse> {
    let mut client = client(replay).await?;
    let deadline = Instant::now() + START_TIMEOUT;
    loop {
        let info = client.info(InfoRequest {}).await.context("Info")?.into_inner();
        if info.refused >= flood || Instant::now() > deadline {
            return Ok(info);
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Replay stored and served every valid sample and refused exactly the
/// `flood` messages.
fn check_info(info: &InfoResponse, total: u64, flood: u64) -> Result<()> {
    ensure!(info.refused == flood, "replay refused {} messages; {flood} flood messages were sent", info.refused);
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
    fn medians_of_odd_and_even_counts() {
        assert_eq!(median([3.0, 1.0, 2.0].into_iter()), 2.0);
        assert_eq!(median([4.0, 1.0, 3.0, 2.0].into_iter()), 2.5);
        assert!(median(std::iter::empty()).is_nan());
    }
}
