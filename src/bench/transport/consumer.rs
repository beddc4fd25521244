//! The replay side of the transport bench: the `cusgail-replay` it starts
//! and the consumer that takes every sample back out, as a learner would.

use super::{POLICY_VERSION, START_TIMEOUT, TABLE_SAMPLES};
use crate::process::{ChildProcess, random_token};
use anyhow::{Context, Result, ensure};
use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::{InfoRequest, SampleBatch, SampleRequest, replay_client::ReplayClient};
use cusgail_proto::sample_codec::SampleClientCodec;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tonic::codegen::http::uri::PathAndQuery;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

/// A `cusgail-replay` serving on loopback, with shared-memory ingest and a
/// token of its own.
pub(super) struct ReplayProcess {
    process: ChildProcess,
    pub(super) address: String,
    pub(super) service: String,
    pub(super) token: String,
    /// Replay's `max_message_bytes`.
    pub(super) max_message_bytes: usize,
}

impl ReplayProcess {
    /// Starts replay for a run of `samples`. Its rollout table holds them
    /// all, up to [`TABLE_SAMPLES`]; beyond, inserts wait while the table is
    /// full of unserved samples — a samples-per-insert ratio of 1 with the
    /// whole table as slack, which never binds while the consumer keeps up,
    /// and keeps replay's memory bounded however long the run.
    /// Its `max_message_bytes` is 4 MiB, or 1 KiB per sample of a chunk
    /// where that is more (a sample takes less), so the flooders' oversized
    /// message is a few MB.
    pub(super) fn start(binary: &std::path::Path, samples: u64, chunk: u32) -> Result<Self> {
        let token = random_token()?;
        let service = format!("cusgail/bench/transport/{}-{token}", std::process::id());
        let dir = tempfile::tempdir().context("cannot create a temporary directory for replay's configuration")?;
        let config = dir.path().join("replay.toml");
        // At least 2: with the ratio, 1 sample could never be served.
        let capacity = samples.clamp(2, TABLE_SAMPLES);
        let max_message_bytes = (4 << 20).max(chunk as usize * 1024);
        let toml = format!(
            "max_message_bytes = {max_message_bytes}\n\n[rollout]\ncapacity = {capacity}\nsamples_per_insert = 1.0\nmin_size = 1\nerror_buffer = {}\n\n[shm]\nenabled = true\nservice = \"{service}\"\n",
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
        Ok(Self { process, address, service, token, max_message_bytes })
    }

    /// CPU seconds replay has used so far (0 where unreadable).
    pub(super) fn cpu_seconds(&self) -> f64 {
        self.process.cpu_seconds().unwrap_or(0.0)
    }

    pub(super) fn stop(mut self) -> Result<()> {
        let (status, killed) = self.process.stop(libc::SIGTERM, START_TIMEOUT);
        ensure!(!killed, "replay did not stop within {} s of SIGTERM and was killed", START_TIMEOUT.as_secs());
        ensure!(status.success(), "replay exited with {status}");
        Ok(())
    }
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

pub(super) async fn client(replay: &ReplayProcess) -> Result<Client> {
    Ok(ReplayClient::new(connect(replay).await?))
}

/// Waits until replay has taken a producer's stream header: only then can
/// its tables be sampled.
pub(super) async fn wait_for_layout(mut client: Client) -> Result<()> {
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
pub(super) async fn open_streams(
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
            synthesized_share: None,
        };
        let mut grpc = tonic::client::Grpc::new(connect(replay).await?).max_decoding_message_size(usize::MAX);
        grpc.ready().await.context("connecting a sample stream")?;
        let path = PathAndQuery::from_static("/cusgail.v1.Replay/Sample");
        opened.push(
            grpc.server_streaming(tonic::Request::new(request), path, SampleClientCodec)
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
pub(super) async fn drain(streams: Vec<tonic::Streaming<SampleBatch>>) -> Result<(u64, Instant)> {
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

#[cfg(test)]
mod tests {
    use super::*;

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
