//! `cusgail-learner parallel-check`: the data-parallel update on given
//! devices against the same update on one CPU replica, on the default
//! networks and a synthetic batch. One device is used twice, so that even a
//! machine with one GPU runs the split, gradient sum and broadcast of
//! [`crate::parallel::Replicated`]. It is what `scripts/gpu-check.sh` runs on
//! a GPU, and a unit test runs on `cpu,cpu`.

use anyhow::Context;
use serde::Serialize;
use tch::Device;

use crate::bench::synthetic_batches;
use crate::nets::ObservationShape;
use crate::trainer::{Trainer, TrainerConfig};

/// Largest difference of a policy weight after the update that still counts
/// as the same update: Adam moves a weight whose gradient is near zero by up
/// to its learning rate (3e-4) whichever sign float rounding gives it, a few
/// times an epoch.
pub const WEIGHT_TOLERANCE: f64 = 5e-3;
/// Largest relative difference of the epochs' mean losses.
pub const LOSS_TOLERANCE: f64 = 1e-3;

#[derive(Clone, Debug, clap::Args)]
pub struct ParallelCheckArgs {
    /// Devices of the data-parallel replicas, e.g. `cuda:0,cuda:1` (one
    /// device is used twice).
    #[arg(long, default_value = "cpu,cpu")]
    pub devices: String,
    /// Samples in the batch.
    #[arg(long, default_value_t = 4096)]
    pub batch: usize,
    /// Print one JSON object instead of lines.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
pub struct ParallelCheck {
    pub devices: Vec<String>,
    pub batch: usize,
    pub policy_loss: [f64; 2],
    pub value_loss: [f64; 2],
    pub discriminator_loss: [f64; 2],
    /// The largest |w_devices − w_cpu| over the policy's weights, and the largest |w|.
    pub max_weight_difference: f64,
    pub max_weight: f64,
    pub agrees: bool,
}

/// One PPO epoch and one discriminator epoch on `devices` and on one CPU
/// replica, from the same initial weights and batch.
pub fn compare(devices: &[Device], batch: usize) -> anyhow::Result<ParallelCheck> {
    let devices: Vec<Device> = if devices.len() == 1 { vec![devices[0]; 2] } else { devices.to_vec() };
    let schema = cusgail_dataset::stream_header(4, "parallel-check").schema.expect("a stream header has a schema");
    let shape = ObservationShape { frames: 4, frame_len: schema.features.len() as i64 };
    let config = TrainerConfig {
        discriminator_kind: Some(crate::discriminator::DiscriminatorKind::Binary),
        ..Default::default()
    };
    // The replicas start from the CPU trainer's checkpoint: the same
    // weights, optimiser and minibatch order (initialising on a GPU would
    // draw other numbers).
    tch::manual_seed(7);
    let cpu = Trainer::new(config, schema, &[Device::Cpu]);
    let dir = tempfile::tempdir().context("a temporary directory for the checkpoint")?;
    cpu.save(dir.path()).context("saving the CPU trainer's checkpoint")?;
    let (replicated, _) = (Trainer::resume(dir.path(), &devices).context("resuming it on the devices")?)
        .context("the checkpoint just saved is found")?;
    let update = |mut trainer: Trainer| {
        tch::manual_seed(11);
        let (rollout, pairs) = synthetic_batches(batch as i64, shape, trainer.device());
        let ppo = trainer.ppo_epoch(&rollout);
        let discriminator = trainer.discriminator_epoch(&pairs);
        (ppo, discriminator, trainer.policy_weights(1))
    };
    let (ppo_cpu, d_cpu, weights_cpu) = update(cpu);
    let (ppo, d, weights) = update(replicated);
    let floats = |data: &[u8]| -> Vec<f32> {
        data.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect()
    };
    let (mut max_difference, mut max_weight) = (0.0f64, 0.0f64);
    for (a, b) in weights_cpu.tensors.iter().zip(&weights.tensors) {
        assert_eq!(a.name, b.name, "both trainers export their tensors in one order");
        for (x, y) in floats(&a.data).into_iter().zip(floats(&b.data)) {
            max_difference = max_difference.max((x as f64 - y as f64).abs());
            max_weight = max_weight.max((x as f64).abs());
        }
    }
    let close = |a: f64, b: f64| (a - b).abs() <= LOSS_TOLERANCE * a.abs().max(b.abs()).max(1e-3);
    let agrees = max_difference <= WEIGHT_TOLERANCE
        && close(ppo_cpu.policy_loss, ppo.policy_loss)
        && close(ppo_cpu.value_loss, ppo.value_loss)
        && close(d_cpu.loss, d.loss);
    Ok(ParallelCheck {
        devices: devices.iter().map(|d| format!("{d:?}")).collect(),
        batch,
        policy_loss: [ppo_cpu.policy_loss, ppo.policy_loss],
        value_loss: [ppo_cpu.value_loss, ppo.value_loss],
        discriminator_loss: [d_cpu.loss, d.loss],
        max_weight_difference: max_difference,
        max_weight,
        agrees,
    })
}

/// The command: prints the check, and fails where the two updates differ.
pub fn run(args: &ParallelCheckArgs) -> anyhow::Result<()> {
    let devices = crate::parallel::parse_devices(&args.devices).map_err(anyhow::Error::msg)?;
    anyhow::ensure!(args.batch >= 64, "--batch must be at least 64 samples");
    let check = compare(&devices, args.batch)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&check)?);
    } else {
        println!("replicas on {} against one on the CPU, batch {}:", check.devices.join(", "), check.batch);
        let [a, b] = check.policy_loss;
        println!("  PPO policy loss        {a:.6} / {b:.6}");
        let [a, b] = check.value_loss;
        println!("  PPO value loss         {a:.6} / {b:.6}");
        let [a, b] = check.discriminator_loss;
        println!("  discriminator loss     {a:.6} / {b:.6}");
        println!(
            "  largest weight difference {:.2e} (largest weight {:.3})",
            check.max_weight_difference, check.max_weight
        );
    }
    anyhow::ensure!(
        check.agrees,
        "the data-parallel update on {} differs from the CPU's (weights by up to {:.2e}, tolerance {WEIGHT_TOLERANCE:.0e}; losses within {LOSS_TOLERANCE:.0e} relative)",
        args.devices,
        check.max_weight_difference
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_cpu_replicas_update_the_default_networks_as_one_does() {
        let check = compare(&[Device::Cpu, Device::Cpu], 1024).unwrap();
        assert!(check.agrees, "{check:?}");
        assert!(check.max_weight_difference < 1e-3, "{check:?}");
        assert!(check.max_weight > 0.01);
    }
}
