//! Part 0 of `cusgail-learner bench`: the roofline of training throughput.
//!
//! One adversarial iteration of an experiment (by default the embedded
//! `experiments/ps-gail.toml`) on synthetic batches of its size: the reward
//! and value passes, `ppo.epochs` PPO epochs and `discriminator.epochs`
//! discriminator epochs, timed, beside the FLOPs they do ([`crate::flops`])
//! and the machine's measured single-precision matrix-product peak, per
//! thread count, of libtorch (one product on t intra-op threads, as the
//! learner runs it) and of the `gemm` crate the actors use (t products on t
//! threads at once, one per thread, as the actors run it). The faster is
//! the machine's peak; peak ÷ FLOPs per sample is the most samples a
//! second training could consume at these shapes.

use std::time::Instant;

use serde::Serialize;
use tch::{Device, Kind, Tensor};

use super::{median, median_seconds, synthetic_batches};
use crate::discriminator::generator_reward;
use crate::experiment::ExperimentConfig;
use crate::flops::{IterationFlops, iteration_flops};
use crate::nets::{ObservationShape, PolicyInput};
use crate::overlap::UpdateSchedule;
use crate::posterior::{LatentBatch, mutual_information_bonus};
use crate::trainer::Trainer;

/// Side of the square products that measure the peak: large enough for
/// each library's best kernels (on a GPU: [`GPU_PEAK_SIZE`]).
const CPU_PEAK_SIZE: usize = 1024;
const GPU_PEAK_SIZE: usize = 8192;

/// One library's square-product speed on some threads.
#[derive(Debug, Serialize)]
pub struct GemmPeak {
    pub library: &'static str,
    pub threads: usize,
    pub size: usize,
    pub gflops: f64,
}

#[derive(Debug, Serialize)]
pub struct Roofline {
    pub experiment: String,
    pub batch: usize,
    /// FLOPs per rollout sample of one iteration, by pass.
    pub flops_per_sample: IterationFlops,
    pub peaks: Vec<GemmPeak>,
    /// The fastest library at the training's thread count (on a GPU: libtorch on it).
    pub peak_gflops: f64,
    /// peak ÷ FLOPs per sample.
    pub roofline_samples_per_s: f64,
    /// How the iteration's update shares the threads (the learner's).
    pub schedule: UpdateSchedule,
    /// The timed iteration (median).
    pub iteration_s: f64,
    /// The same iteration with the update's parts one after the other
    /// (median; timed in turn with `iteration_s`).
    pub sequential_iteration_s: f64,
    pub achieved_samples_per_s: f64,
    pub achieved_gflops: f64,
    /// achieved ÷ roofline.
    pub fraction_of_roofline: f64,
}

/// Times one iteration of `experiment` on `device` with `threads` intra-op
/// threads, and measures the peaks on 1..=`threads` threads.
pub fn measure(
    experiment: &ExperimentConfig,
    shape: ObservationShape,
    device: Device,
    threads: usize,
    repeats: usize,
) -> anyhow::Result<Roofline> {
    let schema =
        cusgail_dataset::stream_header(shape.frames as usize, "rollout").schema.expect("a stream header has a schema");
    let config = experiment.trainer();
    let flops = iteration_flops(&config, shape);
    let batch = experiment.rollout.batch as usize;
    tch::set_num_threads(threads as i32);
    let mut trainer = Trainer::new(config, schema, &[device]);
    let (rollout, pairs) = synthetic_batches(batch as i64, shape, device);
    let distance = Tensor::zeros([batch as i64], (Kind::Float, device));
    let latent_pairs = LatentBatch {
        observation: rollout.observation.shallow_clone(),
        action: rollout.action.shallow_clone(),
        latent: rollout.latent.shallow_clone(),
    };
    // Every pass [`iteration_flops`] counts, as `run` asks them of libtorch,
    // in the learner's schedule and sequentially, taken in turn.
    let schedule = trainer.update_schedule();
    let mut iteration = |schedule: UpdateSchedule| {
        let started = Instant::now();
        let reward = generator_reward(
            trainer.discriminator(),
            &rollout.observation,
            &rollout.action,
            &rollout.style,
            &distance,
            &trainer.config.discriminator,
        );
        let value = tch::no_grad(|| {
            let input = PolicyInput {
                observation: &rollout.observation,
                style: &rollout.style,
                latent: &rollout.latent,
                command: &rollout.command,
            };
            trainer.actor_critic().value.forward(&input)
        });
        let _ = (reward.sum(Kind::Float).double_value(&[]), value.sum(Kind::Float).double_value(&[]));
        let latent = trainer.posterior().map(|posterior| {
            let bonus = mutual_information_bonus(posterior, &latent_pairs, 1.0);
            let _ = bonus.sum(Kind::Float).double_value(&[]);
            latent_pairs.shallow_clone()
        });
        trainer.adversarial_update(&rollout, pairs.shallow_clone(), latent, schedule);
        started.elapsed().as_secs_f64()
    };
    iteration(schedule); // warm-ups
    iteration(UpdateSchedule::Sequential);
    let (mut in_schedule, mut sequential) = (Vec::new(), Vec::new());
    for _ in 0..repeats.max(1) {
        in_schedule.push(iteration(schedule));
        sequential.push(iteration(UpdateSchedule::Sequential));
    }
    let (iteration_s, sequential_iteration_s) = (median(&mut in_schedule), median(&mut sequential));
    let mut peaks = Vec::new();
    if device == Device::Cpu {
        for t in 1..=threads {
            peaks.push(GemmPeak {
                library: "libtorch",
                threads: t,
                size: CPU_PEAK_SIZE,
                gflops: libtorch_gflops(CPU_PEAK_SIZE, t, device, repeats),
            });
            peaks.push(GemmPeak { library: "gemm", threads: t, size: CPU_PEAK_SIZE, gflops: gemm_gflops(t, repeats) });
        }
    } else {
        let gflops = libtorch_gflops(GPU_PEAK_SIZE, threads, device, repeats);
        peaks.push(GemmPeak { library: "libtorch", threads, size: GPU_PEAK_SIZE, gflops });
    }
    tch::set_num_threads(threads as i32);
    let peak_gflops = peaks.iter().filter(|p| p.threads == threads).map(|p| p.gflops).fold(0.0, f64::max);
    let achieved_samples_per_s = batch as f64 / iteration_s;
    let roofline_samples_per_s = peak_gflops * 1e9 / flops.total;
    Ok(Roofline {
        experiment: experiment.name.clone(),
        batch,
        achieved_gflops: achieved_samples_per_s * flops.total / 1e9,
        flops_per_sample: flops,
        peaks,
        peak_gflops,
        roofline_samples_per_s,
        schedule,
        iteration_s,
        sequential_iteration_s,
        achieved_samples_per_s,
        fraction_of_roofline: achieved_samples_per_s / roofline_samples_per_s,
    })
}

/// GFLOP/s of libtorch's `size`² products on `device` with `threads` intra-op threads.
fn libtorch_gflops(size: usize, threads: usize, device: Device, repeats: usize) -> f64 {
    tch::set_num_threads(threads as i32);
    let n = size as i64;
    let a = Tensor::randn([n, n], (Kind::Float, device));
    let b = Tensor::randn([n, n], (Kind::Float, device));
    let products = 8;
    let seconds = median_seconds(repeats, || {
        let mut last = None;
        for _ in 0..products {
            last = Some(a.mm(&b));
        }
        // Reading one element waits for a GPU's queue.
        let _ = last.expect("products > 0").double_value(&[0, 0]);
    });
    products as f64 * 2.0 * (size as f64).powi(3) / seconds / 1e9
}

/// GFLOP/s of `threads` threads each running the actors' single-threaded
/// gemm product ([`cusgail_policy::policy::matmul_add`]) on its own
/// [`CPU_PEAK_SIZE`]² matrices, all at once.
fn gemm_gflops(threads: usize, repeats: usize) -> f64 {
    let n = CPU_PEAK_SIZE;
    let products = 4;
    let x: Vec<f32> = (0..n * n).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    let w: Vec<f32> = (0..n * n).map(|i| ((i * 104729) % 1000) as f32 / 500.0 - 1.0).collect();
    let seconds = median_seconds(repeats, || {
        std::thread::scope(|scope| {
            for _ in 0..threads {
                scope.spawn(|| {
                    let mut y = vec![0.0f32; n * n];
                    for _ in 0..products {
                        cusgail_policy::policy::matmul_add(&x, &w, &mut y, n, n);
                    }
                    std::hint::black_box(&y);
                });
            }
        });
    });
    (threads * products) as f64 * 2.0 * (n as f64).powi(3) / seconds / 1e9
}
