//! Faults injected at random moments: the real binaries on 127.0.0.1
//! (`cusgail-replay` with an expert data set and periodic checkpoints,
//! `cusgail-learner serve` training a small PS-GAIL, two gRPC actors) and a
//! seeded schedule that kills one process with SIGKILL, five kinds of fault
//! in all: an actor, replay, replay while it writes a checkpoint it was just
//! asked for, the learner, the learner while it writes a checkpoint. Each
//! killed process is started again with the command line it had, on its
//! address — what compose's restart policy does (local mode instead ends its
//! run with the child's report: `tests/local.rs`).
//!
//! After every fault, the invariants of RELIABILITY.md:
//! - the policy versions a weights watcher sees never go back, across the
//!   learner's restarts too;
//! - a restarted learner resumes no more than its checkpoint period behind
//!   the iteration it had reached;
//! - the experiment's metrics stream delivers again, from a later iteration
//!   than the one at the fault (training goes on);
//! - nothing is half-written under a final name: the published weights
//!   decode, every replay checkpoint reads back whole, and after the final
//!   clean stop no temporary is left.
//!
//! `CUSGAIL_FAULTS` (default 5: each kind once) and `CUSGAIL_FAULT_SEED`
//! (default 1) set the schedule; RELIABILITY.md reports a long run.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::{
    ExperimentRef, ExperimentState, PolicyWeights, WeightsRequest, control_client::ControlClient,
    weights_client::WeightsClient,
};
use prost::Message;
use rand_xoshiro::Xoshiro256PlusPlus;
use rand_xoshiro::rand_core::{RngCore, SeedableRng};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

const TOKEN: &str = "fault-injection-token";
const EXPERIMENT: &str = "chaos";
/// The learner's checkpoint period, in iterations.
const CHECKPOINT_EVERY: u64 = 2;
/// How long recovery from one fault may take on two busy cores.
const RECOVERY: Duration = Duration::from_secs(180);

type Control = ControlClient<InterceptedService<Channel, Bearer>>;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Fault {
    Actor,
    Replay,
    ReplayMidCheckpoint,
    Learner,
    LearnerMidCheckpoint,
}

const ALL_FAULTS: [Fault; 5] =
    [Fault::Actor, Fault::Replay, Fault::ReplayMidCheckpoint, Fault::Learner, Fault::LearnerMidCheckpoint];

/// `faults` faults: every kind once per five, in a seeded random order.
fn schedule(rng: &mut Xoshiro256PlusPlus, faults: usize) -> Vec<Fault> {
    let mut order = Vec::with_capacity(faults);
    while order.len() < faults {
        let mut round = ALL_FAULTS.to_vec();
        for i in (1..round.len()).rev() {
            round.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
        }
        order.extend(round);
    }
    order.truncate(faults);
    order
}

fn uniform_ms(rng: &mut Xoshiro256PlusPlus, low: u64, high: u64) -> Duration {
    Duration::from_millis(low + rng.next_u64() % (high - low + 1))
}

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().map_or(default, |v| v.parse().unwrap_or_else(|_| panic!("{name}={v}: not a number")))
}

/// A process the schedule may kill, and how to start it again on the
/// address it first listened on.
struct Restartable {
    binary: PathBuf,
    args: Vec<String>,
    address: String,
    service: Option<common::Service>,
}

impl Restartable {
    fn start(binary: PathBuf, args: Vec<String>) -> Self {
        let argv: Vec<&str> = args.iter().map(String::as_str).collect();
        let service = common::start(binary.clone(), &argv, TOKEN);
        Self { binary, args, address: service.address.clone(), service: Some(service) }
    }

    fn kill(&mut self) {
        let mut service = self.service.take().expect("running");
        service.child.kill().unwrap();
        service.child.wait().unwrap();
    }

    fn restart(&mut self) {
        let argv: Vec<&str> = self.args.iter().map(String::as_str).collect();
        self.service = Some(common::start_at(self.binary.clone(), &argv, TOKEN, &self.address));
    }
}

/// An actor for the learner and replay at these addresses (host:port),
/// killed when dropped (a failing test leaves no process behind).
fn actor(learner: &str, replay: &str, data: &Path, id: u32) -> common::Service {
    let child = common::grpc_actor(&format!("http://{learner}"), &format!("http://{replay}"), data, id, TOKEN);
    common::Service { child, address: String::new() }
}

async fn connect(address: &str) -> Option<Channel> {
    let endpoint = Endpoint::from_shared(format!("http://{address}")).unwrap();
    endpoint.connect_timeout(Duration::from_secs(2)).connect().await.ok()
}

/// Watches the learner's weights for the whole run, reconnecting whenever
/// the learner is gone, and records every version in the order seen.
fn watch_versions(address: String) -> (Arc<Mutex<Vec<u64>>>, tokio::task::JoinHandle<()>) {
    let seen = Arc::new(Mutex::new(Vec::new()));
    let record = seen.clone();
    let task = tokio::spawn(async move {
        loop {
            if let Some(channel) = connect(&address).await {
                let mut client = WeightsClient::with_interceptor(channel, Bearer::new(TOKEN).unwrap());
                if let Ok(stream) = client.watch(WeightsRequest { after_version: 0 }).await {
                    let mut stream = stream.into_inner();
                    while let Ok(Some(weights)) = stream.message().await {
                        record.lock().unwrap().push(weights.version);
                    }
                }
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    });
    (seen, task)
}

/// The experiment's iteration, once the learner at `address` answers.
async fn iteration(address: &str) -> Option<u64> {
    let mut control = ControlClient::with_interceptor(connect(address).await?, Bearer::new(TOKEN).unwrap());
    let status = control.get_status(ExperimentRef { id: EXPERIMENT.into() }).await.ok()?.into_inner();
    assert_ne!(status.state, ExperimentState::Failed as i32, "the experiment failed: {}", status.error);
    Some(status.iteration)
}

async fn control(address: &str) -> Control {
    let start = Instant::now();
    loop {
        if let Some(channel) = connect(address).await {
            return ControlClient::with_interceptor(channel, Bearer::new(TOKEN).unwrap());
        }
        assert!(start.elapsed() < RECOVERY, "the learner at {address} does not answer");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// The first metrics update past iteration `after`, from whichever learner
/// serves `address`; panics after [`RECOVERY`].
async fn metrics_after(address: &str, after: u64) -> u64 {
    let start = Instant::now();
    loop {
        assert!(start.elapsed() < RECOVERY, "no metrics past iteration {after} within {RECOVERY:?}");
        let mut control = control(address).await;
        if let Ok(stream) = control.stream_metrics(ExperimentRef { id: EXPERIMENT.into() }).await {
            let mut stream = stream.into_inner();
            let left = RECOVERY.saturating_sub(start.elapsed());
            while let Ok(Ok(Some(update))) = tokio::time::timeout(left, stream.message()).await {
                if update.iteration > after {
                    return update.iteration;
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Nothing half-written under a final name: the weights file decodes.
fn check_weights(weights: &Path) {
    if let Ok(bytes) = std::fs::read(weights) {
        PolicyWeights::decode(&*bytes).unwrap_or_else(|e| panic!("{}: {e}", weights.display()));
    }
}

/// Nothing half-written under a final name: every replay checkpoint reads
/// back whole. Only while replay is down: a running one removes old ones.
fn check_replay_checkpoints(dir: &Path) {
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with("replay-") && name.ends_with(".mcap") {
            cusgail_replay::checkpoint::read(&entry.path()).unwrap_or_else(|e| panic!("{e}"));
        }
    }
}

/// Temporaries (`.<name>.<pid>.<n>.tmp`) anywhere under `dir`.
fn temporaries(dir: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        if path.is_dir() {
            found.extend(temporaries(&path));
        } else if path.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with('.') && n.ends_with(".tmp")) {
            found.push(path);
        }
    }
    found
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn random_kill_9_of_any_process_is_recovered_and_the_invariants_hold() {
    let seed: u64 = env_or("CUSGAIL_FAULT_SEED", 1);
    let faults: usize = env_or("CUSGAIL_FAULTS", ALL_FAULTS.len());
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let plan = schedule(&mut rng, faults);
    eprintln!("fault schedule (CUSGAIL_FAULT_SEED={seed}): {plan:?}");

    let dir = tempfile::tempdir().unwrap();
    let train = dir.path().join("train.mcap");
    let generated = Command::new(common::binary("cusgail"))
        .args(["data", "generate", "--scenario", "merge", "--minutes", "1", "--seed", "3", "--warmup-s", "60"])
        .args(["--no-scene", "--out"])
        .arg(&train)
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(generated.success(), "generating the expert data");
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    // Replay as local mode runs it, checkpointing every 2 s.
    let replay_config = "checkpoint_every_s = 2.0\n[expert]\nhistory_frames = 2\n\
        [rollout]\nmax_policy_lag = 2\nsamples_per_insert = 1.0\nmin_size = 256\nerror_buffer = 256.0\n";
    std::fs::write(path("replay.toml"), replay_config).unwrap();
    let experiment = format!(
        "name = \"{EXPERIMENT}\"\nalgorithm = \"ps-gail\"\niterations = 0\nbc_warm_start_iterations = 3\n\
         checkpoint_every_iterations = {CHECKPOINT_EVERY}\n{}",
        common::SMALL_PS_GAIL_TABLES
    );
    std::fs::write(path("chaos.toml"), experiment).unwrap();
    let replay_checkpoints = dir.path().join("replay-checkpoints");
    let replay_args = ["--expert", &path("train.mcap"), "--config", &path("replay.toml"), "--checkpoint-dir"]
        .into_iter()
        .map(String::from)
        .chain([replay_checkpoints.to_str().unwrap().to_string()])
        .collect();
    let mut replay = Restartable::start(common::binary("cusgail-replay"), replay_args);
    let learner_args = ["serve", "--replay", &format!("http://{}", replay.address)]
        .into_iter()
        .chain(["--out", &path("out"), "--experiment", &path("chaos.toml")])
        .map(String::from)
        .collect();
    let mut learner = Restartable::start(common::binary("cusgail-learner"), learner_args);
    let (replay_address, learner_address) = (replay.address.clone(), learner.address.clone());
    let mut actors: Vec<common::Service> =
        (1..=2).map(|id| actor(&learner_address, &replay_address, &train, id)).collect();
    let (versions, watcher) = watch_versions(learner_address.clone());
    let experiment_dir = dir.path().join("out").join(EXPERIMENT);
    let (weights, learner_checkpoint_dir) =
        (experiment_dir.join("weights-latest.pb"), experiment_dir.join("checkpoints"));

    metrics_after(&learner_address, CHECKPOINT_EVERY).await;
    for (k, &fault) in plan.iter().enumerate() {
        tokio::time::sleep(uniform_ms(&mut rng, 500, 6_000)).await;
        let at = iteration(&learner_address).await.expect("the learner serves between faults");
        match fault {
            Fault::Actor => {
                let which = (rng.next_u64() % actors.len() as u64) as usize;
                actors[which].child.kill().unwrap();
                actors[which].child.wait().unwrap();
                actors[which] = actor(&learner_address, &replay_address, &train, which as u32 + 1);
            }
            Fault::Replay | Fault::ReplayMidCheckpoint => {
                if fault == Fault::ReplayMidCheckpoint {
                    let channel = connect(&replay_address).await.expect("replay serves");
                    let mut client = cusgail_proto::cusgail::v1::replay_client::ReplayClient::with_interceptor(
                        channel,
                        Bearer::new(TOKEN).unwrap(),
                    );
                    tokio::spawn(
                        async move { client.checkpoint(cusgail_proto::cusgail::v1::CheckpointRequest {}).await },
                    );
                    tokio::time::sleep(uniform_ms(&mut rng, 0, 30)).await;
                }
                replay.kill();
                check_replay_checkpoints(&replay_checkpoints);
                replay.restart();
            }
            Fault::Learner | Fault::LearnerMidCheckpoint => {
                if fault == Fault::LearnerMidCheckpoint {
                    let mut control = control(&learner_address).await;
                    tokio::spawn(async move { control.checkpoint_now(ExperimentRef { id: EXPERIMENT.into() }).await });
                    tokio::time::sleep(uniform_ms(&mut rng, 0, 50)).await;
                }
                learner.kill();
                check_weights(&weights);
                // It resumes from its newest complete checkpoint, at most a
                // period behind; the iterations it reports follow it.
                let resumed = common::newest_learner_checkpoint(&learner_checkpoint_dir).unwrap_or(0);
                assert!(
                    resumed + CHECKPOINT_EVERY >= at,
                    "fault {k} ({fault:?}): newest checkpoint {resumed}, had reached {at}"
                );
                learner.restart();
                let first = metrics_after(&learner_address, 0).await;
                assert!(first > resumed, "fault {k} ({fault:?}): reports iteration {first}, resumed at {resumed}");
            }
        }
        // Training goes on: past the iteration of the fault.
        let reached = metrics_after(&learner_address, at).await;
        let seen = versions.lock().unwrap().clone();
        assert!(seen.windows(2).all(|w| w[0] <= w[1]), "fault {k} ({fault:?}): versions went back: {seen:?}");
        eprintln!("fault {k} ({fault:?}) at iteration {at}: recovered, iteration {reached}, version {:?}", seen.last());
    }

    // Training went on through every fault, and the versions grew with it.
    let seen = versions.lock().unwrap().clone();
    assert!(seen.last().copied().unwrap_or(0) > plan.len() as u64, "{seen:?}");
    watcher.abort();
    // A clean stop leaves no temporary behind, and every file reads.
    for mut actor in actors {
        assert_eq!(
            common::terminate(&mut actor.child, Duration::from_secs(60)).code(),
            Some(0),
            "an actor's exit on SIGTERM"
        );
    }
    let mut learner = learner.service.take().unwrap();
    assert_eq!(
        common::terminate(&mut learner.child, Duration::from_secs(60)).code(),
        Some(0),
        "the learner's exit on SIGTERM"
    );
    let mut replay = replay.service.take().unwrap();
    assert_eq!(
        common::terminate(&mut replay.child, Duration::from_secs(60)).code(),
        Some(0),
        "replay's exit on SIGTERM"
    );
    check_weights(&weights);
    check_replay_checkpoints(&replay_checkpoints);
    assert_eq!(temporaries(dir.path()), Vec::<PathBuf>::new(), "temporaries left");
}
