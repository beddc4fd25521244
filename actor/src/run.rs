//! The actor process: weights in from the learner, samples out to replay.
//!
//! A background task watches the learner's `Weights` service (reconnecting
//! with backoff while the learner is not up or the stream breaks), rebuilds
//! each newer version into a [`Policy`] and publishes it on a watch channel.
//! The step loop, on the calling thread, waits for the first version, then
//! steps its [`Rollouts`], swaps in a newer policy between steps when one has
//! arrived (never waiting on the network for it), and sends a chunk every
//! `chunk_steps` steps. Once it has made as many samples with one version
//! as the learner's next iteration trains on (`PolicyWeights.rollout_samples`)
//! it sends them and waits for the next version (at most twice the time
//! between the last two, in case replay lost them): more would go stale in
//! replay while taking the cores the learner trains on. A sink that fails
//! (replay gone, deadline) is reopened with backoff and the chunk sent
//! again; when `stop` turns true (the binary ties it to SIGTERM and Ctrl-C)
//! the loop ends after flushing what was gathered.
//!
//! What this module must not do: bind a port (actors are clients), or exit
//! because a peer is away: only bad configuration (a peer that refuses the
//! bearer token among it) or incompatible weights stop it.

use crate::{GrpcSink, SampleSink, ShmSink, SinkError};
use anyhow::{Context, Result, bail};
use cusgail_policy::Policy;
use cusgail_policy::avoidance::{AvoidanceConfig, CollisionAvoidance};
use cusgail_policy::env::{EnvConfig, ExpertScenes, check_policy, check_styles};
use cusgail_policy::rollout::{RolloutConfig, Rollouts};
use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::weights_client::WeightsClient;
use cusgail_proto::cusgail::v1::{
    CollisionAvoidance as CollisionAvoidanceSettings, Lockstep, PolicyWeights, StreamHeader, TrajectoryChunk,
    WeightsRequest,
};
use cusgail_proto::weights_stream::ExpertKept;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::runtime::Runtime;
use tokio::sync::watch;
use tonic::transport::Endpoint;

/// How often the loop reports its speed.
const REPORT_EVERY: Duration = Duration::from_secs(5);
/// Backoff between reconnection attempts: doubling from the first to the last.
const BACKOFF: (Duration, Duration) = (Duration::from_millis(200), Duration::from_secs(10));
/// Steps of sleep while backing off, so a stop request is seen promptly.
const SLEEP_SLICE: Duration = Duration::from_millis(100);

/// How samples reach replay.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Transport {
    /// gRPC client streaming to replay at this endpoint.
    Grpc { endpoint: String },
    /// iceoryx2 shared memory on this host, to replay's ingest service of this name.
    Shm { service: String },
}

/// Everything an actor process needs.
#[derive(Clone, Debug)]
pub struct RunConfig {
    /// The learner's endpoint (`http://host:port`).
    pub learner: String,
    pub transport: Transport,
    pub token: String,
    /// The CA certificate that signed replay's and the learner's TLS
    /// certificates, for `https://` endpoints.
    pub tls_ca: Option<PathBuf>,
    /// Expert data sets whose scenes start the episodes (simulation `i`
    /// runs on data set `i mod n`).
    pub data: Vec<PathBuf>,
    /// The state library's expert data, for the collision-avoidance
    /// mechanism an experiment publishes with its weights.
    pub avoidance_library: Vec<PathBuf>,
    pub actor_id: u32,
    pub sims: usize,
    pub history_frames: usize,
    pub horizon_steps: usize,
    pub chunk_steps: usize,
    pub seed: u64,
}

/// Prefixes `http://` to an address given without a scheme.
pub fn endpoint(address: &str) -> String {
    if address.contains("://") { address.to_string() } else { format!("http://{address}") }
}

/// Doubling waits between retries, reset by a success.
struct Backoff(Duration);

impl Backoff {
    fn new() -> Self {
        Self(BACKOFF.0)
    }

    fn next(&mut self) -> Duration {
        let wait = self.0;
        self.0 = (self.0 * 2).min(BACKOFF.1);
        wait
    }
}

/// Runs an actor on `runtime` (multi-threaded: it runs the network while the
/// loop steps on the calling thread) until `stop` turns true.
/// With `avoidance`, the collision-avoidance mechanism corrects the sampled
/// actions and flags the samples it drove.
pub fn run(
    config: RunConfig,
    avoidance: Option<CollisionAvoidance>,
    runtime: &Runtime,
    stop: watch::Receiver<bool>,
) -> Result<()> {
    anyhow::ensure!(config.sims >= 1, "--sims must be at least 1");
    anyhow::ensure!(config.history_frames >= 1, "--history-frames must be at least 1");
    anyhow::ensure!(config.horizon_steps >= 1, "--horizon-s must be at least one step");
    anyhow::ensure!(config.chunk_steps >= 1, "--chunk-steps must be at least 1");
    anyhow::ensure!(!config.data.is_empty(), "give the expert data with --data FILE");
    anyhow::ensure!(
        config.sims >= config.data.len(),
        "--sims {} is fewer than the {} data sets: each data set needs a simulation",
        config.sims,
        config.data.len()
    );
    let scenes = (config.data.iter())
        .map(|path| ExpertScenes::load(path).with_context(|| format!("loading expert scenes from {}", path.display())))
        .collect::<Result<Vec<_>>>()?;
    for (path, scenes) in config.data.iter().zip(&scenes) {
        let others = scenes.others_driven_by();
        tracing::info!(data = %path.display(), "episodes: the vehicles the policy does not drive are {others}");
    }
    let bearer = Bearer::new(&config.token).map_err(anyhow::Error::msg)?;
    let (weights_sender, mut weights) = watch::channel(None);
    let learner = cusgail_proto::tls::endpoint(&config.learner, config.tls_ca.as_deref())
        .map_err(|e| anyhow::anyhow!("the learner's address: {e}"))?;
    let watcher = runtime.spawn(watch_weights(learner, config.learner.clone(), bearer, weights_sender));

    tracing::info!(learner = %config.learner, "waiting for the first weights");
    let mut stopped = stop.clone();
    let first = runtime.block_on(async {
        tokio::select! {
            first = weights.wait_for(Option::is_some) => first.ok().and_then(|w| w.clone()),
            _ = stopped.wait_for(|&s| s) => None,
        }
    });
    let Some(mut current) = first else {
        if *stop.borrow() {
            watcher.abort();
            return Ok(());
        }
        return Err(refusal(runtime, watcher));
    };
    weights.mark_unchanged();
    check_policy(&current.policy, config.history_frames).context("the learner's first weights")?;
    for (scenes, path) in scenes.iter().zip(&config.data) {
        check_styles(&current.policy, scenes).with_context(|| format!("expert scenes {}", path.display()))?;
    }
    let latent_codes = current.policy.architecture().latent_codes;
    let style_conditioned = current.policy.architecture().style_classes > 0;
    tracing::info!(version = current.policy.version(), controlled = current.controlled_agents, "weights received");

    let env = EnvConfig {
        history_frames: config.history_frames,
        horizon_steps: config.horizon_steps,
        latent_codes,
        record: false,
        // DC's reward weighs each sample by its distance from its style's centre.
        style_distance: style_conditioned,
    };
    let mut rollouts = Rollouts::new(
        &scenes.iter().collect::<Vec<_>>(),
        RolloutConfig { sims: config.sims, env, actor_id: config.actor_id, seed: config.seed },
    );
    // The mechanism an experiment publishes stays the same all along (π_exp is frozen).
    let published_avoidance = current.avoidance.clone();
    let avoidance = match (avoidance, &published_avoidance) {
        (Some(_), Some(_)) => bail!(
            "the experiment switches Cus-GAIL's collision-avoidance mechanism on ([collision_avoidance]) and \
             this actor was given one with --avoidance-expert: drop the actor's --avoidance-* flags"
        ),
        (None, Some(settings)) => Some(published_mechanism(settings, &config)?),
        (mine, None) => mine,
    };
    if let Some(avoidance) = avoidance {
        rollouts = rollouts.with_avoidance(avoidance);
    }
    let mut header = cusgail_dataset::stream_header(config.history_frames, "rollout");
    header.sender = config.actor_id;
    let mut replay = ReconnectingSink { runtime, config: &config, header, sink: None, stop: stop.clone() };

    let mut chunk = TrajectoryChunk::default();
    let (mut steps, mut samples) = (0u64, 0u64);
    let (mut report_at, mut reported) = (Instant::now(), (0u64, 0u64));
    // Lock-step: the version whose share this actor has sent, and whether
    // waiting for the next one saw it arrive (which marks it seen).
    let (mut lockstep_done, mut arrived) = (None, false);
    // Free-running: samples produced with the current version, when it
    // came, and the time between it and the one before.
    let (mut produced_with_version, mut version_at, mut between_versions) = (0u64, Instant::now(), Duration::ZERO);
    while !*stop.borrow() {
        let Ok(changed) = weights.has_changed() else {
            return Err(refusal(runtime, watcher));
        };
        if (changed || std::mem::take(&mut arrived))
            && let Some(next) = weights.borrow_and_update().clone()
        {
            let version = next.policy.version();
            match check_policy(&next.policy, config.history_frames) {
                Err(error) => tracing::error!(version, "refusing weights: {error}"),
                Ok(()) if next.policy.architecture().latent_codes != latent_codes => {
                    tracing::error!(version, "refusing weights: the number of latent codes changed");
                }
                Ok(()) if (next.policy.architecture().style_classes > 0) != style_conditioned => {
                    tracing::error!(version, "refusing weights: style conditioning changed");
                }
                Ok(()) if next.avoidance != published_avoidance => {
                    tracing::error!(version, "refusing weights: the collision-avoidance mechanism changed");
                }
                Ok(()) => {
                    tracing::debug!(version, controlled = next.controlled_agents, "new weights");
                    current = next;
                    produced_with_version = 0;
                    (between_versions, version_at) = (version_at.elapsed(), Instant::now());
                }
            }
        }
        let policy = &current.policy;
        if let Some(lockstep) = &current.lockstep {
            let version = policy.version();
            if lockstep_done != Some(version) {
                let share = cusgail_proto::lockstep::share(lockstep, config.actor_id).with_context(|| {
                    format!(
                        "lock-step with {} actors (ids 0..{0}): this actor's id is {}",
                        lockstep.actors, config.actor_id
                    )
                })?;
                let (produced, stepped) =
                    produce_share(&mut rollouts, policy, current.controlled_agents, share, &mut chunk)?;
                if produced > 0 {
                    replay.send(&chunk)?;
                }
                (samples, steps, lockstep_done) = (samples + produced, steps + stepped, Some(version));
            } else {
                match wait_for_newer_weights(runtime, &mut weights, &stop, None) {
                    Wait::Arrived => arrived = true,
                    Wait::OutOfPatience | Wait::Stopped => break,
                }
            }
        } else if produced_with_version >= current.rollout_samples {
            // The learner's next iteration takes no more than this, so
            // anything more made with this version would go stale in replay
            // while taking the cores the learner trains on.
            if rollouts.take_chunk(&mut chunk) {
                replay.send(&chunk)?;
            }
            match wait_for_newer_weights(runtime, &mut weights, &stop, Some(patience(between_versions))) {
                Wait::Arrived => arrived = true,
                Wait::OutOfPatience => produced_with_version = 0,
                Wait::Stopped => break,
            }
        } else {
            let produced = rollouts.step(policy, current.controlled_agents).context("stepping the simulations")? as u64;
            (samples, produced_with_version, steps) = (samples + produced, produced_with_version + produced, steps + 1);
            if steps.is_multiple_of(config.chunk_steps as u64) && rollouts.take_chunk(&mut chunk) {
                replay.send(&chunk)?;
            }
        }
        if report_at.elapsed() >= REPORT_EVERY {
            let seconds = report_at.elapsed().as_secs_f64();
            tracing::info!(
                steps_per_s = %format!("{:.1}", (steps - reported.0) as f64 / seconds),
                samples_per_s = %format!("{:.0}", (samples - reported.1) as f64 / seconds),
                agents = rollouts.agents(),
                policy_version = current.policy.version(),
                "acting"
            );
            (report_at, reported) = (Instant::now(), (steps, samples));
        }
    }
    // Stopping: what replay takes in within FLUSH_PATIENCE is kept.
    replay.hurry(Instant::now() + FLUSH_PATIENCE);
    if rollouts.take_chunk(&mut chunk) {
        replay.send(&chunk)?;
    }
    replay.finish();
    watcher.abort();
    Ok(())
}

/// Lock-step: steps until `share` samples of `policy` are gathered and
/// puts exactly those into `chunk` (the rest of the last step's samples are
/// left out: an iteration's batch cuts trajectories in free-running mode
/// too). Returns the samples and the steps it took.
fn produce_share(
    rollouts: &mut Rollouts,
    policy: &Policy,
    controlled_agents: usize,
    share: u32,
    chunk: &mut TrajectoryChunk,
) -> Result<(u64, u64)> {
    let (mut produced, mut steps) = (0u64, 0u64);
    while produced < u64::from(share) {
        produced += rollouts.step(policy, controlled_agents).context("stepping the simulations")? as u64;
        steps += 1;
    }
    if share > 0 {
        rollouts.take_chunk(chunk);
        let first: Vec<usize> = (0..share as usize).collect();
        *chunk = cusgail_proto::chunk::select(chunk, &first);
    }
    Ok((u64::from(share), steps))
}

/// How a wait for newer weights ended.
#[derive(Debug, PartialEq, Eq)]
enum Wait {
    /// They arrived (and are marked seen).
    Arrived,
    /// The patience given ran out first.
    OutOfPatience,
    /// The actor stops (or the watcher ended).
    Stopped,
}

/// Waits until the learner publishes weights newer than the ones taken, at
/// most `patience` when given.
fn wait_for_newer_weights(
    runtime: &Runtime,
    weights: &mut watch::Receiver<Option<Arc<Published>>>,
    stop: &watch::Receiver<bool>,
    patience: Option<Duration>,
) -> Wait {
    let mut stop = stop.clone();
    let out_of_patience = async {
        match patience {
            Some(patience) => tokio::time::sleep(patience).await,
            None => std::future::pending().await,
        }
    };
    runtime.block_on(async {
        tokio::select! {
            changed = weights.changed() => if changed.is_ok() { Wait::Arrived } else { Wait::Stopped },
            _ = stop.wait_for(|stopping| *stopping) => Wait::Stopped,
            () = out_of_patience => Wait::OutOfPatience,
        }
    })
}

/// Free-running: how long an actor that made its version's samples waits
/// for the next version before it makes as many again, in case the learner
/// never got them (replay restarted and lost them): twice the time between
/// the last two versions, at least [`MIN_PATIENCE`].
fn patience(between_versions: Duration) -> Duration {
    (2 * between_versions).max(MIN_PATIENCE)
}

const MIN_PATIENCE: Duration = Duration::from_secs(1);

/// The sink to replay, reopened when it fails.
struct ReconnectingSink<'a> {
    runtime: &'a Runtime,
    config: &'a RunConfig,
    header: StreamHeader,
    sink: Option<Box<dyn SampleSink>>,
    stop: watch::Receiver<bool>,
}

/// How long a stopping actor waits for replay to take its last samples in
/// (replay may be holding inserts back for the learner); well inside the
/// binary's own stop deadline.
const FLUSH_PATIENCE: Duration = Duration::from_secs(5);

impl ReconnectingSink<'_> {
    fn hurry(&mut self, deadline: Instant) {
        if let Some(sink) = self.sink.as_mut() {
            sink.hurry(deadline);
        }
    }

    fn open(&self) -> Result<Box<dyn SampleSink>> {
        let mut sink: Box<dyn SampleSink> = match &self.config.transport {
            Transport::Grpc { endpoint } => Box::new(
                GrpcSink::connect(
                    self.runtime.handle().clone(),
                    endpoint,
                    &self.config.token,
                    self.config.tls_ca.as_deref(),
                )?
                .stopping_on(self.stop.clone()),
            ),
            Transport::Shm { service } => {
                let stop = self.stop.clone();
                Box::new(ShmSink::giving_up_when(service, move || *stop.borrow())?)
            }
        };
        sink.open(&self.header)?;
        Ok(sink)
    }

    /// Sends `chunk`, reopening the sink (with backoff) as often as sending
    /// fails, until it is sent or the actor stops. Fails only when replay
    /// refuses the bearer token: retrying cannot mend that.
    fn send(&mut self, chunk: &TrajectoryChunk) -> Result<()> {
        if self.sink.is_none() && *self.stop.borrow() {
            tracing::warn!(samples = chunk.samples, "replay is not connected; stopping without these samples");
            return Ok(());
        }
        let mut backoff = Backoff::new();
        loop {
            let sent = match self.sink.as_mut() {
                Some(sink) => sink.send(chunk).map_err(anyhow::Error::from),
                None => self.open().and_then(|mut sink| {
                    tracing::info!(transport = ?self.config.transport, "streaming to replay");
                    let sent = sink.send(chunk);
                    self.sink = Some(sink);
                    Ok(sent?)
                }),
            };
            let Err(error) = sent else { return Ok(()) };
            self.sink = None;
            if let Some(SinkError::Refused(status)) = error.downcast_ref::<SinkError>()
                && refuses_token(status)
            {
                let replay = match &self.config.transport {
                    Transport::Grpc { endpoint } => endpoint.as_str(),
                    Transport::Shm { service } => service.as_str(),
                };
                bail!("replay at {replay} refused this actor's bearer token ({}): {}", TOKEN_SOURCE, status.message());
            }
            // Each cause once (tonic's and hyper's errors repeat their sources).
            let error = cusgail_proto::tls::chain(error.as_ref());
            if *self.stop.borrow() {
                tracing::warn!(samples = chunk.samples, "replay: {error}; stopping without these samples");
                return Ok(());
            }
            let wait = backoff.next();
            tracing::warn!(retry_in_s = wait.as_secs_f64(), "replay: {error}");
            self.sleep(wait);
        }
    }

    fn sleep(&self, wait: Duration) {
        let until = Instant::now() + wait;
        while !*self.stop.borrow() && Instant::now() < until {
            std::thread::sleep(SLEEP_SLICE.min(until - Instant::now()));
        }
    }

    fn finish(&mut self) {
        if let Some(mut sink) = self.sink.take() {
            match sink.finish() {
                Ok(sent) => tracing::info!(chunks = sent.chunks, samples = sent.samples, "stream finished"),
                Err(error) => tracing::warn!("replay: {error}"),
            }
        }
    }
}

/// A version of the learner's weights, rebuilt into a policy off the step loop.
struct Published {
    policy: Policy,
    /// Agents per simulation for the next episodes (at least 1).
    controlled_agents: usize,
    /// The experiment's collision-avoidance mechanism, π_exp included.
    avoidance: Option<CollisionAvoidanceSettings>,
    /// Lock-step mode's announcement; None: free-running.
    lockstep: Option<Lockstep>,
    /// Free-running: the most samples to produce with this version.
    rollout_samples: u64,
}

/// The collision-avoidance mechanism `settings` publish, its library built
/// from the actor's `avoidance_library` data.
fn published_mechanism(settings: &CollisionAvoidanceSettings, config: &RunConfig) -> Result<CollisionAvoidance> {
    let expert = CollisionAvoidance::expert_of(settings).map_err(anyhow::Error::msg)?;
    let mechanism = CollisionAvoidance::load(expert, &config.avoidance_library, &AvoidanceConfig::from_proto(settings))
        .map_err(anyhow::Error::msg)?;
    mechanism.expect_frames(config.history_frames).map_err(anyhow::Error::msg)?;
    let (expert_version, states) = (mechanism.expert_version(), mechanism.library_states());
    tracing::info!(expert_version, states, "collision avoidance from the experiment");
    Ok(mechanism)
}

/// Where the actor's token comes from, for the errors that refuse it.
const TOKEN_SOURCE: &str = "--token-file or CUSGAIL_TOKEN";

/// A peer's answer that says it will never take this actor's token.
fn refuses_token(status: &tonic::Status) -> bool {
    status.code() == tonic::Code::Unauthenticated
}

/// Why the weights watcher ended (it ends only on a refused token).
fn refusal(runtime: &Runtime, watcher: tokio::task::JoinHandle<anyhow::Error>) -> anyhow::Error {
    runtime.block_on(watcher).unwrap_or_else(anyhow::Error::from)
}

/// Follows the learner's weights, publishing each newer version that makes
/// a valid policy, until the learner refuses the bearer token: returns that
/// error (any other failure is retried with backoff).
async fn watch_weights(
    learner: Endpoint,
    address: String,
    bearer: Bearer,
    weights: watch::Sender<Option<Arc<Published>>>,
) -> anyhow::Error {
    let mut backoff = Backoff::new();
    let mut newest = 0u64;
    loop {
        let result = async {
            let channel = learner.connect().await?;
            let mut client = WeightsClient::with_interceptor(channel, bearer.clone());
            let mut stream = client.watch(WeightsRequest { after_version: newest }).await?.into_inner();
            let mut expert_kept = ExpertKept::default();
            while let Some(mut next) = stream.message().await? {
                // Before skipping anything: a message may carry π_exp for the next ones.
                let restored = expert_kept.restore(&mut next);
                if next.version <= newest {
                    continue;
                }
                newest = next.version;
                backoff = Backoff::new();
                match restored.map_err(anyhow::Error::msg).and_then(|()| Ok(Policy::from_weights(&next)?)) {
                    Ok(policy) => {
                        let controlled_agents = (next.controlled_agents as usize).max(1);
                        let avoidance = next.collision_avoidance.map(|settings| *settings);
                        let (lockstep, rollout_samples) = (next.lockstep, u64::from(next.rollout_samples));
                        let published = Published { policy, controlled_agents, avoidance, lockstep, rollout_samples };
                        weights.send_replace(Some(Arc::new(published)));
                    }
                    Err(error) => tracing::error!(version = next.version, "refusing weights: {error}"),
                }
            }
            Ok::<_, anyhow::Error>(())
        }
        .await;
        if let Err(error) = &result
            && let Some(status) = error.downcast_ref::<tonic::Status>()
            && refuses_token(status)
        {
            return anyhow::anyhow!(
                "the learner at {address} refused this actor's bearer token ({TOKEN_SOURCE}): {}",
                status.message()
            );
        }
        let wait = backoff.next();
        match result {
            Ok(()) => tracing::info!(retry_in_s = wait.as_secs_f64(), "the learner ended the weights stream"),
            Err(error) => {
                let error = cusgail_proto::tls::chain(error.as_ref());
                tracing::warn!(retry_in_s = wait.as_secs_f64(), "learner {address}: {error}");
            }
        }
        tokio::time::sleep(wait).await;
    }
}

/// The learner's newest weights (for `evaluate --learner`).
pub fn latest_weights(runtime: &Runtime, learner: &str, token: &str, tls_ca: Option<&Path>) -> Result<PolicyWeights> {
    let bearer = Bearer::new(token).map_err(anyhow::Error::msg)?;
    runtime.block_on(async {
        let channel = cusgail_proto::tls::endpoint(learner, tls_ca)
            .map_err(|e| anyhow::anyhow!("the learner's address: {e}"))?
            .connect()
            .await
            .with_context(|| format!("cannot connect to the learner at {learner}"))?;
        let mut client = WeightsClient::with_interceptor(channel, bearer);
        match client.latest(WeightsRequest { after_version: 0 }).await {
            Ok(response) => Ok(response.into_inner()),
            Err(status) if status.code() == tonic::Code::NotFound => bail!("the learner has published no weights yet"),
            Err(status) => Err(status).context("Weights/Latest"),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use cusgail_policy::testing::{dataset, random_weights};
    use cusgail_proto::auth::BearerToken;
    use cusgail_proto::cusgail::v1::replay_server::{Replay as ReplayRpc, ReplayServer};
    use cusgail_proto::cusgail::v1::weights_server::{Weights, WeightsServer};
    use cusgail_proto::cusgail::v1::{
        CheckpointRequest, CheckpointResponse, InfoRequest, InfoResponse, InsertRequest, InsertResponse, SampleBatch,
        SampleRequest, insert_request::Item,
    };
    use std::pin::Pin;
    use tokio::sync::mpsc;
    use tokio_stream::{Stream, StreamExt};
    use tonic::{Request, Response, Status, Streaming};

    type Boxed<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

    /// Publishes one version, then nothing.
    struct FakeLearner(PolicyWeights);

    #[tonic::async_trait]
    impl Weights for FakeLearner {
        async fn latest(&self, _: Request<WeightsRequest>) -> Result<Response<PolicyWeights>, Status> {
            Ok(Response::new(self.0.clone()))
        }

        type WatchStream = Boxed<PolicyWeights>;

        async fn watch(&self, _: Request<WeightsRequest>) -> Result<Response<Self::WatchStream>, Status> {
            let once = tokio_stream::iter([Ok(self.0.clone())]).chain(tokio_stream::pending());
            Ok(Response::new(Box::pin(once)))
        }
    }

    /// Passes on what is inserted; `None` holds every insert stream open
    /// without reading it (a replay that holds inserts back).
    struct FakeReplay(Option<mpsc::UnboundedSender<Item>>);

    #[tonic::async_trait]
    impl ReplayRpc for FakeReplay {
        async fn insert(&self, request: Request<Streaming<InsertRequest>>) -> Result<Response<InsertResponse>, Status> {
            let Some(inserted) = &self.0 else { return std::future::pending().await };
            let mut stream = request.into_inner();
            let (mut chunks, mut samples) = (0, 0);
            while let Some(item) = stream.message().await?.and_then(|r| r.item) {
                if let Item::Chunk(chunk) = &item {
                    (chunks, samples) = (chunks + 1, samples + chunk.samples as u64);
                }
                let _ = inserted.send(item);
            }
            Ok(Response::new(InsertResponse { chunks, samples }))
        }

        type SampleStream = Boxed<SampleBatch>;

        async fn sample(&self, _: Request<SampleRequest>) -> Result<Response<Self::SampleStream>, Status> {
            Err(Status::unimplemented("fake"))
        }

        async fn info(&self, _: Request<InfoRequest>) -> Result<Response<InfoResponse>, Status> {
            Err(Status::unimplemented("fake"))
        }

        async fn checkpoint(&self, _: Request<CheckpointRequest>) -> Result<Response<CheckpointResponse>, Status> {
            Err(Status::unimplemented("fake"))
        }
    }

    /// A learner publishing `weights` and a replay passing on what is
    /// inserted, on one address, each taking its own bearer token.
    fn serve(
        weights: &PolicyWeights,
        learner_token: &str,
        replay_token: &str,
    ) -> (tokio::runtime::Runtime, String, mpsc::UnboundedReceiver<Item>) {
        let servers = tokio::runtime::Runtime::new().unwrap();
        let (inserted, received) = mpsc::unbounded_channel();
        let listener = servers.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
        let address = format!("http://{}", listener.local_addr().unwrap());
        let (learner, replay) = (BearerToken::new(learner_token), BearerToken::new(replay_token));
        servers.spawn(
            tonic::transport::Server::builder()
                .add_service(WeightsServer::with_interceptor(FakeLearner(weights.clone()), move |r| learner.check(r)))
                .add_service(ReplayServer::with_interceptor(FakeReplay(Some(inserted)), move |r| replay.check(r)))
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
        );
        (servers, address, received)
    }

    fn actor_config(address: &str, token: &str) -> RunConfig {
        RunConfig {
            learner: address.to_string(),
            transport: Transport::Grpc { endpoint: address.to_string() },
            token: token.into(),
            tls_ca: None,
            data: vec![dataset()],
            avoidance_library: Vec::new(),
            actor_id: 7,
            sims: 2,
            history_frames: 2,
            horizon_steps: 40,
            chunk_steps: 10,
            seed: 1,
        }
    }

    /// Runs an actor on its own thread; stops it when the sender says so.
    fn start_actor(config: RunConfig) -> (watch::Sender<bool>, std::thread::JoinHandle<Result<()>>) {
        let (stop_sender, stop) = watch::channel(false);
        let actor = std::thread::spawn(move || {
            let runtime = tokio::runtime::Runtime::new().unwrap();
            run(config, None, &runtime, stop)
        });
        (stop_sender, actor)
    }

    /// Weights of an adversarial iteration that trains on `rollout_samples`.
    fn adversarial_weights(rollout_samples: u32) -> PolicyWeights {
        PolicyWeights { rollout_samples, ..random_weights(2, 0.3, 1) }
    }

    #[test]
    fn an_actor_takes_the_learners_weights_and_streams_its_samples_to_replay() {
        let weights = adversarial_weights(100_000);
        let (servers, address, mut received) = serve(&weights, "s3cret", "s3cret");
        let (stop_sender, actor) = start_actor(actor_config(&address, "s3cret"));
        let (mut header, mut chunks) = (None, Vec::new());
        servers.block_on(async {
            let deadline = tokio::time::sleep(Duration::from_secs(60));
            tokio::pin!(deadline);
            while chunks.len() < 3 {
                tokio::select! {
                    item = received.recv() => match item.expect("replay is up") {
                        Item::Header(h) => header = Some(h),
                        Item::Chunk(c) => chunks.push(c),
                    },
                    _ = &mut deadline => panic!("only {} chunks arrived", chunks.len()),
                }
            }
        });
        stop_sender.send(true).unwrap();
        actor.join().unwrap().unwrap();

        let header = header.expect("the stream opens with its header");
        assert_eq!((header.table.as_str(), header.sender, header.action_width), ("rollout", 7, 2));
        assert_eq!(header.schema.unwrap().history_frames, 2);
        for chunk in &chunks {
            assert!(chunk.samples > 0);
            assert!(chunk.policy_version.iter().all(|&v| v == weights.version));
            assert!(chunk.actor_id.iter().all(|&a| a == 7));
        }
        // The weights ask for 2 agents per simulation: 2 sims × 2 × 10 steps.
        assert!(chunks.iter().all(|c| c.samples <= 40), "{:?}", chunks.iter().map(|c| c.samples).collect::<Vec<_>>());
    }

    #[test]
    fn an_actor_makes_a_versions_rollout_samples_then_waits_for_the_next_no_longer_than_its_patience() {
        // 2 simulations × 2 agents: 4 samples a step, so 13 steps make the 50.
        let weights = adversarial_weights(50);
        let (servers, address, mut received) = serve(&weights, "s3cret", "s3cret");
        let (stop_sender, actor) = start_actor(actor_config(&address, "s3cret"));
        let mut bursts: Vec<(Instant, u32)> = Vec::new();
        servers.block_on(async {
            let deadline = tokio::time::sleep(Duration::from_secs(60));
            tokio::pin!(deadline);
            while bursts.iter().map(|&(_, samples)| samples).sum::<u32>() <= 52 {
                tokio::select! {
                    item = received.recv() => if let Item::Chunk(chunk) = item.expect("replay is up") {
                        bursts.push((Instant::now(), chunk.samples));
                    },
                    _ = &mut deadline => panic!("no samples after the first 50: {bursts:?}"),
                }
            }
        });
        stop_sender.send(true).unwrap();
        actor.join().unwrap().unwrap();
        // The version's 50 samples (a step's 4 at most beyond), then nothing
        // until the patience ran out, then as many again.
        let pause = (1..bursts.len()).find(|&i| bursts[i].0 - bursts[i - 1].0 > Duration::from_millis(500));
        let pause = pause.unwrap_or_else(|| panic!("no pause: {bursts:?}"));
        let before: u32 = bursts[..pause].iter().map(|&(_, samples)| samples).sum();
        assert!((50..54).contains(&before), "{before} samples before the pause: {bursts:?}");
        let waited = bursts[pause].0 - bursts[pause - 1].0;
        assert!(waited >= MIN_PATIENCE - Duration::from_millis(50), "made more after {waited:?}: {bursts:?}");
    }

    #[test]
    fn an_actor_makes_nothing_while_the_learner_trains_on_no_rollouts() {
        let (servers, address, mut received) = serve(&adversarial_weights(0), "s3cret", "s3cret");
        let (stop_sender, actor) = start_actor(actor_config(&address, "s3cret"));
        let chunks = servers.block_on(async {
            let mut chunks = 0;
            let quiet = tokio::time::sleep(3 * MIN_PATIENCE);
            tokio::pin!(quiet);
            loop {
                tokio::select! {
                    item = received.recv() => chunks += u32::from(matches!(item, Some(Item::Chunk(_)))),
                    _ = &mut quiet => return chunks,
                }
            }
        });
        stop_sender.send(true).unwrap();
        actor.join().unwrap().unwrap();
        assert_eq!(chunks, 0, "BC trains on expert samples alone");
    }

    /// A wrong token is bad configuration, not a peer that is away: the
    /// actor stops at once with an error that says which peer refused it
    /// (a container's log then says why it restarts).
    #[test]
    fn an_actor_whose_token_a_peer_refuses_stops_naming_that_peer() {
        let weights = adversarial_weights(100_000);
        for (learner, replay, refused_by) in [("other", "s3cret", "the learner at"), ("s3cret", "other", "replay at")] {
            let (_servers, address, _received) = serve(&weights, learner, replay);
            let started = Instant::now();
            let (_stop, actor) = start_actor(actor_config(&address, "s3cret"));
            let error = format!("{:#}", actor.join().unwrap().expect_err("a refused token stops the actor"));
            assert!(error.contains(&format!("{refused_by} {address} refused this actor's bearer token")), "{error}");
            assert!(error.contains("wrong bearer token"), "{error}");
            assert!(started.elapsed() < Duration::from_secs(20), "stopped after {:?}", started.elapsed());
        }
    }

    /// A replay that holds every insert back, and a sink streaming into it
    /// 400 KB chunks (the connection's buffers fill after a few).
    fn sink_into_a_holding_replay() -> (tokio::runtime::Runtime, GrpcSink, TrajectoryChunk) {
        let servers = tokio::runtime::Runtime::new().unwrap();
        let listener = servers.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
        let address = format!("http://{}", listener.local_addr().unwrap());
        let guard = BearerToken::new("t");
        servers.spawn(
            tonic::transport::Server::builder()
                .add_service(ReplayServer::with_interceptor(FakeReplay(None), move |r| guard.check(r)))
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
        );
        let mut sink = GrpcSink::connect(servers.handle().clone(), &address, "t", None).unwrap();
        sink.open(&StreamHeader::default()).unwrap();
        (servers, sink, TrajectoryChunk { observation: vec![0.5; 100_000], ..Default::default() })
    }

    #[test]
    fn a_stopping_actor_waits_for_a_replay_that_holds_inserts_back_only_until_its_deadline() {
        let (_servers, mut sink, chunk) = sink_into_a_holding_replay();
        let started = Instant::now();
        sink.hurry(started + Duration::from_millis(300));
        let refused = (0..50).find_map(|_| sink.send(&chunk).err());
        assert!(matches!(refused, Some(crate::SinkError::Hurried)), "{refused:?}");
        assert!(matches!(sink.finish(), Err(crate::SinkError::Hurried)));
        assert!(started.elapsed() < Duration::from_secs(3), "gave up in {:?}", started.elapsed());
    }

    #[test]
    fn a_send_held_back_by_replay_gives_up_when_the_actor_stops() {
        let (_servers, sink, chunk) = sink_into_a_holding_replay();
        let (stop_sender, stop) = watch::channel(false);
        let mut sink = sink.stopping_on(stop);
        let stopping = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            stop_sender.send(true).unwrap();
        });
        let started = Instant::now();
        let refused = (0..50).find_map(|_| sink.send(&chunk).err());
        assert!(matches!(refused, Some(crate::SinkError::Hurried)), "{refused:?}");
        assert!(started.elapsed() < Duration::from_secs(3), "gave up in {:?}", started.elapsed());
        stopping.join().unwrap();
    }
}
