//! `cusgail-actor`: an actor process, or an evaluation of a policy.
//!
//! ```text
//! cusgail-actor run --learner ADDR --replay ADDR --data FILE.mcap --actor-id K [--transport grpc|shm]
//!                   [--avoidance-library TRAIN.mcap ...] [--avoidance-expert BC.pb ...] ...
//! cusgail-actor evaluate (--weights FILE.pb | --learner ADDR) --data TEST.mcap [--agents 1,5,10] [--json]
//!                        [--avoidance-library TRAIN.mcap ... [--avoidance-expert BC.pb] | --no-avoidance] ...
//! ```
//! Thin: arguments, the token and printing; the work is in the library
//! (`run`, `evaluate`). The token comes from `--token-file` or
//! `CUSGAIL_TOKEN`. Nothing is bound: actors are clients.

#![forbid(unsafe_code)]

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use cusgail_actor::run::{RunConfig, Transport, endpoint, latest_weights, run};
use cusgail_dataset::SceneRecorder;
use cusgail_policy::Policy;
use cusgail_policy::avoidance::{AvoidanceConfig, CollisionAvoidance};
use cusgail_policy::env::ExpertScenes;
use cusgail_policy::evaluate::{
    DEFAULT_AGENT_COUNTS, DEFAULT_REALISM_ROLLOUTS, EvalConfig, evaluate, json, oracle_row, table,
};
use cusgail_proto::auth::load_token;
use cusgail_proto::cusgail::v1::PolicyWeights;
use cusgail_proto::prost::Message;
use cusgail_proto::signal::{StopSignals, exit_after, stop_requested};
use cusgail_sim::traffic::DT;
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(name = "cusgail-actor", version, about = "Cusgail actor: simulations driven by the learner's policy")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Step simulations with the learner's newest policy and stream the samples to replay.
    Run(RunArgs),
    /// Evaluate a policy on a data set's scenes: the micro and macro metric tables.
    Evaluate(EvaluateArgs),
}

#[derive(Clone, Copy, ValueEnum)]
enum TransportArg {
    Grpc,
    Shm,
}

#[derive(Args)]
struct RunArgs {
    /// The learner's address (host:port or http://host:port), for its Weights service.
    #[arg(long)]
    learner: String,
    /// Replay's address, for --transport grpc.
    #[arg(long)]
    replay: Option<String>,
    #[arg(long, value_enum, default_value = "grpc")]
    transport: TransportArg,
    /// Replay's shared-memory ingest service, for --transport shm.
    #[arg(long, default_value = cusgail_proto::shm::DEFAULT_SERVICE)]
    shm_service: String,
    /// Expert data set (MCAP) whose scenes start the episodes; repeat it
    /// for several roads (simulation i runs on data set i mod n).
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// This actor's id (in its samples and episode ids).
    #[arg(long)]
    actor_id: u32,
    /// Simulations stepped together.
    #[arg(long, default_value_t = 4)]
    sims: usize,
    /// Frames per stacked observation.
    #[arg(long, default_value_t = 4)]
    history_frames: usize,
    /// Episode length, s.
    #[arg(long, default_value_t = 20.0)]
    horizon_s: f64,
    /// Steps per chunk sent to replay.
    #[arg(long, default_value_t = 50)]
    chunk_steps: usize,
    /// Seed of the episode starts, drivers and exploration noise (default: the actor id).
    #[arg(long)]
    seed: Option<u64>,
    /// File holding the bearer token; otherwise CUSGAIL_TOKEN is used.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// The CA certificate (PEM) that signed replay's and the learner's TLS
    /// certificates (for https:// addresses).
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    #[command(flatten)]
    avoidance: AvoidanceArgs,
}

#[derive(Args)]
#[command(group = clap::ArgGroup::new("policy").required(true).args(["weights", "learner"]))]
struct EvaluateArgs {
    /// An encoded `PolicyWeights` message.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Take the learner's newest weights instead (needs the token).
    #[arg(long)]
    learner: Option<String>,
    /// Data set (MCAP) to evaluate on, e.g. the test segment's.
    #[arg(long)]
    data: PathBuf,
    /// Agent counts, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = DEFAULT_AGENT_COUNTS)]
    agents: Vec<usize>,
    /// Episodes per agent count.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Episode length, s.
    #[arg(long, default_value_t = 20.0)]
    horizon_s: f64,
    /// Stochastic rollouts per episode for the realism score (0: not measured).
    #[arg(long, default_value_t = DEFAULT_REALISM_ROLLOUTS)]
    realism_rollouts: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print JSON instead of the tables.
    #[arg(long)]
    json: bool,
    /// Record the rollouts into this MCAP file (Foxglove scene).
    #[arg(long)]
    record: Option<PathBuf>,
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// The CA certificate (PEM) that signed the learner's TLS certificate
    /// (for an https:// --learner).
    #[arg(long, requires = "learner")]
    tls_ca: Option<PathBuf>,
    #[command(flatten)]
    avoidance: AvoidanceArgs,
}

/// The collision-avoidance mechanism (seed 000 §3.2.2): the one an
/// experiment's `[collision_avoidance]` publishes with the weights, or one
/// given here with --avoidance-expert.
#[derive(Args)]
struct AvoidanceArgs {
    /// π_exp: encoded `PolicyWeights` of a BC policy (e.g. a `bc` run's
    /// weights-best.pb) with the driven policy's history frames; not with
    /// weights that carry their experiment's mechanism (`run`), or in its
    /// place (`evaluate`).
    #[arg(long)]
    avoidance_expert: Option<PathBuf>,
    /// Expert data (MCAP) whose states and actions fill the state library:
    /// the training data, never evaluated data. Repeatable; `run` defaults
    /// to its --data, `evaluate` needs it.
    #[arg(long)]
    avoidance_library: Vec<PathBuf>,
    /// Normalised action difference from π_exp above which the library acts.
    #[arg(long, help = setting_help("threshold", AvoidanceConfig::default().threshold))]
    avoidance_threshold: Option<f64>,
    /// Nearest library states whose actions are averaged.
    #[arg(long, help = setting_help("neighbours", AvoidanceConfig::default().neighbours))]
    avoidance_neighbours: Option<usize>,
    /// The library's observation features, comma-separated (exactly 8).
    #[arg(long, value_delimiter = ',', help = setting_help("features", AvoidanceConfig::default().features.join(",")))]
    avoidance_features: Option<Vec<String>>,
    /// Most states in the library (more data is thinned evenly).
    #[arg(long, help = setting_help("library size", AvoidanceConfig::default().library_size))]
    avoidance_library_size: Option<usize>,
    /// Compare and replace the acceleration alone, the generator keeping its steering.
    #[arg(long, help = setting_help("keep-steering switch", AvoidanceConfig::default().keep_steering))]
    avoidance_keep_steering: Option<bool>,
    /// Also act where the time to collision with the leader is below this, s (0: off).
    #[arg(long, help = setting_help("time-to-collision trigger, s", AvoidanceConfig::default().time_to_collision))]
    avoidance_time_to_collision: Option<f64>,
    /// `evaluate`: drive without the mechanism the weights carry.
    #[arg(long)]
    no_avoidance: bool,
}

/// A setting's help: its default, or the experiment's when the weights carry one.
fn setting_help(what: &str, default: impl std::fmt::Display) -> String {
    format!("The mechanism's {what} (default: the weights' experiment's, else {default})")
}

impl AvoidanceArgs {
    /// The first setting flag given, if any.
    fn setting_given(&self) -> Option<&'static str> {
        [
            ("--avoidance-threshold", self.avoidance_threshold.is_some()),
            ("--avoidance-neighbours", self.avoidance_neighbours.is_some()),
            ("--avoidance-features", self.avoidance_features.is_some()),
            ("--avoidance-library-size", self.avoidance_library_size.is_some()),
            ("--avoidance-keep-steering", self.avoidance_keep_steering.is_some()),
            ("--avoidance-time-to-collision", self.avoidance_time_to_collision.is_some()),
        ]
        .into_iter()
        .find_map(|(flag, given)| given.then_some(flag))
    }

    /// `base` with the settings the flags give, validated (errors name the flags).
    fn config(&self, base: AvoidanceConfig) -> Result<AvoidanceConfig> {
        let config = AvoidanceConfig {
            threshold: self.avoidance_threshold.unwrap_or(base.threshold),
            neighbours: self.avoidance_neighbours.unwrap_or(base.neighbours),
            features: self.avoidance_features.clone().unwrap_or(base.features),
            library_size: self.avoidance_library_size.unwrap_or(base.library_size),
            keep_steering: self.avoidance_keep_steering.unwrap_or(base.keep_steering),
            time_to_collision: self.avoidance_time_to_collision.unwrap_or(base.time_to_collision),
        };
        config.validate().map_err(|message| {
            let keys = ["threshold", "neighbours", "features", "library_size", "time_to_collision"];
            let flags = keys.iter().fold(message, |m, key| {
                m.replace(&format!("collision_avoidance.{key}"), &format!("--avoidance-{}", key.replace('_', "-")))
            });
            anyhow::Error::msg(flags)
        })?;
        Ok(config)
    }

    /// The mechanism of --avoidance-expert (None without it), its library
    /// from `library`, for a policy of `history_frames` frames.
    fn mechanism(&self, library: &[PathBuf], history_frames: usize) -> Result<Option<CollisionAvoidance>> {
        let Some(path) = &self.avoidance_expert else {
            if let Some(flag) = self.setting_given() {
                bail!("{flag} sets the mechanism of --avoidance-expert, which is not given");
            }
            return Ok(None);
        };
        if library.is_empty() {
            bail!("--avoidance-expert needs --avoidance-library TRAIN.mcap: the state library's expert data");
        }
        let config = self.config(AvoidanceConfig::default())?;
        let expert = Policy::from_weights(&read_weights(path)?)
            .with_context(|| format!("the expert policy {}", path.display()))?;
        let mechanism = CollisionAvoidance::load(expert, library, &config).map_err(anyhow::Error::msg)?;
        tracing::info!(states = mechanism.library_states(), "collision avoidance: state library built");
        mechanism.expect_frames(history_frames).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(Some(mechanism))
    }

    /// What `evaluate` drives with: --avoidance-expert's mechanism, else the
    /// one `weights` carry (its settings overridden by the flags given),
    /// unless --no-avoidance.
    fn for_evaluation(&self, weights: &PolicyWeights) -> Result<Option<CollisionAvoidance>> {
        let frames = weights.architecture.as_ref().map_or(0, |a| a.frames as usize);
        if self.no_avoidance {
            if self.avoidance_expert.is_some() || self.setting_given().is_some() || !self.avoidance_library.is_empty() {
                bail!("--no-avoidance drives without the mechanism: drop the other --avoidance-* flags");
            }
            return Ok(None);
        }
        let Some(settings) = weights.collision_avoidance.as_deref().filter(|_| self.avoidance_expert.is_none()) else {
            return self.mechanism(&self.avoidance_library, frames);
        };
        if self.avoidance_library.is_empty() {
            bail!(
                "the policy was trained with Cus-GAIL's collision-avoidance mechanism: give its training data \
                 with --avoidance-library TRAIN.mcap (or evaluate without it: --no-avoidance)"
            );
        }
        let config = self.config(AvoidanceConfig::from_proto(settings))?;
        let expert = CollisionAvoidance::expert_of(settings).map_err(anyhow::Error::msg)?;
        let mechanism =
            CollisionAvoidance::load(expert, &self.avoidance_library, &config).map_err(anyhow::Error::msg)?;
        mechanism.expect_frames(frames).map_err(anyhow::Error::msg)?;
        Ok(Some(mechanism))
    }
}

/// An encoded `PolicyWeights` file.
fn read_weights(path: &Path) -> Result<PolicyWeights> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    PolicyWeights::decode(bytes.as_slice())
        .with_context(|| format!("{}: not an encoded PolicyWeights message", path.display()))
}

fn main() -> std::process::ExitCode {
    cusgail_proto::logging::init();
    let result = match Cli::parse().command {
        Command::Run(args) => run_actor(args),
        Command::Evaluate(args) => evaluate_policy(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn horizon_steps(seconds: f64) -> Result<usize> {
    if !(seconds.is_finite() && seconds >= DT) {
        bail!("--horizon-s must be at least one step ({DT} s), got {seconds}");
    }
    Ok((seconds / DT).round() as usize)
}

/// How long a stopping actor may take to send its last chunk and close its
/// stream.
const STOP_DEADLINE: std::time::Duration = std::time::Duration::from_secs(10);

fn run_actor(args: RunArgs) -> Result<()> {
    let transport = match args.transport {
        TransportArg::Grpc => {
            let replay = args.replay.context("--transport grpc needs --replay ADDR")?;
            Transport::Grpc { endpoint: endpoint(&replay) }
        }
        TransportArg::Shm => Transport::Shm { service: args.shm_service },
    };
    let library =
        if args.avoidance.avoidance_library.is_empty() { &args.data } else { &args.avoidance.avoidance_library };
    if args.avoidance.no_avoidance {
        bail!("--no-avoidance is for `evaluate`: an actor drives with the mechanism its experiment publishes");
    }
    let avoidance = args.avoidance.mechanism(library, args.history_frames)?;
    let config = RunConfig {
        learner: endpoint(&args.learner),
        transport,
        token: load_token(args.token_file.as_deref()).map_err(anyhow::Error::msg)?,
        tls_ca: args.tls_ca,
        avoidance_library: library.clone(),
        data: args.data,
        actor_id: args.actor_id,
        sims: args.sims,
        history_frames: args.history_frames,
        horizon_steps: horizon_steps(args.horizon_s)?,
        chunk_steps: args.chunk_steps,
        seed: args.seed.unwrap_or(args.actor_id as u64),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    // SIGINT, SIGTERM or SIGHUP: stop stepping, send the last chunk, close
    // the stream (what replay acknowledged is kept), exit 0.
    let signals = runtime.block_on(async { StopSignals::install() }).context("installing the signal handlers")?;
    let (stop_sender, stop) = tokio::sync::watch::channel(false);
    runtime.spawn(async move {
        stop_requested(signals).await;
        exit_after(STOP_DEADLINE, "cusgail-actor");
        let _ = stop_sender.send(true);
    });
    run(config, avoidance, &runtime, stop)
}

fn evaluate_policy(args: EvaluateArgs) -> Result<()> {
    let weights = match (&args.weights, &args.learner) {
        (Some(path), _) => read_weights(path)?,
        (None, Some(learner)) => {
            let token = load_token(args.token_file.as_deref()).map_err(anyhow::Error::msg)?;
            let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
            latest_weights(&runtime, &endpoint(learner), &token, args.tls_ca.as_deref())?
        }
        (None, None) => unreachable!("clap requires one of --weights and --learner"),
    };
    let policy = Policy::from_weights(&weights).context("the policy weights")?;
    let scenes = ExpertScenes::load(&args.data)?;
    let others = scenes.others_driven_by();
    tracing::info!(data = %args.data.display(), "episodes: the vehicles the policy does not drive are {others}");
    let config = EvalConfig {
        agent_counts: args.agents,
        episodes: args.episodes,
        seed: args.seed,
        horizon_steps: horizon_steps(args.horizon_s)?,
        realism_rollouts: args.realism_rollouts,
    };
    let mut recorder = match &args.record {
        Some(path) => Some(SceneRecorder::create(path, &scenes.scenario().road, 0.0)?),
        None => None,
    };
    let mut avoidance = args.avoidance.for_evaluation(&weights)?;
    let rows = evaluate(&policy, &scenes, &config, recorder.as_mut(), avoidance.as_mut())?;
    let oracle = oracle_row(&scenes, &config);
    if let Some(recorder) = recorder {
        recorder.finish()?;
    }
    if args.json {
        let mut report = json(&rows, Some(&oracle));
        report["policy_version"] = weights.version.into();
        report["data"] = args.data.display().to_string().into();
        println!("{report:#}");
    } else {
        println!(
            "policy version {} on {}, {} episodes per agent count",
            weights.version,
            args.data.display(),
            config.episodes
        );
        print!("{}", table(&rows, Some(&oracle)));
    }
    Ok(())
}
