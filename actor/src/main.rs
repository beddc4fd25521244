//! `cusgail-actor`: an actor process, or an evaluation of a policy.
//!
//! ```text
//! cusgail-actor run --learner ADDR --replay ADDR --data FILE.mcap --actor-id K [--transport grpc|shm]
//!                   [--avoidance-expert BC.pb [--avoidance-library TRAIN.mcap ...]] ...
//! cusgail-actor evaluate (--weights FILE.pb | --learner ADDR) --data TEST.mcap [--agents 1,5,10] [--json]
//!                        [--avoidance-expert BC.pb --avoidance-library TRAIN.mcap ...] ...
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
use cusgail_policy::avoidance::{AvoidanceConfig, CollisionAvoidance, StateLibrary};
use cusgail_policy::env::ExpertScenes;
use cusgail_policy::evaluate::{DEFAULT_AGENT_COUNTS, EvalConfig, evaluate, json, oracle_row, table};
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
    #[command(flatten)]
    avoidance: AvoidanceArgs,
}

/// The collision-avoidance mechanism (seed 000 §3.2.2): off unless
/// --avoidance-expert names the BC expert policy.
#[derive(Args)]
struct AvoidanceArgs {
    /// π_exp: encoded `PolicyWeights` of a BC policy (e.g. a `bc` run's
    /// weights-best.pb) with the driven policy's history frames.
    #[arg(long)]
    avoidance_expert: Option<PathBuf>,
    /// Expert data (MCAP) whose states and actions fill the state library:
    /// the training data, never evaluated data. Repeatable; `run` defaults
    /// to its --data, `evaluate` needs it.
    #[arg(long)]
    avoidance_library: Vec<PathBuf>,
    /// Normalised action difference from π_exp above which the library acts.
    #[arg(long, default_value_t = AvoidanceConfig::default().threshold)]
    avoidance_threshold: f64,
    /// Nearest library states whose actions are averaged.
    #[arg(long, default_value_t = AvoidanceConfig::default().neighbours)]
    avoidance_neighbours: usize,
    /// The library's observation features, comma-separated (exactly 8).
    #[arg(long, value_delimiter = ',', default_values_t = AvoidanceConfig::default().features)]
    avoidance_features: Vec<String>,
    /// Most states in the library (more data is thinned evenly).
    #[arg(long, default_value_t = AvoidanceConfig::default().library_size)]
    avoidance_library_size: usize,
}

impl AvoidanceArgs {
    /// The mechanism, if asked for, with its library from `library` data
    /// sets, for a policy of `history_frames` frames.
    fn mechanism(&self, library: &[PathBuf], history_frames: usize) -> Result<Option<CollisionAvoidance>> {
        let Some(expert) = &self.avoidance_expert else { return Ok(None) };
        if library.is_empty() {
            bail!("--avoidance-expert needs --avoidance-library TRAIN.mcap: the state library's expert data");
        }
        let config = AvoidanceConfig {
            threshold: self.avoidance_threshold,
            neighbours: self.avoidance_neighbours,
            features: self.avoidance_features.clone(),
            library_size: self.avoidance_library_size,
        };
        // The checks name the settings' keys; here they came from flags.
        config.validate().map_err(|message| {
            let flags = ["threshold", "neighbours", "features", "library_size"].iter().fold(message, |m, key| {
                m.replace(&format!("collision_avoidance.{key}"), &format!("--avoidance-{}", key.replace('_', "-")))
            });
            anyhow::Error::msg(flags)
        })?;
        let path = expert;
        let expert = Policy::from_weights(&read_weights(path)?)
            .with_context(|| format!("the expert policy {}", path.display()))?;
        let frames = expert.architecture().frames as usize;
        if frames != history_frames {
            bail!(
                "the expert policy {} reads {frames} history frames, the driven policy {history_frames}: \
                 train π_exp on expert data with as many history frames ([expert] history_frames)",
                path.display()
            );
        }
        // The library indexes the newest frame only.
        let mut states = Vec::new();
        for path in library {
            let data = cusgail_dataset::read(path)?;
            states.extend(cusgail_dataset::expert_samples(&data, &path.display().to_string(), 1)?);
        }
        let library = StateLibrary::build(&states, &config).map_err(anyhow::Error::msg)?;
        tracing::info!(states = library.len(), "collision avoidance: state library built");
        Ok(Some(CollisionAvoidance::new(expert, library, &config).map_err(anyhow::Error::msg)?))
    }
}

/// An encoded `PolicyWeights` file.
fn read_weights(path: &Path) -> Result<PolicyWeights> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    PolicyWeights::decode(bytes.as_slice())
        .with_context(|| format!("{}: not an encoded PolicyWeights message", path.display()))
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        // Colours only on a terminal: local mode and containers send logs to files.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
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
    let avoidance = args.avoidance.mechanism(library, args.history_frames)?;
    let config = RunConfig {
        learner: endpoint(&args.learner),
        transport,
        token: load_token(args.token_file.as_deref()).map_err(anyhow::Error::msg)?,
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
            latest_weights(&runtime, &endpoint(learner), &token)?
        }
        (None, None) => unreachable!("clap requires one of --weights and --learner"),
    };
    let policy = Policy::from_weights(&weights).context("the policy weights")?;
    let scenes = ExpertScenes::load(&args.data)?;
    let config = EvalConfig {
        agent_counts: args.agents,
        episodes: args.episodes,
        seed: args.seed,
        horizon_steps: horizon_steps(args.horizon_s)?,
    };
    let mut recorder = match &args.record {
        Some(path) => Some(SceneRecorder::create(path, &scenes.scenario().road, 0.0)?),
        None => None,
    };
    let frames = policy.architecture().frames as usize;
    let mut avoidance = args.avoidance.mechanism(&args.avoidance.avoidance_library, frames)?;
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
