//! `cusgail local`: the whole system on one host. Generates the default
//! expert data if it is missing, then starts `cusgail-replay` (expert table,
//! iceoryx2 ingest), `cusgail-learner` (training the experiment) and N
//! `cusgail-actor`s as child processes on 127.0.0.1, shows progress, and
//! ends with the evaluation table on the test segment (and, asked, on the
//! training road), also written to `OUT/result.json` for scripts.
//!
//! The lifecycle: the experiment file is validated (by the learner's own
//! `check`) before any data is generated or process started. Children run
//! in process groups of their own and die with local mode
//! ([`ChildProcess`]). SIGINT (a terminal's Ctrl-C) stops the experiment
//! after a checkpoint and evaluates it; SIGTERM and SIGHUP do the same but
//! give the evaluation at most [`EVALUATION_DEADLINE`]; then the children
//! stop in order (actors, learner, replay) and local mode exits 0. A second
//! signal while stopping stops every child at once (exit 128 + signal). A
//! child that dies unexpectedly ends the run with one line saying which,
//! how, and the end of its log.

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use cusgail_proto::cusgail::v1::{
    EvaluateRequest, EvaluateResponse, ExperimentRef, ExperimentState, ExperimentStatus, MetricsUpdate,
};
use cusgail_proto::signal::{StopSignal, StopSignals};
use indicatif::{ProgressBar, ProgressStyle};

use crate::process::{ChildProcess, random_token, sibling};
use cusgail_dataset::synthesis::SynthesisConfig;

/// The experiment local mode trains when no `--config` is given.
const DEFAULT_EXPERIMENT: &str = include_str!("../experiments/ps-gail.toml");

/// How long the evaluation may take after SIGTERM or SIGHUP (which usually
/// come from something that will not wait long: a closing terminal,
/// systemd, a CI runner); after it, the run ends with its checkpoint only.
pub const EVALUATION_DEADLINE: Duration = Duration::from_secs(20);

/// How long each kind of child gets to stop cleanly before it is killed;
/// the learner and replay write checkpoints.
const ACTOR_GRACE: Duration = Duration::from_secs(15);
const SERVICE_GRACE: Duration = Duration::from_secs(70);
/// After a second stop signal: everything at once, killed after this.
const HURRY_GRACE: Duration = Duration::from_secs(2);
/// How long a service may take to print `listening on ADDR`.
const START_TIMEOUT: Duration = Duration::from_secs(600);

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
    /// Where the default data sets are kept, generated if missing (default:
    /// OUT/data); runs that share it train and test on the same data.
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Expert data of a training segment; repeat it for several (default:
    /// `merge` and `interchange`, generated if missing). The driver
    /// classifier is fitted on the first and labels the others.
    #[arg(long)]
    train_data: Vec<PathBuf>,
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
    /// DSD settings (a `cusgail data synthesize --config` file) for the
    /// synthesized samples of an experiment with `[dsd] weight` above 0.
    #[arg(long)]
    dsd_config: Option<PathBuf>,
    /// Lock-step mode: the actors, replay and the learner take turns, so
    /// that the seed alone decides the run (the same weights, metrics and
    /// evaluation on every run on this machine); slower. Sets the
    /// experiment's `[lockstep] actors` to --actors and drops its
    /// `max_duration_s` (a wall-clock limit ends each run elsewhere).
    #[arg(long)]
    lockstep: bool,
    /// Also evaluate the run's policy on the first training road (after the
    /// test segment), for tables that compare the two as seed 000's do.
    #[arg(long)]
    evaluate_training: bool,
}

/// Starts a service that prints `listening on ADDR` first; returns it and
/// its address as a URL.
fn start_service(name: &str, command: &mut Command, log: &Path) -> Result<(ChildProcess, String)> {
    let log_file = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    command.stdout(Stdio::piped()).stderr(log_file);
    let mut process = ChildProcess::spawn(name, command, Some(log))?;
    let line = process.read_line(START_TIMEOUT)?;
    let address = line
        .trim()
        .strip_prefix("listening on ")
        .with_context(|| format!("{name} printed {line:?} instead of `listening on ADDR`; see {}", log.display()))?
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
/// The second training road, with the diverge, exit lane and signal that
/// CIL's branches for the test road's commands learn from.
const TRAINING_DATA_2: DefaultData =
    DefaultData { file: "interchange-expert.mcap", scenario: "interchange", minutes: 5.0, seed: 5 };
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
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let DefaultData { scenario, minutes, seed, .. } = *data;
    eprintln!("generating {minutes} minutes of expert data on {scenario} → {}", path.display());
    let scenario = cusgail_sim::scenario::Scenario::load(scenario)?;
    let options = cusgail_dataset::GenerateOptions { minutes, seed, warmup_s: 120.0, scene: false };
    cusgail_dataset::generate(&scenario, &options, path, &mut |_| {})
        .with_context(|| format!("generating {}", path.display()))?;
    Ok(())
}

/// Makes local mode's default data sets in `data_dir` (generated where
/// missing, styles classified) as a run without data flags would, so that
/// runs started side by side find them made.
pub(crate) fn prepare_default_data(data_dir: &Path) -> Result<()> {
    let path = |data: &DefaultData| data_dir.join(data.file);
    for data in [&TRAINING_DATA, &TRAINING_DATA_2, &TEST_DATA, &VALIDATION_DATA] {
        ensure_data(&path(data), data)?;
    }
    let others = [path(&TRAINING_DATA_2), path(&TEST_DATA), path(&VALIDATION_DATA)];
    ensure_classified(&path(&TRAINING_DATA), &others.iter().map(PathBuf::as_path).collect::<Vec<_>>())
}

/// Gives every data set the driver classifier's styles: fitted on the
/// training data where it has none, and that model's labels on the others
/// (relabelled if they carry another model's). Each file is read once.
fn ensure_classified(train: &Path, others: &[&Path]) -> Result<()> {
    use cusgail_dataset::styles::{self, StyleModel};
    let data = cusgail_dataset::read(train)?;
    let classification = match data.styles {
        Some(classification) => classification,
        None => {
            eprintln!("classifying driver styles of {} (k-means)", train.display());
            let classification = styles::fit(&data, &train.display().to_string(), &Default::default())?;
            styles::write_classification(train, &classification)?;
            classification
        }
    };
    let proto = classification.model.context("a stored classification has its model")?;
    let model = StyleModel::from_proto(&proto).map_err(anyhow::Error::msg)?;
    for &other in others {
        let data = cusgail_dataset::read(other)?;
        if data.styles.as_ref().and_then(|s| s.model.as_ref()) != Some(&proto) {
            eprintln!("labelling driver styles of {} with the classifier of {}", other.display(), train.display());
            styles::write_classification(other, &model.classify(&data, &other.display().to_string())?)?;
        }
    }
    Ok(())
}

pub fn run(args: LocalArgs) -> Result<ExitCode> {
    if args.actors == 0 || args.sims == 0 || args.history_frames == 0 {
        bail!("--actors, --sims and --history-frames must be at least 1");
    }
    let binaries = [sibling("cusgail-replay")?, sibling("cusgail-learner")?, sibling("cusgail-actor")?];
    let [replay_binary, learner_binary, actor_binary] = &binaries;
    let out = &args.out;
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;

    // Everything the learner would refuse is refused before minutes of data
    // generation: the user's file as written, then with local mode's changes.
    let experiment = match &args.config {
        Some(path) => {
            check_experiment(learner_binary, path)?;
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?
        }
        None => DEFAULT_EXPERIMENT.to_string(),
    };
    let data_dir = args.data_dir.clone().unwrap_or_else(|| out.join("data"));
    let default_path = |data: &DefaultData| data_dir.join(data.file);
    let (train, generated_train) = if args.train_data.is_empty() {
        (vec![default_path(&TRAINING_DATA), default_path(&TRAINING_DATA_2)], vec![&TRAINING_DATA, &TRAINING_DATA_2])
    } else {
        (args.train_data.clone(), Vec::new())
    };
    let test = args.test_data.clone().unwrap_or_else(|| default_path(&TEST_DATA));
    let validation = args.validation_data.clone().unwrap_or_else(|| default_path(&VALIDATION_DATA));
    let overrides = Overrides {
        devices: args.devices.as_deref(),
        seed: args.seed,
        lockstep_actors: args.lockstep.then_some(args.actors),
    };
    let experiment = local_experiment(&experiment, &test, &validation, &overrides)?;
    let experiment_path = out.join("experiment.toml");
    std::fs::write(&experiment_path, &experiment).with_context(|| format!("writing {}", experiment_path.display()))?;
    check_experiment(learner_binary, &experiment_path)?;
    // DSD's settings, where the experiment draws on synthesized samples.
    let dsd = match (dsd_weight(&experiment)? > 0.0, &args.dsd_config) {
        (false, Some(_)) => {
            bail!("--dsd-config: the experiment has no `[dsd] weight` above 0, so no samples are synthesized")
        }
        (false, None) => None,
        (true, None) => Some(SynthesisConfig::default()),
        (true, Some(path)) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            Some(SynthesisConfig::from_toml(&text, &path.display().to_string()).map_err(anyhow::Error::msg)?)
        }
    };

    for (path, data) in train.iter().zip(&generated_train) {
        ensure_data(path, data)?;
    }
    if let Some(missing) = train.iter().find(|p| !p.exists()) {
        bail!("--train-data {}: no such file", missing.display());
    }
    ensure_data(&test, &TEST_DATA)?;
    ensure_data(&validation, &VALIDATION_DATA)?;
    let others: Vec<&Path> =
        train[1..].iter().map(PathBuf::as_path).chain([test.as_path(), validation.as_path()]).collect();
    ensure_classified(&train[0], &others)?;
    let mut expert_files = train.clone();
    if let Some(config) = &dsd {
        for source in &train {
            expert_files.push(ensure_synthesized(source, &data_dir, config)?);
        }
    }

    let token = random_token()?;
    let token_path = out.join("token");
    write_private(&token_path, &token)?;
    let replay_config = out.join("replay.toml");
    // One shared-memory service per run, so that runs side by side do not mix.
    let shm_service = format!("cusgail-local-{}", std::process::id());
    let batch = rollout_batch(&experiment)?;
    let replay_toml =
        replay_toml(&expert_files, args.history_frames, &out.join("replay-checkpoints"), &shm_service, batch);
    std::fs::write(&replay_config, replay_toml)?;

    let runtime = tokio::runtime::Runtime::new()?;
    // From here on a stop signal no longer kills local mode: it is handled.
    let mut signals = runtime.block_on(forward_signals())?;
    let mut children = Children::default();
    // Children are spawned here, on the main thread, which lives as long as
    // local mode (their death signal follows the thread that forked them).
    let (replay, replay_address) = start_service(
        "replay",
        Command::new(replay_binary)
            .args(["--config"])
            .arg(&replay_config)
            .args(["--token-file"])
            .arg(&token_path)
            .args(["--listen", "127.0.0.1:0"]),
        &logs.join("replay.log"),
    )?;
    children.services.push(replay);
    let (learner, learner_address) = start_service(
        "learner",
        Command::new(learner_binary)
            .args(["serve", "--replay", &replay_address, "--listen", "127.0.0.1:0", "--token-file"])
            .arg(&token_path)
            .arg("--out")
            .arg(out.join("experiments"))
            .arg("--experiment")
            .arg(&experiment_path),
        &logs.join("learner.log"),
    )?;
    // Stopped before replay: the learner's last iteration may still sample.
    children.services.insert(0, learner);
    for k in 0..args.actors {
        let log = logs.join(format!("actor-{k}.log"));
        let log_file = std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let mut command = Command::new(actor_binary);
        command
            .args(["run", "--learner", &learner_address, "--replay", &replay_address, "--transport", "shm"])
            .args(["--shm-service", &shm_service])
            .args(train.iter().flat_map(|path| [std::ffi::OsStr::new("--data"), path.as_os_str()]))
            .args(["--actor-id", &k.to_string(), "--sims", &args.sims.to_string()])
            .args(["--history-frames", &args.history_frames.to_string(), "--seed", &(k as u64 + 1).to_string()])
            .arg("--token-file")
            .arg(&token_path)
            .stdout(Stdio::null())
            .stderr(log_file);
        children.actors.push(ChildProcess::spawn(format!("actor-{k}"), &mut command, Some(&log))?);
    }
    eprintln!(
        "local mode: replay {replay_address}, learner {learner_address}, {} actors × {} sims; logs in {}",
        args.actors,
        args.sims,
        logs.display()
    );

    let training_road = args.evaluate_training.then(|| train[0].as_path());
    let outcome = runtime.block_on(supervise(&learner_address, &token, training_road, &mut children, &mut signals));
    let hurry = signals.into_hurry();
    match outcome {
        Ok(finished) => {
            for evaluation in std::iter::once(&finished.evaluation).chain(&finished.training_evaluation) {
                match evaluation {
                    Ok(evaluation) => crate::exp::print_evaluation(evaluation),
                    Err(skipped) => say(&format!("no evaluation: {skipped}")),
                }
            }
            let status = &finished.status;
            let written = write_result(out, &finished);
            say("\noutputs:");
            say(&format!("  checkpoints:  {}", status.checkpoint_dir));
            say(&format!("  TensorBoard:  tensorboard --logdir {}", out.join("experiments").display()));
            let weights = out.join("experiments").join(&status.id);
            say(&format!("  weights:      {}", weights.join("weights-latest.pb").display()));
            say(&format!("  logs:         {}", logs.display()));
            say(&format!("  result:       {}", out.join("result.json").display()));
            children.stop_in_order(&hurry);
            written?;
            Ok(ExitCode::SUCCESS)
        }
        Err(Ended::Aborted(signal)) => {
            eprintln_lossy(&format!("{}: stopping every process now", signal.name()));
            children.stop_at_once();
            Ok(ExitCode::from(128 + signal_number(signal) as u8))
        }
        Err(Ended::Failed(error)) => {
            children.stop_in_order(&hurry);
            Err(error)
        }
    }
}

/// Prints a line to stdout, ignoring a closed terminal (after SIGHUP the
/// run still stops cleanly even though nobody reads it).
fn say(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stdout(), "{line}");
}

fn signal_number(signal: StopSignal) -> libc::c_int {
    match signal {
        StopSignal::Interrupt => libc::SIGINT,
        StopSignal::Terminate => libc::SIGTERM,
        StopSignal::Hangup => libc::SIGHUP,
    }
}

/// Runs `cusgail-learner check` on an experiment file: its error, naming
/// the file and the key, becomes local mode's.
/// Has the learner check `experiment` (`cusgail-learner check`), with its first error line.
pub(crate) fn check_experiment(learner: &Path, experiment: &Path) -> Result<()> {
    let checked = Command::new(learner)
        .args(["check", "--experiment"])
        .arg(experiment)
        .stdin(Stdio::null())
        .output()
        .context("running cusgail-learner check")?;
    if !checked.status.success() {
        // The learner's error (which may run over several lines, as TOML's
        // do), without the log lines before it.
        let stderr = String::from_utf8_lossy(&checked.stderr);
        let line_start = |&(at, _): &(usize, &str)| at == 0 || stderr.as_bytes()[at - 1] == b'\n';
        let last_error = stderr.match_indices("error: ").filter(line_start).last();
        let message = last_error.map_or(stderr.trim(), |(at, _)| stderr[at + "error: ".len()..].trim());
        bail!("{message}");
    }
    Ok(())
}

/// Local mode's children: the services (learner, then replay) and the actors.
#[derive(Default)]
struct Children {
    services: Vec<ChildProcess>,
    actors: Vec<ChildProcess>,
}

impl Children {
    fn all(&mut self) -> impl Iterator<Item = &mut ChildProcess> {
        self.actors.iter_mut().chain(self.services.iter_mut())
    }

    /// The first child that has exited, as an error that says which and how.
    fn check(&mut self) -> Result<()> {
        for child in self.all() {
            if let Some(status) = child.try_exited() {
                bail!("the {} process (pid {}) {}", child.name(), child.pid(), child.death(status));
            }
        }
        Ok(())
    }

    /// Actors first (they flush their last samples), then the learner (its
    /// checkpoint), then replay (its checkpoint), each with SIGTERM; a stop
    /// signal meanwhile (`hurry`) turns the rest into [`Self::stop_at_once`].
    /// One that died already was reported as the run's error.
    fn stop_in_order(&mut self, hurry: &std::sync::atomic::AtomicBool) {
        let mut actors: Vec<&mut ChildProcess> = self.actors.iter_mut().filter_map(still_running).collect();
        for actor in actors.iter_mut() {
            actor.signal(libc::SIGTERM);
        }
        let mut stopped: Vec<_> = actors.into_iter().map(|actor| stop_watching(actor, ACTOR_GRACE, hurry)).collect();
        for service in self.services.iter_mut().filter_map(still_running) {
            service.signal(libc::SIGTERM);
            stopped.push(stop_watching(service, SERVICE_GRACE, hurry));
        }
        for (name, status, killed) in stopped {
            if killed || !status.success() {
                let how = if killed { "was killed after its grace period".to_string() } else { status.to_string() };
                tracing::warn!(process = %name, "did not stop cleanly: {how}");
            }
        }
    }

    /// Every child at once: SIGTERM, then SIGKILL after [`HURRY_GRACE`].
    fn stop_at_once(&mut self) {
        for child in self.all() {
            child.signal(libc::SIGTERM);
        }
        for child in self.all() {
            child.wait_or_kill(HURRY_GRACE);
        }
    }
}

fn still_running(child: &mut ChildProcess) -> Option<&mut ChildProcess> {
    child.try_exited().is_none().then_some(child)
}

/// Waits for `child` up to `grace`, or up to [`HURRY_GRACE`] once `hurry` is
/// set; its name, status and whether it had to be killed.
fn stop_watching(
    child: &mut ChildProcess,
    grace: Duration,
    hurry: &std::sync::atomic::AtomicBool,
) -> (String, std::process::ExitStatus, bool) {
    let deadline = std::time::Instant::now() + grace;
    loop {
        if let Some(status) = child.try_exited() {
            return (child.name().to_string(), status, false);
        }
        if hurry.load(std::sync::atomic::Ordering::SeqCst) || std::time::Instant::now() >= deadline {
            let (status, killed) = child.wait_or_kill(HURRY_GRACE);
            return (child.name().to_string(), status, killed);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Stop signals as they arrive, and a flag that is set by every one once
/// the supervision loop has ended ([`Self::into_hurry`]): the children's
/// stop then hurries.
struct Signals {
    received: tokio::sync::mpsc::UnboundedReceiver<StopSignal>,
    hurry: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl Signals {
    /// Stops delivering signals to the supervision loop: from here on each
    /// sets the hurry flag, as does one that came since the loop ended.
    fn into_hurry(mut self) -> std::sync::Arc<std::sync::atomic::AtomicBool> {
        if self.received.try_recv().is_ok() {
            self.hurry.store(true, std::sync::atomic::Ordering::SeqCst);
        }
        self.hurry
    }
}

async fn forward_signals() -> Result<Signals> {
    let mut handlers = StopSignals::install().context("installing the signal handlers")?;
    let (sender, received) = tokio::sync::mpsc::unbounded_channel();
    let hurry = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let hurry_flag = hurry.clone();
    tokio::spawn(async move {
        loop {
            let signal = handlers.next().await;
            if sender.send(signal).is_err() {
                hurry_flag.store(true, std::sync::atomic::Ordering::SeqCst);
            }
        }
    });
    Ok(Signals { received, hurry })
}

/// How a run that did not finish normally ended.
enum Ended {
    /// A second stop signal: stop everything now.
    Aborted(StopSignal),
    Failed(anyhow::Error),
}

impl From<anyhow::Error> for Ended {
    fn from(error: anyhow::Error) -> Self {
        Self::Failed(error)
    }
}

/// A run that ended by itself or by a requested stop.
struct Finished {
    status: ExperimentStatus,
    /// The test segment's table, or why there is none.
    evaluation: std::result::Result<EvaluateResponse, String>,
    /// The training road's, where it was asked for and the run was not
    /// stopped by a signal.
    training_evaluation: Option<std::result::Result<EvaluateResponse, String>>,
}

/// What came first while waiting for some work.
enum Watched<T> {
    Done(T),
    Signal(StopSignal),
}

/// Runs `work` while watching the stop signals and the children: a child's
/// exit, or an error of `work` explained by a child's exit, ends the run
/// with that child's report.
async fn watching<T>(
    children: &mut Children,
    signals: &mut Signals,
    work: impl std::future::Future<Output = Result<T>>,
) -> std::result::Result<Watched<T>, Ended> {
    let mut every = tokio::time::interval(Duration::from_millis(250));
    tokio::pin!(work);
    loop {
        tokio::select! {
            done = &mut work => return match done {
                Ok(value) => Ok(Watched::Done(value)),
                Err(error) => {
                    // A dying service breaks its connections a moment
                    // before it can be reaped: wait a little for its status.
                    for _ in 0..20 {
                        children.check()?;
                        tokio::time::sleep(Duration::from_millis(100)).await;
                    }
                    Err(error.into())
                }
            },
            Some(signal) = signals.received.recv() => return Ok(Watched::Signal(signal)),
            _ = every.tick() => children.check()?,
        }
    }
}

/// Follows the experiment until it ends by itself or a stop signal stops it
/// (after a checkpoint), showing progress, then evaluates the run's policy
/// on the test segment.
async fn supervise(
    learner: &str,
    token: &str,
    training_data: Option<&Path>,
    children: &mut Children,
    signals: &mut Signals,
) -> std::result::Result<Finished, Ended> {
    // A stop signal during any call before the metrics loop is noted there
    // and sent by it; a second one aborts.
    let mut stop_signal: Option<StopSignal> = None;
    let mut control =
        noting_stop(children, signals, &mut stop_signal, crate::exp::connect(learner, token, None)).await?;
    let status = rpc(children, signals, &mut stop_signal, control.get_status(ExperimentRef::default())).await?;
    let id = ExperimentRef { id: status.id.clone() };
    let bar = ProgressBar::new_spinner()
        .with_style(ProgressStyle::with_template("{spinner} [{elapsed}] {msg}").expect("a valid template"));
    bar.enable_steady_tick(Duration::from_millis(200));
    let mut updates = rpc(children, signals, &mut stop_signal, control.stream_metrics(id.clone())).await?;
    let mut line = ProgressLine::default();
    // Whether the stop asked for (a signal during any call so far) was sent.
    let mut stop_sent = false;
    loop {
        if let Some(signal) = stop_signal.filter(|_| !stop_sent) {
            let message = format!(
                "{}: stopping the experiment after a checkpoint, then {} (again: stop at once)",
                signal.name(),
                if signal == StopSignal::Interrupt {
                    "the evaluation".to_string()
                } else {
                    format!("the evaluation if it takes under {} s", EVALUATION_DEADLINE.as_secs())
                }
            );
            bar.suspend(|| eprintln_lossy(&message));
            stop_sent = true;
            rpc(children, signals, &mut stop_signal, control.stop(id.clone())).await?;
        }
        let next = async { updates.message().await.context("the learner's metrics stream") };
        match watching(children, signals, next).await? {
            Watched::Done(Some(update)) => bar.set_message(line.show(&update)),
            Watched::Done(None) => break,
            Watched::Signal(signal) if stop_signal.is_some() => {
                bar.abandon();
                return Err(Ended::Aborted(signal));
            }
            Watched::Signal(signal) => stop_signal = Some(signal),
        }
    }
    let status = loop {
        let status = rpc(children, signals, &mut stop_signal, control.get_status(id.clone())).await?;
        match ExperimentState::try_from(status.state) {
            Ok(ExperimentState::Stopped) => break status,
            Ok(ExperimentState::Failed) => {
                return Err(anyhow::anyhow!("the experiment failed: {}", status.error).into());
            }
            _ => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    };
    bar.finish_with_message(format!("finished at iteration {}", status.iteration));
    if status.policy_version == 0 {
        // Stopped before the first policy (e.g. while π_exp trained): a resume goes on from the checkpoint.
        let evaluation =
            Err("the experiment stopped before it published a policy; the checkpoint holds the run".into());
        return Ok(Finished { status, evaluation, training_evaluation: None });
    }
    eprintln_lossy("evaluating the run's policy (its best on validation, if validated) on the test segment…");
    let deadline = match stop_signal {
        Some(StopSignal::Terminate | StopSignal::Hangup) => EVALUATION_DEADLINE,
        _ => Duration::MAX,
    };
    // In a hurry (SIGTERM, SIGHUP) the papers' metrics only: the realism
    // score's rollouts take longer than the deadline allows.
    let realism_rollouts = (deadline != Duration::MAX).then_some(0);
    let mut evaluate_on = async |scenario: String, stop_signal: Option<StopSignal>| {
        let request =
            EvaluateRequest { id: id.id.clone(), best: true, scenario, realism_rollouts, ..Default::default() };
        let evaluate = async {
            match tokio::time::timeout(deadline, control.evaluate(request)).await {
                Ok(answer) => Ok(Ok(answer.context("evaluating")?.into_inner())),
                Err(_) => Ok(Err(format!(
                    "it did not finish within {} s of {}; the checkpoint holds the run",
                    deadline.as_secs(),
                    stop_signal.map_or("the stop", StopSignal::name)
                ))),
            }
        };
        match watching(children, signals, evaluate).await? {
            Watched::Done(evaluation) => Ok((evaluation, None)),
            Watched::Signal(signal) if stop_signal.is_some() => Err(Ended::Aborted(signal)),
            Watched::Signal(signal) => Ok((
                Err(format!("{} during the evaluation; the checkpoint holds the run", signal.name())),
                Some(signal),
            )),
        }
    };
    let (evaluation, interrupted) = evaluate_on(String::new(), stop_signal).await?;
    let stop_signal = stop_signal.or(interrupted);
    let training_evaluation = match training_data {
        Some(data) if stop_signal.is_none() => {
            eprintln_lossy(&format!("evaluating it on the training road ({})…", data.display()));
            Some(evaluate_on(data.display().to_string(), None).await?.0)
        }
        _ => None,
    };
    Ok(Finished { status, evaluation, training_evaluation })
}

/// `OUT/result.json`: the run's outcome for scripts and `cusgail study` —
/// the experiment, its last iteration and policy version, and each
/// evaluation's table (`cusgail_policy::evaluate::json`) or why it is missing.
fn write_result(out: &Path, finished: &Finished) -> Result<()> {
    let evaluation = |outcome: &std::result::Result<EvaluateResponse, String>| match outcome {
        Ok(e) => {
            let (oracle, rows): (Vec<_>, Vec<_>) = e.rows.iter().cloned().partition(|r| r.agents == 0);
            let mut table = cusgail_policy::evaluate::json(&rows, oracle.first());
            table["data"] = e.scenario.clone().into();
            table["policy_version"] = e.policy_version.into();
            table["best_on_validation"] = e.best_on_validation.into();
            table
        }
        Err(missing) => serde_json::json!({ "missing": missing }),
    };
    let status = &finished.status;
    let result = serde_json::json!({
        "experiment": status.id,
        "algorithm": status.algorithm,
        "iteration": status.iteration,
        "policy_version": status.policy_version,
        "env_steps": status.env_steps,
        "test": evaluation(&finished.evaluation),
        "training": finished.training_evaluation.as_ref().map(evaluation),
    });
    let path = out.join("result.json");
    cusgail_dataset::atomic::write_file(&path, &serde_json::to_vec_pretty(&result).expect("serialisable"))
        .with_context(|| format!("writing {}", path.display()))
}

/// `work` under [`watching`], to its end. A stop signal meanwhile is noted
/// as the stop request (the metrics loop of [`supervise`] sends it), or
/// aborts if one came before.
async fn noting_stop<T>(
    children: &mut Children,
    signals: &mut Signals,
    stop_signal: &mut Option<StopSignal>,
    work: impl std::future::Future<Output = Result<T>>,
) -> std::result::Result<T, Ended> {
    tokio::pin!(work);
    loop {
        match watching(children, signals, &mut work).await? {
            Watched::Done(value) => return Ok(value),
            Watched::Signal(signal) if stop_signal.is_some() => return Err(Ended::Aborted(signal)),
            Watched::Signal(signal) => *stop_signal = Some(signal),
        }
    }
}

/// A control call under [`noting_stop`].
async fn rpc<T>(
    children: &mut Children,
    signals: &mut Signals,
    stop_signal: &mut Option<StopSignal>,
    call: impl std::future::Future<Output = std::result::Result<tonic::Response<T>, tonic::Status>>,
) -> std::result::Result<T, Ended> {
    let call = async { call.await.map(tonic::Response::into_inner).context("the learner's control service") };
    noting_stop(children, signals, stop_signal, call).await
}

fn eprintln_lossy(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "{line}");
}

/// The progress line: iteration and the run's main figures, with the last
/// validation loss kept (validation runs every few iterations).
#[derive(Default)]
struct ProgressLine {
    validation_loss: Option<f64>,
}

impl ProgressLine {
    fn show(&mut self, update: &MetricsUpdate) -> String {
        let get = |tag: &str| update.scalars.iter().find(|s| s.tag == tag).map(|s| s.value);
        let mut message = format!("iteration {}", update.iteration);
        // (tag, label, decimals): counts and rates as integers.
        for (tag, label, decimals) in [
            ("perf/env_steps_per_s", "env steps/s", 0),
            ("curriculum/controlled_agents", "agents/sim", 0),
            ("discriminator/accuracy", "D accuracy", 3),
            ("rollout/reward_mean", "reward", 3),
            ("rollout/terminal_per_agent_episode", "crashes/episode", 3),
            ("bc/action_rmse", "BC action RMSE", 3),
        ] {
            if let Some(v) = get(tag) {
                message.push_str(&format!(" · {label} {v:.decimals$}"));
            }
        }
        self.validation_loss = get("validation/loss").or(self.validation_loss);
        if let Some(loss) = self.validation_loss {
            message.push_str(&format!(" · validation loss {loss:.3}"));
        }
        message
    }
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
fn replay_toml(train: &[PathBuf], history_frames: u32, checkpoints: &Path, shm_service: &str, batch: u64) -> String {
    let train: Vec<String> = train.iter().map(|p| p.display().to_string()).collect();
    format!(
        "# Written by `cusgail local`.\n\
         checkpoint_dir = {checkpoints:?}\n\
         checkpoint_every_s = 300.0\n\
         [expert]\nfiles = {train:?}\nhistory_frames = {history_frames}\n\
         [rollout]\nmax_policy_lag = 1\nsamples_per_insert = 1.0\nmin_size = {batch}\nerror_buffer = {batch}.0\n\
         capacity = {capacity}\n\
         [shm]\nenabled = true\nservice = {shm_service:?}\n",
        checkpoints = checkpoints.display().to_string(),
        // The rate limiter lets at most min_size + error_buffer = 2 batches
        // in; the default capacity (2²⁰) would only make the ring touch a
        // gigabyte of memory over the first minutes.
        capacity = ROLLOUT_BATCHES_HELD * batch,
    )
}

/// Rollout batches replay's table holds in local mode: more than the 2 the
/// rate limiter lets in, so none is ever dropped for room.
const ROLLOUT_BATCHES_HELD: u64 = 8;

/// `dsd.weight` of the experiment (0 without `[dsd]`).
fn dsd_weight(experiment: &str) -> Result<f64> {
    let table: toml::Table = experiment.parse()?;
    Ok(table.get("dsd").and_then(|d| d.get("weight")).and_then(|w| w.as_float()).unwrap_or(0.0))
}

/// The DSD samples of the training data set `source`: `<stem>-dsd.mcap` in
/// `data_dir`, synthesized if missing or made from another source or with
/// other settings.
fn ensure_synthesized(source: &Path, data_dir: &Path, config: &SynthesisConfig) -> Result<PathBuf> {
    let stem = source.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "train".into());
    let out = data_dir.join(format!("{stem}-dsd.mcap"));
    let data = cusgail_dataset::read(source)?;
    let wanted = cusgail_dataset::synthesis::source_of(&data.info);
    if out.exists() {
        let existing = cusgail_dataset::read(&out)?;
        if existing.info.synthesis.as_ref().is_some_and(|s| s.source == wanted && s.config_toml == config.to_toml()) {
            return Ok(out);
        }
    }
    eprintln!("synthesizing rare samples of {} (DSD) → {}", source.display(), out.display());
    let report = crate::data::synthesize_data(&data, &source.display().to_string(), &out, config)?;
    eprintln!("{report}");
    Ok(out)
}

/// `rollout.batch` of the experiment (the learner's default when not set).
fn rollout_batch(experiment: &str) -> Result<u64> {
    let table: toml::Table = experiment.parse()?;
    Ok(table.get("rollout").and_then(|r| r.get("batch")).and_then(|b| b.as_integer()).unwrap_or(4096).max(1) as u64)
}

/// What `cusgail local`'s flags change in the experiment.
#[derive(Default)]
struct Overrides<'a> {
    devices: Option<&'a str>,
    seed: Option<u64>,
    /// `--lockstep` with this many actors.
    lockstep_actors: Option<u32>,
}

/// The experiment TOML with local mode's test and validation data (and
/// what its flags override).
fn local_experiment(text: &str, test: &Path, validation: &Path, overrides: &Overrides) -> Result<String> {
    let mut table: toml::Table = text.parse().context("the experiment config is not valid TOML")?;
    let evaluation = table.entry("evaluation").or_insert_with(|| toml::Value::Table(Default::default()));
    let toml::Value::Table(evaluation) = evaluation else { bail!("experiment: `evaluation` must be a table") };
    evaluation.insert("data".into(), toml::Value::String(test.display().to_string()));
    evaluation.insert("validation_data".into(), toml::Value::String(validation.display().to_string()));
    if let Some(devices) = overrides.devices {
        table.insert("devices".into(), toml::Value::String(devices.into()));
    }
    if let Some(seed) = overrides.seed {
        let seed = i64::try_from(seed).context("--seed must fit TOML's 64-bit signed integers")?;
        table.insert("seed".into(), toml::Value::Integer(seed));
    }
    if let Some(actors) = overrides.lockstep_actors {
        let mut lockstep = toml::Table::new();
        lockstep.insert("actors".into(), toml::Value::Integer(actors.into()));
        table.insert("lockstep".into(), toml::Value::Table(lockstep));
        if let Some(limit) = table.insert("max_duration_s".into(), toml::Value::Float(0.0)) {
            eprintln!("local mode: --lockstep drops the experiment's max_duration_s = {limit}; it runs its iterations");
        }
    }
    Ok(toml::to_string(&table)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_replay_holds_more_rollouts_than_its_rate_limiter_lets_in() {
        let toml = replay_toml(&[PathBuf::from("train.mcap")], 4, Path::new("ckpt"), "svc", 4096);
        let table: toml::Table = toml.parse().unwrap();
        let rollout = table["rollout"].as_table().unwrap();
        let held = rollout["min_size"].as_integer().unwrap() as f64 + rollout["error_buffer"].as_float().unwrap();
        let capacity = rollout["capacity"].as_integer().unwrap() as f64;
        assert!(capacity > held, "capacity {capacity}, the limiter lets {held} in: samples would be dropped");
        assert!(capacity < f64::from(1 << 20), "not the default capacity, a gigabyte of ring for two batches");
    }

    #[test]
    fn local_experiment_sets_the_data_and_only_the_overrides_given() {
        let config = "name = \"x\"\nseed = 1\n[evaluation]\nseed = 1\nepisodes = 3\n";
        let (test, validation) = (Path::new("t.mcap"), Path::new("v.mcap"));
        let same: toml::Table =
            local_experiment(config, test, validation, &Overrides::default()).unwrap().parse().unwrap();
        assert_eq!(same["seed"].as_integer(), Some(1));
        assert!(same.get("devices").is_none());
        let evaluation = same["evaluation"].as_table().unwrap();
        assert_eq!(evaluation["data"].as_str(), Some("t.mcap"));
        assert_eq!(evaluation["validation_data"].as_str(), Some("v.mcap"));
        assert_eq!(evaluation["episodes"].as_integer(), Some(3));
        assert!(same.get("lockstep").is_none() && same.get("max_duration_s").is_none());

        let overrides = Overrides { devices: Some("cuda:0"), seed: Some(4), lockstep_actors: None };
        let changed: toml::Table = local_experiment(config, test, validation, &overrides).unwrap().parse().unwrap();
        assert_eq!(changed["seed"].as_integer(), Some(4));
        assert_eq!(changed["devices"].as_str(), Some("cuda:0"));
        assert_eq!(changed["evaluation"]["seed"].as_integer(), Some(1), "the evaluated episodes stay");
        let too_large = Overrides { seed: Some(u64::MAX), ..Default::default() };
        assert!(local_experiment(config, test, validation, &too_large).is_err());

        let timed = format!("max_duration_s = 1500.0\n{config}");
        let lockstep = Overrides { lockstep_actors: Some(3), ..Default::default() };
        let locked: toml::Table = local_experiment(&timed, test, validation, &lockstep).unwrap().parse().unwrap();
        assert_eq!(locked["lockstep"]["actors"].as_integer(), Some(3));
        assert_eq!(locked["max_duration_s"].as_float(), Some(0.0));
    }

    #[test]
    fn the_progress_line_shows_counts_as_integers_and_keeps_the_validation_loss() {
        let update = |iteration, scalars: &[(&str, f64)]| MetricsUpdate {
            iteration,
            scalars: scalars
                .iter()
                .map(|&(tag, value)| cusgail_proto::cusgail::v1::Scalar { tag: tag.into(), value })
                .collect(),
            ..Default::default()
        };
        let mut line = ProgressLine::default();
        let first = update(
            7,
            &[
                ("perf/env_steps_per_s", 7130.285),
                ("curriculum/controlled_agents", 5.0),
                ("discriminator/accuracy", 0.81234),
                ("validation/loss", 1.5),
            ],
        );
        assert_eq!(
            line.show(&first),
            "iteration 7 · env steps/s 7130 · agents/sim 5 · D accuracy 0.812 · validation loss 1.500"
        );
        assert_eq!(line.show(&update(8, &[])), "iteration 8 · validation loss 1.500");
    }

    /// Expert drivers that crash into each other would teach crashing and
    /// make the oracle row fail; every default data set is free of them.
    #[test]
    fn default_data_sets_hold_no_collision_between_experts() {
        let dir = tempfile::tempdir().unwrap();
        for data in [TRAINING_DATA, TRAINING_DATA_2, TEST_DATA, VALIDATION_DATA] {
            let path = dir.path().join(data.file);
            ensure_data(&path, &data).unwrap();
            let summary = cusgail_dataset::Summary::of(&cusgail_dataset::read(&path).unwrap());
            assert_eq!(summary.departures.get("collision"), None, "{}: {:?}", data.scenario, summary.departures);
            assert!(summary.departures.get("reached_end").is_some_and(|&n| n > 50), "{:?}", summary.departures);
        }
    }
}
