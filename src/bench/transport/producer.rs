//! The producer side of the transport bench: the producer processes (what an
//! actor sends, again and again) and their handles in the bench.

use super::consumer::ReplayProcess;
use super::worker::{self, Worker};
use super::{POLICY_VERSION, Transport, WARMUP_S};
use anyhow::{Result, anyhow, ensure};
use clap::Args;
use cusgail_actor::{GrpcSink, SampleSink, ShmSink};
use cusgail_proto::cusgail::v1::{StreamHeader, TrajectoryChunk};
use cusgail_sim::observation::{OBSERVATION_LEN, Terminal, observe};
use cusgail_sim::scenario::Scenario;
use cusgail_sim::traffic::{DT, Simulation};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::time::{Duration, Instant};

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
pub(super) struct ProducerReport {
    pub(super) samples: u64,
    /// Bytes of the samples' columns.
    pub(super) bytes: u64,
    /// From the start signal until the sink finished.
    pub(super) seconds: f64,
}

/// Starts a producer process; it waits for its start signal.
pub(super) fn start_producer(
    binary: &std::path::Path,
    replay: &ReplayProcess,
    transport: Transport,
    chunks: u64,
    chunk: u32,
    actor_id: u32,
) -> Result<Worker> {
    let mut command = worker::command(binary, "transport-producer", transport, replay);
    command.args(["--chunks", &chunks.to_string(), "--chunk", &chunk.to_string(), "--actor-id", &actor_id.to_string()]);
    Worker::spawn(format!("producer {actor_id}"), command, replay)
}

/// Resolves when the first worker of `groups` exits: before the consumer
/// has every sample that is a failure (every worker stays until its report
/// is read).
pub(super) async fn first_exit(groups: &mut [&mut Vec<Worker>]) -> anyhow::Error {
    loop {
        for worker in groups.iter_mut().flat_map(|group| group.iter_mut()) {
            if let Some(status) = worker.exited() {
                return anyhow!("{} exited ({status}) before the consumer had every sample", worker.name());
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
            Box::new(GrpcSink::connect(
                runtime.handle().clone(),
                &format!("http://{}", args.address),
                &args.token,
                None,
            )?)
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
pub(super) fn realistic_chunk(n: u32, actor_id: u32) -> Result<TrajectoryChunk> {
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
