//! `cusgail-learner bench`: the learner's update and the actors' inference,
//! each beside its peer in the same run.
//!
//! 0. The roofline ([`roofline`]): one iteration of the default experiment
//!    (or `--experiment FILE`), its FLOPs and the machine's measured
//!    matrix-product peak per thread count, libtorch's and the actors'
//!    `gemm`'s; the FLOPs counted again by PyTorch beside ours.
//! 1. Samples/s of one PPO epoch and one discriminator epoch for the default
//!    network and batch on the CPU (or the first `--devices` entry), and the
//!    same network, batch and thread count in Python PyTorch
//!    (`python/learner_bench.py`, run from the project's `.venv`).
//! 2. The actors' pure-Rust batched forward pass against libtorch's forward of
//!    the same policy and batch, both on one thread.
//! 3. The actors' rollouts (simulation step, observations, batched policy,
//!    chunks) on a generated training road, one thread, in agent-steps/s with
//!    Cus-GAIL's collision-avoidance mechanism off, on at its default
//!    threshold (π_exp as large as the generator, and a [64, 64] one), and
//!    on with a threshold so low that the state library acts for every agent
//!    (its worst case).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use cusgail_policy::policy::{Policy, PolicyInput as ActorInput, PolicyOutput, Scratch};
use serde::Serialize;
use tch::{Device, Kind, Tensor};

mod roofline;

use crate::discriminator::{DiscriminatorKind, PairBatch};
use crate::experiment::ExperimentConfig;
use crate::nets::{ObservationShape, PolicyInput};
use crate::ppo::RolloutBatch;
use crate::trainer::{Trainer, TrainerConfig};

#[derive(Clone, Debug, clap::Args)]
pub struct BenchArgs {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// The experiment whose iteration the roofline part times (default:
    /// experiments/ps-gail.toml, embedded).
    #[arg(long)]
    pub experiment: Option<PathBuf>,
    /// Samples in the rollout batch (and expert/generated pairs).
    #[arg(long, default_value_t = 8192)]
    pub batch: usize,
    #[arg(long, default_value_t = 512)]
    pub minibatch: usize,
    /// History frames of the simulation's observation (72 features each).
    #[arg(long, default_value_t = 4)]
    pub frames: i64,
    /// libtorch intra-op threads for the training part (Python gets the same).
    #[arg(long, default_value_t = 2)]
    pub threads: i32,
    /// Timed repeats per figure (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Samples per forward pass in the inference part.
    #[arg(long, default_value_t = 1024)]
    pub inference_batch: usize,
    /// Device for the training part.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Skip the Python PyTorch peer.
    #[arg(long)]
    pub no_python: bool,
    /// Simulations and policy-controlled vehicles per simulation in the
    /// rollout part, and its timed steps.
    #[arg(long, default_value_t = 4)]
    pub rollout_sims: usize,
    #[arg(long, default_value_t = 10)]
    pub rollout_agents: usize,
    #[arg(long, default_value_t = 2000)]
    pub rollout_steps: usize,
}

/// The experiment `cusgail local` runs by default.
const DEFAULT_EXPERIMENT: &str = include_str!("../../experiments/ps-gail.toml");

#[derive(Debug, Serialize)]
struct Report {
    roofline: roofline::Roofline,
    /// FLOPs per sample of each pass as PyTorch counts them (the experiment's
    /// networks where `python/learner_bench.py` models them).
    python_flops_per_sample: Option<serde_json::Value>,
    device: String,
    threads: i32,
    batch: usize,
    minibatch: usize,
    observation_len: i64,
    rust_ppo_samples_per_s: f64,
    rust_discriminator_samples_per_s: f64,
    rust_combined_samples_per_s: f64,
    python: Option<serde_json::Value>,
    /// Rust combined / Python combined.
    ratio_vs_python: Option<f64>,
    inference_batch: usize,
    pure_rust_inference_samples_per_s: f64,
    libtorch_inference_samples_per_s: f64,
    pure_rust_gflops: f64,
    libtorch_gflops: f64,
    /// Pure Rust / libtorch.
    inference_ratio: f64,
    rollouts: Vec<RolloutSpeed>,
    /// A DC moment's cost; actors take one per agent a second in
    /// style-conditioned runs.
    dc_moments: DcMoments,
    /// Copying an iteration's decoded batches into tensors, column by column.
    column_copies: ColumnCopies,
}

/// What the learner spends turning the columns of an iteration's decoded
/// batches (a rollout batch and an expert batch of the roofline's batch
/// size) into tensors, one copy per column: the most that keeping a batch as
/// one tensor from replay's wire to libtorch could save.
#[derive(Debug, Serialize)]
struct ColumnCopies {
    seconds: f64,
    /// Of the roofline's timed iteration.
    share_of_iteration: f64,
}

/// Actor rollouts in one setting of the collision-avoidance mechanism.
#[derive(Debug, Serialize)]
struct RolloutSpeed {
    avoidance: String,
    agent_steps_per_s: f64,
    /// Share of agent-steps the mechanism's library acted on.
    trigger_rate: f64,
    /// agent_steps_per_s against the mechanism off.
    relative_to_off: f64,
}

pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let devices = crate::parallel::parse_devices(&args.device).map_err(anyhow::Error::msg)?;
    anyhow::ensure!(args.frames >= 1, "--frames must be at least 1");
    // The simulation's own observation layout, as the actors send it.
    let schema =
        cusgail_dataset::stream_header(args.frames as usize, "rollout").schema.expect("a stream header has a schema");
    let shape = ObservationShape { frames: args.frames, frame_len: schema.features.len() as i64 };
    let mut config = TrainerConfig { discriminator_kind: Some(DiscriminatorKind::Binary), ..Default::default() };
    config.ppo.minibatch = args.minibatch;
    config.discriminator.minibatch = args.minibatch;
    let experiment = match &args.experiment {
        None => ExperimentConfig::from_toml(DEFAULT_EXPERIMENT, "experiments/ps-gail.toml (embedded)"),
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            ExperimentConfig::from_toml(&text, &path.display().to_string())
        }
    }
    .map_err(anyhow::Error::msg)?;
    let threads = usize::try_from(args.threads).ok().filter(|&t| t >= 1).context("--threads must be at least 1")?;
    let roofline = roofline::measure(&experiment, shape, devices[0], threads, args.repeats)?;
    let python_flops_per_sample = if args.no_python { None } else { python_flops(&experiment, shape)? };

    tch::set_num_threads(args.threads);
    let mut trainer = Trainer::new(config, schema.clone(), &devices[..1]);
    let device = trainer.device();
    let (rollout, pairs) = synthetic_batches(args.batch as i64, shape, device);
    let ppo_s = median_seconds(args.repeats, || {
        trainer.ppo_epoch(&rollout);
    });
    let disc_s = median_seconds(args.repeats, || {
        trainer.discriminator_epoch(&pairs);
    });
    let python = if args.no_python { None } else { Some(python_peer(args, shape)?) };
    let python_combined = python.as_ref().and_then(|p| p["combined_samples_per_s"].as_f64());
    let rust_combined = args.batch as f64 / (ppo_s + disc_s);

    // Inference, one thread each, on the CPU.
    tch::set_num_threads(1);
    let cpu_trainer = Trainer::new(TrainerConfig::default(), schema, &[Device::Cpu]);
    let weights = cpu_trainer.policy_weights(1);
    let policy = Policy::from_weights(&weights).context("the exported weights do not load in the actor")?;
    let b = args.inference_batch;
    let observations: Vec<f32> =
        (0..b * shape.len() as usize).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    let zeros = vec![0u32; b];
    let input = ActorInput { observations: &observations, styles: &zeros, latents: &[], commands: &zeros };
    let input = &input;
    let (mut scratch, mut out) = (Scratch::default(), PolicyOutput::default());
    let rust_s = median_seconds(args.repeats.max(5), || {
        for _ in 0..10 {
            policy.forward(*input, &mut scratch, &mut out).expect("valid input");
        }
    }) / 10.0;
    let obs = Tensor::from_slice(&observations).view([b as i64, shape.len()]);
    let zeros_t = Tensor::zeros([b as i64], (Kind::Int64, Device::Cpu));
    let torch_s = median_seconds(args.repeats.max(5), || {
        tch::no_grad(|| {
            for _ in 0..10 {
                let x = cpu_trainer.normalize_tensor(&obs);
                let input = PolicyInput { observation: &x, style: &zeros_t, latent: &zeros_t, command: &zeros_t };
                let d = cpu_trainer.actor_critic().policy.forward(&input);
                let _ = (d.mean.double_value(&[0, 0]), d.log_std.double_value(&[0, 0]));
            }
        })
    }) / 10.0;
    let flops = policy.flops_per_sample() as f64 * b as f64;
    let rollouts = rollout_speeds(args, &cpu_trainer)?;
    let dc_moments = dc_moment_micros()?;
    let copies_s = column_copies_seconds(roofline.batch, shape, args.repeats);
    let column_copies = ColumnCopies { seconds: copies_s, share_of_iteration: copies_s / roofline.iteration_s };
    let report = Report {
        roofline,
        python_flops_per_sample,
        device: format!("{device:?}"),
        threads: args.threads,
        batch: args.batch,
        minibatch: args.minibatch,
        observation_len: shape.len(),
        rust_ppo_samples_per_s: args.batch as f64 / ppo_s,
        rust_discriminator_samples_per_s: args.batch as f64 / disc_s,
        rust_combined_samples_per_s: rust_combined,
        ratio_vs_python: python_combined.map(|p| rust_combined / p),
        python,
        inference_batch: b,
        pure_rust_inference_samples_per_s: b as f64 / rust_s,
        libtorch_inference_samples_per_s: b as f64 / torch_s,
        pure_rust_gflops: flops / rust_s / 1e9,
        libtorch_gflops: flops / torch_s / 1e9,
        inference_ratio: torch_s / rust_s,
        rollouts,
        dc_moments,
        column_copies,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

/// A rollout batch and a batch of expert/generated pairs of `n` random
/// samples of `shape`, drawn on the CPU (the same for one torch seed on any
/// device) and put on `device`.
pub(crate) fn synthetic_batches(n: i64, shape: ObservationShape, device: Device) -> (RolloutBatch, PairBatch) {
    let options = (Kind::Float, Device::Cpu);
    let on = |t: Tensor| t.to_device(device);
    let rollout = RolloutBatch {
        observation: on(Tensor::randn([n, shape.len()], options)),
        action: on(Tensor::randn([n, 2], options)),
        old_log_prob: on(Tensor::full([n], -1.0, options)),
        advantage: on(Tensor::randn([n], options)),
        returns: on(Tensor::randn([n], options)),
        policy_mask: on(Tensor::ones([n], options)),
        style: Tensor::zeros([n], (Kind::Int64, device)),
        latent: Tensor::zeros([n], (Kind::Int64, device)),
        command: Tensor::zeros([n], (Kind::Int64, device)),
    };
    let pairs = PairBatch {
        expert_observation: on(Tensor::randn([n, shape.len()], options)),
        expert_action: on(Tensor::rand([n, 2], options) * 2.0 - 1.0),
        expert_style: Tensor::ones([n], (Kind::Int64, device)),
        generated_observation: on(Tensor::randn([n, shape.len()], options)),
        generated_action: on(Tensor::rand([n, 2], options) * 2.0 - 1.0),
    };
    (rollout, pairs)
}

/// Part 3: rollouts of `trainer`'s policy with the mechanism off and on
/// (π_exp another freshly initialised policy; the library from the road's
/// expert samples).
fn rollout_speeds(args: &BenchArgs, trainer: &Trainer) -> anyhow::Result<Vec<RolloutSpeed>> {
    use cusgail_policy::avoidance::{AvoidanceConfig, CollisionAvoidance, StateLibrary};
    use cusgail_policy::env::{EnvConfig, ExpertScenes};
    use cusgail_policy::rollout::{RolloutConfig, Rollouts};
    let frames = args.frames as usize;
    let path = std::env::temp_dir().join(format!("cusgail-bench-{}.mcap", std::process::id()));
    let scenario = cusgail_sim::scenario::Scenario::load("merge").map_err(anyhow::Error::msg)?;
    let options = cusgail_dataset::GenerateOptions { minutes: 2.0, seed: 1, warmup_s: 120.0, scene: false };
    cusgail_dataset::generate(&scenario, &options, &path, &mut |_| {})?;
    let data = cusgail_dataset::read(&path);
    std::fs::remove_file(&path).ok();
    let data = data?;
    let library_samples = cusgail_dataset::expert_samples(&data, "merge (bench)", frames)?;
    let scenes = ExpertScenes::new(data, "merge (bench)")?;
    let policy = Policy::from_weights(&trainer.policy_weights(1))?;
    // π_exp: a network with its mean head's bias moved, so that the two
    // policies disagree by a known margin (fresh heads start near zero,
    // where every policy would agree): the generator's own, and a BC net of
    // [64, 64] (`[bc] hidden`), cheaper to run beside it.
    let moved = |mut weights: cusgail_proto::cusgail::v1::PolicyWeights| {
        for tensor in weights.tensors.iter_mut().filter(|t| t.name == "heads.mean.bias") {
            for (k, value) in tensor.data.chunks_exact_mut(4).enumerate() {
                let moved =
                    f32::from_le_bytes(value.try_into().expect("4 bytes")) + if k % 2 == 0 { 0.5 } else { -0.2 };
                value.copy_from_slice(&moved.to_le_bytes());
            }
        }
        weights
    };
    let full_expert = moved(trainer.policy_weights(1));
    let mut small = trainer.config.clone();
    small.bc.hidden = vec![64, 64];
    let small_expert = moved(Trainer::new(small, trainer.schema().clone(), &[Device::Cpu]).bc_weights(1));
    let defaults = AvoidanceConfig::default();
    let settings = [
        ("off".to_string(), None),
        (format!("on, threshold {} (default)", defaults.threshold), Some((defaults.threshold, &full_expert))),
        // A fresh [64, 64] net disagrees with the generator everywhere: a
        // threshold it never reaches isolates the cost of its forward pass.
        ("on, π_exp [64, 64], threshold 1e9 (never acts)".to_string(), Some((1e9, &small_expert))),
        ("on, threshold 1e-6 (library every step)".to_string(), Some((1e-6, &full_expert))),
    ];
    let mut speeds: Vec<RolloutSpeed> = Vec::new();
    for (name, mechanism) in settings {
        let env = EnvConfig { history_frames: frames, ..EnvConfig::default() };
        let mut rollouts =
            Rollouts::new(&[&scenes], RolloutConfig { sims: args.rollout_sims, env, actor_id: 1, seed: 1 });
        if let Some((threshold, expert_weights)) = mechanism {
            let config = AvoidanceConfig { threshold, ..AvoidanceConfig::default() };
            let library = StateLibrary::build(&library_samples, &config).map_err(anyhow::Error::msg)?;
            let expert = Policy::from_weights(expert_weights)?;
            rollouts =
                rollouts.with_avoidance(CollisionAvoidance::new(expert, library, &config).map_err(anyhow::Error::msg)?);
        }
        let mut chunk = cusgail_proto::cusgail::v1::TrajectoryChunk::default();
        let (mut agent_steps, mut avoided) = (0usize, 0usize);
        let mut run = |steps: usize, count: bool| -> anyhow::Result<f64> {
            let start = Instant::now();
            for step in 0..steps {
                let n = rollouts.step(&policy, args.rollout_agents)?;
                // Chunks of 20 steps, as actors send them by default.
                if step % 20 == 19 && rollouts.take_chunk(&mut chunk) && count {
                    avoided += chunk.avoided.iter().filter(|&&a| a).count();
                }
                if count {
                    agent_steps += n;
                }
            }
            Ok(start.elapsed().as_secs_f64())
        };
        run(60, false)?; // whole chunks, so the timed part counts only its own samples
        let seconds = run(args.rollout_steps, true)?;
        let agent_steps_per_s = agent_steps as f64 / seconds;
        let off = speeds.first().map_or(agent_steps_per_s, |s| s.agent_steps_per_s);
        speeds.push(RolloutSpeed {
            avoidance: name,
            agent_steps_per_s,
            trigger_rate: avoided as f64 / agent_steps.max(1) as f64,
            relative_to_off: agent_steps_per_s / off,
        });
    }
    Ok(speeds)
}

/// Part 3b: what the driver classifier adds to a DC run's actors. Each
/// agent's distance from its style's centre needs one moment a second,
/// whose default features calibrate IDM to the agent's frames so far. Over
/// 20 s (a training episode) of each expert-driven vehicle of `merge` that
/// drove all of it: the mean time of one moment as agents take them
/// (windows of 1, 2, … 20 s, each calibration started from the last), and
/// the median time of one cold calibration of the whole 20 s.
fn dc_moment_micros() -> anyhow::Result<DcMoments> {
    use cusgail_sim::calibration::calibrate;
    use cusgail_sim::style::{StyleFrame, moment_features, style_frame};
    let scenario = cusgail_sim::scenario::Scenario::load("merge").map_err(anyhow::Error::msg)?;
    let mut sim = cusgail_sim::traffic::Simulation::new(&scenario, 1);
    for _ in 0..1200 {
        sim.step();
    }
    let mut tracks: std::collections::HashMap<u32, Vec<StyleFrame>> = Default::default();
    for _ in 0..200 {
        for (index, v) in sim.vehicles().iter().enumerate() {
            tracks.entry(v.id).or_default().push(style_frame(&sim, index));
        }
        sim.step();
    }
    let windows: Vec<Vec<StyleFrame>> = tracks.into_values().filter(|t| t.len() == 200).collect();
    anyhow::ensure!(!windows.is_empty(), "no vehicle drove the 20 s on merge");
    let start = Instant::now();
    for w in &windows {
        let mut previous = None;
        for end in (10..=w.len()).step_by(10) {
            let calibration = calibrate(&w[..end], previous.as_ref());
            previous = calibration.or(previous);
            std::hint::black_box(moment_features(&w[..end], calibration.as_ref()));
        }
    }
    let episode_moment_us = start.elapsed().as_secs_f64() * 1e6 / (windows.len() * 20) as f64;
    let mut cold: Vec<f64> = windows
        .iter()
        .map(|w| {
            let start = Instant::now();
            std::hint::black_box(moment_features(w, calibrate(w, None).as_ref()));
            start.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    cold.sort_by(f64::total_cmp);
    Ok(DcMoments { episode_moment_us, cold_20s_moment_us: cold[cold.len() / 2] })
}

/// Part 3b's figures, µs.
#[derive(Debug, Serialize)]
struct DcMoments {
    /// One moment as an agent takes them over an episode (warm-started).
    episode_moment_us: f64,
    /// One cold calibration of 20 s.
    cold_20s_moment_us: f64,
}

/// [`ColumnCopies`]: the copies `run.rs` makes of a decoded rollout batch
/// (observation, action, style, command, and behaviour log-probability,
/// advantage, return and policy mask per sample) and expert batch
/// (observation, action, style, command) of `batch` samples.
fn column_copies_seconds(batch: usize, shape: ObservationShape, repeats: usize) -> f64 {
    let n = batch as i64;
    let observation = vec![0.5f32; batch * shape.len() as usize];
    let (action, per_sample, labels) = (vec![0.5f32; 2 * batch], vec![0.5f32; batch], vec![1u32; batch]);
    median_seconds(repeats.max(5), || {
        for per_sample_columns in [4, 0] {
            let _ = Tensor::from_slice(&observation).view([n, shape.len()]);
            let _ = Tensor::from_slice(&action).view([n, 2]);
            let _ = (crate::run::ids(&labels, Device::Cpu), crate::run::ids(&labels, Device::Cpu));
            for _ in 0..per_sample_columns {
                let _ = Tensor::from_slice(&per_sample);
            }
        }
    })
}

fn median_seconds(repeats: usize, mut work: impl FnMut()) -> f64 {
    work(); // warm-up
    let mut times: Vec<f64> = (0..repeats.max(1))
        .map(|_| {
            let start = Instant::now();
            work();
            start.elapsed().as_secs_f64()
        })
        .collect();
    median(&mut times)
}

/// The median of `values` (the upper one of an even count); sorts them.
fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn python_peer(args: &BenchArgs, shape: ObservationShape) -> anyhow::Result<serde_json::Value> {
    run_python(&[
        "--batch",
        &args.batch.to_string(),
        "--minibatch",
        &args.minibatch.to_string(),
        "--observation-len",
        &shape.len().to_string(),
        "--threads",
        &args.threads.to_string(),
        "--repeats",
        &args.repeats.to_string(),
    ])
}

/// PyTorch's count of `experiment`'s passes, per sample; None where the
/// Python script does not model its networks (it has PS-GAIL's: one hidden
/// list for all three, no GRU, branches, style or latent inputs).
fn python_flops(experiment: &ExperimentConfig, shape: ObservationShape) -> anyhow::Result<Option<serde_json::Value>> {
    let config = experiment.trainer();
    let net = &config.network;
    let modelled = net.gru_hidden == 0
        && net.branches() == 1
        && net.style_classes() == 0
        && net.latent_codes == 0
        && net.value_hidden == net.hidden
        && net.discriminator_hidden == net.hidden
        && config.discriminator_kind == Some(DiscriminatorKind::Binary)
        && config.discriminator.max_accuracy >= 1.0;
    if !modelled {
        return Ok(None);
    }
    let hidden: Vec<String> = net.hidden.iter().map(i64::to_string).collect();
    let counted = run_python(&[
        "--count-flops",
        "--batch",
        &experiment.rollout.batch.to_string(),
        "--minibatch",
        &config.ppo.minibatch.to_string(),
        "--observation-len",
        &shape.len().to_string(),
        "--hidden",
        &hidden.join(","),
        "--gradient-penalty",
        &config.discriminator.gradient_penalty.to_string(),
    ])?;
    Ok(Some(counted))
}

/// Runs `python/learner_bench.py` with `args` in the project's `.venv`; its JSON.
fn run_python(args: &[&str]) -> anyhow::Result<serde_json::Value> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv/bin/python");
    let script = root.join("python/learner_bench.py");
    if !python.exists() {
        bail!("{} not found: run scripts/setup.sh (or pass --no-python)", python.display());
    }
    let output = std::process::Command::new(&python)
        .arg(&script)
        .args(args)
        .output()
        .with_context(|| format!("running {}", script.display()))?;
    if !output.status.success() {
        bail!("{} failed: {}", script.display(), String::from_utf8_lossy(&output.stderr));
    }
    serde_json::from_slice(&output.stdout).with_context(|| format!("{} printed no JSON", script.display()))
}

fn print_table(r: &Report) {
    let roof = &r.roofline;
    let f = &roof.flops_per_sample;
    println!("roofline ({}: one iteration of batch {}):", roof.experiment, roof.batch);
    println!(
        "  FLOPs per sample {:.2} M (reward {:.2} M, value {:.2} M, PPO {:.2} M, discriminator {:.2} M)",
        f.total / 1e6,
        f.reward / 1e6,
        f.value / 1e6,
        f.ppo / 1e6,
        f.discriminator / 1e6
    );
    if let Some(p) = &r.python_flops_per_sample {
        println!(
            "  PyTorch counts: reward {:.2} M, value {:.2} M, a PPO epoch {:.2} M, a discriminator epoch {:.2} M",
            p["reward"].as_f64().unwrap_or(f64::NAN) / 1e6,
            p["value"].as_f64().unwrap_or(f64::NAN) / 1e6,
            p["ppo_epoch"].as_f64().unwrap_or(f64::NAN) / 1e6,
            p["discriminator_epoch"].as_f64().unwrap_or(f64::NAN) / 1e6
        );
    }
    for p in &roof.peaks {
        println!("  {:<8} {}² products, {} thread(s): {:>7.1} GFLOP/s", p.library, p.size, p.threads, p.gflops);
    }
    println!(
        "  peak {:.1} GFLOP/s → roofline {:.0} samples/s; the iteration: {:.3} s, {:.0} samples/s, {:.1} GFLOP/s = {:.0} % of the roofline",
        roof.peak_gflops,
        roof.roofline_samples_per_s,
        roof.iteration_s,
        roof.achieved_samples_per_s,
        roof.achieved_gflops,
        100.0 * roof.fraction_of_roofline
    );
    println!(
        "  update schedule {:?}; the same iteration with its update sequential: {:.3} s",
        roof.schedule, roof.sequential_iteration_s
    );
    println!(
        "learner update ({}, {} threads, batch {}, minibatch {}, observation {}):",
        r.device, r.threads, r.batch, r.minibatch, r.observation_len
    );
    let py = |key: &str| r.python.as_ref().and_then(|p| p[key].as_f64());
    for (name, rust, key) in [
        ("PPO epoch", r.rust_ppo_samples_per_s, "ppo_samples_per_s"),
        ("discriminator epoch", r.rust_discriminator_samples_per_s, "discriminator_samples_per_s"),
        ("both", r.rust_combined_samples_per_s, "combined_samples_per_s"),
    ] {
        match py(key) {
            Some(p) => println!(
                "  {name:<20} Rust {rust:>10.0} samples/s   Python {p:>10.0} samples/s   ratio {:.2}",
                rust / p
            ),
            None => println!("  {name:<20} Rust {rust:>10.0} samples/s"),
        }
    }
    println!("policy inference (one thread, batch {}):", r.inference_batch);
    println!(
        "  pure Rust {:>10.0} samples/s ({:.1} GFLOP/s)   libtorch {:>10.0} samples/s ({:.1} GFLOP/s)   ratio {:.2}",
        r.pure_rust_inference_samples_per_s,
        r.pure_rust_gflops,
        r.libtorch_inference_samples_per_s,
        r.libtorch_gflops,
        r.inference_ratio
    );
    println!(
        "decoded batches to tensors, a copy per column (a rollout and an expert batch of {}): {:.2} ms = {:.2} % of the iteration",
        r.roofline.batch,
        1e3 * r.column_copies.seconds,
        100.0 * r.column_copies.share_of_iteration
    );
    println!("actor rollouts (one thread, merge, agents per simulation as --rollout-agents):");
    for s in &r.rollouts {
        println!(
            "  collision avoidance {:<42} {:>9.0} agent-steps/s   trigger rate {:.3}   {:.2} of off",
            s.avoidance, s.agent_steps_per_s, s.trigger_rate, s.relative_to_off
        );
    }
    let off_us = r.rollouts.first().map_or(f64::NAN, |s| 1e6 / s.agent_steps_per_s);
    let m = &r.dc_moments;
    println!(
        "driver classifier: a moment over an episode {:.0} µs = {:.1} µs an agent-step at one a second (a cold 20 s moment {:.0} µs), beside {:.1} µs an agent-step of rollout",
        m.episode_moment_us,
        m.episode_moment_us / 10.0,
        m.cold_20s_moment_us,
        off_us
    );
}
