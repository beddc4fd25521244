//! `cusgail local`: the whole system on one host. Generates the default
//! expert data if it is missing, then starts `cusgail-replay` (expert table,
//! iceoryx2 ingest), `cusgail-learner` (training the experiment) and N
//! `cusgail-actor`s as child processes on 127.0.0.1, shows progress, and
//! ends with the evaluation table on the test segment. Ctrl-C stops the
//! experiment after a checkpoint, then the processes.

use std::io::{BufRead, BufReader};
// Children get process groups of their own: a terminal's Ctrl-C reaches only
// local mode, which stops them in order (experiment first, with a checkpoint).
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use cusgail_proto::cusgail::v1::{EvaluateRequest, ExperimentRef, ExperimentState};
use indicatif::{ProgressBar, ProgressStyle};

/// The experiment local mode trains when no `--config` is given.
const DEFAULT_EXPERIMENT: &str = include_str!("../experiments/ps-gail.toml");

#[derive(Args)]
pub struct LocalArgs {
    /// Experiment config (TOML); default: experiments/ps-gail.toml (embedded).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Actor processes.
    #[arg(long, default_value_t = 2)]
    actors: u32,
    /// Simulations per actor.
    #[arg(long, default_value_t = 4)]
    sims: u32,
    /// History frames stacked per observation (replay, actors and learner agree on it).
    #[arg(long, default_value_t = 4)]
    history_frames: u32,
    /// Outputs: data, logs, checkpoints, TensorBoard, recordings.
    #[arg(long, default_value = "out/local")]
    out: PathBuf,
    /// Expert data of the training segment (generated if missing).
    #[arg(long)]
    train_data: Option<PathBuf>,
    /// Expert data of the test segment (generated if missing).
    #[arg(long)]
    test_data: Option<PathBuf>,
    /// Expert data of the validation segment (`arterial`: a third road, with
    /// the test segment's kinds of hazard but not its layout) that picks the
    /// best policy of the run (generated if missing).
    #[arg(long)]
    validation_data: Option<PathBuf>,
    /// Learner devices, e.g. cuda:0 (overrides the config's `devices`).
    #[arg(long)]
    devices: Option<String>,
    /// Training seed (overrides the config's `seed`; the evaluated episodes
    /// follow `evaluation.seed`, so runs of different seeds meet the same ones).
    #[arg(long)]
    seed: Option<u64>,
}

/// A child process, stopped (SIGTERM, then kill) when dropped.
struct Process {
    name: String,
    child: Child,
}

impl Drop for Process {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            // SIGTERM first: replay and actors shut down cleanly on it.
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
            for _ in 0..50 {
                if let Ok(Some(_)) = self.child.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            tracing::warn!(process = %self.name, "did not stop on SIGTERM; killing it");
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The workspace binary `name` beside this executable.
fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the cusgail executable")?;
    let path = exe.with_file_name(name);
    if !path.exists() {
        bail!("{} is missing: build the workspace (cargo build --release --workspace)", path.display());
    }
    Ok(path)
}

/// Starts a service that prints `listening on ADDR` first; returns it and ADDR.
fn start_service(name: &str, command: &mut Command, log: &Path) -> Result<(Process, String)> {
    let log_file = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    let mut child =
        command.stdout(Stdio::piped()).stderr(log_file).spawn().with_context(|| format!("starting {name}"))?;
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("piped")).read_line(&mut line)?;
    let process = Process { name: name.into(), child };
    let address = line
        .trim()
        .strip_prefix("listening on ")
        .with_context(|| format!("{name} did not start; see {}", log.display()))?
        .to_string();
    Ok((process, format!("http://{address}")))
}

/// Expert data that local mode generates where the user gives none.
struct DefaultData {
    file: &'static str,
    scenario: &'static str,
    minutes: f64,
    seed: u64,
}

const TRAINING_DATA: DefaultData = DefaultData { file: "merge-expert.mcap", scenario: "merge", minutes: 10.0, seed: 1 };
const TEST_DATA: DefaultData = DefaultData { file: "offramp-expert.mcap", scenario: "offramp", minutes: 5.0, seed: 2 };
/// A third road, so that the pick of a run's best policy sees the test
/// road's kinds of hazard without seeing the test road; seed 4, since its
/// 5 minutes hold no collision between expert drivers (seed 3's hold two).
const VALIDATION_DATA: DefaultData =
    DefaultData { file: "arterial-validation.mcap", scenario: "arterial", minutes: 5.0, seed: 4 };

fn ensure_data(path: &Path, data: &DefaultData) -> Result<()> {
    if path.exists() {
        return Ok(());
    }
    let DefaultData { scenario, minutes, seed, .. } = *data;
    eprintln!("generating {minutes} minutes of expert data on {scenario} → {}", path.display());
    let scenario = cusgail_sim::scenario::Scenario::load(scenario)?;
    let options = cusgail_dataset::GenerateOptions { minutes, seed, warmup_s: 120.0, scene: false };
    cusgail_dataset::generate(&scenario, &options, path, &mut |_| {})
        .with_context(|| format!("generating {}", path.display()))?;
    Ok(())
}

pub fn run(args: LocalArgs) -> Result<()> {
    if args.actors == 0 || args.sims == 0 || args.history_frames == 0 {
        bail!("--actors, --sims and --history-frames must be at least 1");
    }
    let out = &args.out;
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let default_path = |data: &DefaultData| out.join("data").join(data.file);
    let train = args.train_data.clone().unwrap_or_else(|| default_path(&TRAINING_DATA));
    let test = args.test_data.clone().unwrap_or_else(|| default_path(&TEST_DATA));
    let validation = args.validation_data.clone().unwrap_or_else(|| default_path(&VALIDATION_DATA));
    for path in [&train, &test, &validation] {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
    }
    ensure_data(&train, &TRAINING_DATA)?;
    ensure_data(&test, &TEST_DATA)?;
    ensure_data(&validation, &VALIDATION_DATA)?;

    let experiment = match &args.config {
        Some(path) => std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?,
        None => DEFAULT_EXPERIMENT.to_string(),
    };
    let experiment = local_experiment(&experiment, &test, &validation, args.devices.as_deref(), args.seed)?;
    let experiment_path = out.join("experiment.toml");
    std::fs::write(&experiment_path, &experiment)?;

    let token = random_token()?;
    let token_path = out.join("token");
    write_private(&token_path, &token)?;
    let replay_config = out.join("replay.toml");
    // One shared-memory service per run, so that runs side by side do not mix.
    let shm_service = format!("cusgail-local-{}", std::process::id());
    let batch = rollout_batch(&experiment)?;
    let replay_toml = replay_toml(&train, args.history_frames, &out.join("replay-checkpoints"), &shm_service, batch);
    std::fs::write(&replay_config, replay_toml)?;

    let (replay, replay_address) = start_service(
        "replay",
        Command::new(sibling("cusgail-replay")?)
            .args(["--config"])
            .arg(&replay_config)
            .args(["--token-file"])
            .arg(&token_path)
            .args(["--listen", "127.0.0.1:0"]),
        &logs.join("replay.log"),
    )?;
    let (learner, learner_address) = start_service(
        "learner",
        Command::new(sibling("cusgail-learner")?)
            .args(["serve", "--replay", &replay_address, "--listen", "127.0.0.1:0", "--token-file"])
            .arg(&token_path)
            .arg("--out")
            .arg(out.join("experiments"))
            .arg("--experiment")
            .arg(&experiment_path),
        &logs.join("learner.log"),
    )?;
    let mut actors = Vec::new();
    for k in 0..args.actors {
        let log = logs.join(format!("actor-{k}.log"));
        let log_file = std::fs::File::create(&log)?;
        let child = Command::new(sibling("cusgail-actor")?)
            .args(["run", "--learner", &learner_address, "--replay", &replay_address, "--transport", "shm"])
            .args(["--shm-service", &shm_service])
            .arg("--data")
            .arg(&train)
            .args(["--actor-id", &k.to_string(), "--sims", &args.sims.to_string()])
            .args(["--history-frames", &args.history_frames.to_string(), "--seed", &(k as u64 + 1).to_string()])
            .arg("--token-file")
            .arg(&token_path)
            .stdout(Stdio::null())
            .stderr(log_file)
            .process_group(0)
            .spawn()
            .context("starting an actor")?;
        actors.push(Process { name: format!("actor-{k}"), child });
    }
    eprintln!(
        "local mode: replay {replay_address}, learner {learner_address}, {} actors × {} sims; logs in {}",
        args.actors,
        args.sims,
        logs.display()
    );

    let runtime = tokio::runtime::Runtime::new()?;
    let result = runtime.block_on(follow(&learner_address, &token));
    drop(actors);
    drop(learner);
    drop(replay);
    let (status, evaluation) = result?;
    crate::exp::print_evaluation(&evaluation);
    println!("\noutputs:");
    println!("  checkpoints:  {}", status.checkpoint_dir);
    println!("  TensorBoard:  tensorboard --logdir {}", out.join("experiments").display());
    println!("  weights:      {}", out.join("experiments").join(&status.id).join("weights-latest.pb").display());
    println!("  logs:         {}", logs.display());
    Ok(())
}

/// Shows progress until the experiment ends (or Ctrl-C stops it), then
/// evaluates its final policy on the test segment.
async fn follow(
    learner: &str,
    token: &str,
) -> Result<(cusgail_proto::cusgail::v1::ExperimentStatus, cusgail_proto::cusgail::v1::EvaluateResponse)> {
    let mut control = crate::exp::connect(learner, token).await?;
    let status = control.get_status(ExperimentRef::default()).await?.into_inner();
    let id = status.id.clone();
    let bar = ProgressBar::new_spinner().with_style(ProgressStyle::with_template("{spinner} [{elapsed}] {msg}")?);
    bar.enable_steady_tick(Duration::from_millis(200));
    let mut updates = control.stream_metrics(ExperimentRef { id: id.clone() }).await?.into_inner();
    let mut stopping = false;
    // Validation runs every few iterations; its last loss stays on the line.
    let mut validation_loss = None;
    loop {
        tokio::select! {
            update = updates.message() => match update? {
                Some(update) => {
                    let get = |tag: &str| update.scalars.iter().find(|s| s.tag == tag).map(|s| s.value);
                    let mut message = format!("iteration {}", update.iteration);
                    for (tag, label) in [
                        ("perf/env_steps_per_s", "env steps/s"),
                        ("curriculum/controlled_agents", "agents/sim"),
                        ("discriminator/accuracy", "D accuracy"),
                        ("rollout/reward_mean", "reward"),
                        ("rollout/terminal_per_agent_episode", "crashes/episode"),
                        ("bc/action_rmse", "BC action RMSE"),
                    ] {
                        if let Some(v) = get(tag) {
                            message.push_str(&format!(" · {label} {v:.3}"));
                        }
                    }
                    validation_loss = get("validation/loss").or(validation_loss);
                    if let Some(loss) = validation_loss {
                        message.push_str(&format!(" · validation loss {loss:.3}"));
                    }
                    bar.set_message(message);
                }
                None => break,
            },
            _ = tokio::signal::ctrl_c(), if !stopping => {
                bar.suspend(|| eprintln!("Ctrl-C: stopping the experiment after a checkpoint"));
                control.stop(ExperimentRef { id: id.clone() }).await?;
                stopping = true;
            }
        }
    }
    let status = loop {
        let status = control.get_status(ExperimentRef { id: id.clone() }).await?.into_inner();
        match ExperimentState::try_from(status.state) {
            Ok(ExperimentState::Stopped) => break status,
            Ok(ExperimentState::Failed) => bail!("the experiment failed: {}", status.error),
            _ => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    };
    bar.finish_with_message(format!("finished at iteration {}", status.iteration));
    eprintln!("evaluating the run's policy (its best on validation, if validated) on the test segment…");
    let request = EvaluateRequest { id: id.clone(), best: true, ..Default::default() };
    let evaluation = control.evaluate(request).await?.into_inner();
    Ok((status, evaluation))
}

/// A fresh bearer token; a failure to read randomness is an error, never a
/// guessable token.
fn random_token() -> Result<String> {
    let mut bytes = [0u8; 24];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut bytes))
        .context("reading /dev/urandom for the run's token")?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

fn write_private(path: &Path, text: &str) -> Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("writing {}", path.display()))?;
    std::io::Write::write_all(&mut file, text.as_bytes())?;
    Ok(())
}

/// Replay's config: the expert table, shared-memory ingest, and a rollout
/// table that holds actors at most one batch ahead of the learner (samples
/// per insert 1), so that on a small host the CPU goes to learning rather
/// than to rollouts that would go stale.
fn replay_toml(train: &Path, history_frames: u32, checkpoints: &Path, shm_service: &str, batch: u64) -> String {
    format!(
        "# Written by `cusgail local`.\n\
         checkpoint_dir = {checkpoints:?}\n\
         checkpoint_every_s = 300.0\n\
         [expert]\nfiles = [{train:?}]\nhistory_frames = {history_frames}\n\
         [rollout]\nmax_policy_lag = 1\nsamples_per_insert = 1.0\nmin_size = {batch}\nerror_buffer = {batch}.0\n\
         [shm]\nenabled = true\nservice = {shm_service:?}\n",
        checkpoints = checkpoints.display().to_string(),
        train = train.display().to_string(),
    )
}

/// `rollout.batch` of the experiment (the learner's default when not set).
fn rollout_batch(experiment: &str) -> Result<u64> {
    let table: toml::Table = experiment.parse()?;
    Ok(table.get("rollout").and_then(|r| r.get("batch")).and_then(|b| b.as_integer()).unwrap_or(4096).max(1) as u64)
}

/// The experiment TOML with local mode's test and validation data (and
/// devices and seed, if given).
fn local_experiment(
    text: &str,
    test: &Path,
    validation: &Path,
    devices: Option<&str>,
    seed: Option<u64>,
) -> Result<String> {
    let mut table: toml::Table = text.parse().context("the experiment config is not valid TOML")?;
    let evaluation = table.entry("evaluation").or_insert_with(|| toml::Value::Table(Default::default()));
    let toml::Value::Table(evaluation) = evaluation else { bail!("experiment: `evaluation` must be a table") };
    evaluation.insert("data".into(), toml::Value::String(test.display().to_string()));
    evaluation.insert("validation_data".into(), toml::Value::String(validation.display().to_string()));
    if let Some(devices) = devices {
        table.insert("devices".into(), toml::Value::String(devices.into()));
    }
    if let Some(seed) = seed {
        let seed = i64::try_from(seed).context("--seed must fit TOML's 64-bit signed integers")?;
        table.insert("seed".into(), toml::Value::Integer(seed));
    }
    Ok(toml::to_string(&table)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_experiment_sets_the_data_and_only_the_overrides_given() {
        let config = "name = \"x\"\nseed = 1\n[evaluation]\nseed = 1\nepisodes = 3\n";
        let (test, validation) = (Path::new("t.mcap"), Path::new("v.mcap"));
        let same: toml::Table = local_experiment(config, test, validation, None, None).unwrap().parse().unwrap();
        assert_eq!(same["seed"].as_integer(), Some(1));
        assert!(same.get("devices").is_none());
        let evaluation = same["evaluation"].as_table().unwrap();
        assert_eq!(evaluation["data"].as_str(), Some("t.mcap"));
        assert_eq!(evaluation["validation_data"].as_str(), Some("v.mcap"));
        assert_eq!(evaluation["episodes"].as_integer(), Some(3));

        let changed: toml::Table =
            local_experiment(config, test, validation, Some("cuda:0"), Some(4)).unwrap().parse().unwrap();
        assert_eq!(changed["seed"].as_integer(), Some(4));
        assert_eq!(changed["devices"].as_str(), Some("cuda:0"));
        assert_eq!(changed["evaluation"]["seed"].as_integer(), Some(1), "the evaluated episodes stay");
        assert!(local_experiment(config, test, validation, None, Some(u64::MAX)).is_err());
    }

    /// Expert drivers that crash into each other would teach crashing and
    /// make the oracle row fail; every default data set is free of them.
    #[test]
    fn default_data_sets_hold_no_collision_between_experts() {
        let dir = tempfile::tempdir().unwrap();
        for data in [TRAINING_DATA, TEST_DATA, VALIDATION_DATA] {
            let path = dir.path().join(data.file);
            ensure_data(&path, &data).unwrap();
            let summary = cusgail_dataset::Summary::of(&cusgail_dataset::read(&path).unwrap());
            assert_eq!(summary.departures.get("collision"), None, "{}: {:?}", data.scenario, summary.departures);
            assert!(summary.departures.get("reached_end").is_some_and(|&n| n > 50), "{:?}", summary.departures);
        }
    }
}
