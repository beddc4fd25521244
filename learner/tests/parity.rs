//! The actors' pure-Rust forward pass (`cusgail_policy::policy`) computes what
//! the learner's libtorch policy computes, from the exported weights alone:
//! random batches through both agree for every branch, with and without the
//! GRU, style and latent conditioning.
//!
//! The bound is 1e-4 relative: both sides add in f32, the gemm crate and
//! libtorch's kernels in different orders that also change with the CPU's
//! vector width (on a CI machine the CIL net's mean differed by 3e-5
//! relative, three times what this machine shows). A wrong weight, branch or
//! normaliser is off by far more than that.

use cusgail_learner::nets::{NetworkConfig, ObservationShape, PolicyInput};
use cusgail_learner::trainer::{Trainer, TrainerConfig};
use cusgail_policy::policy::{Policy, PolicyInput as ActorInput, PolicyOutput, Scratch};
use tch::{Device, Kind, Tensor};

fn check(network: NetworkConfig, shape: ObservationShape, batch: usize, seed: i64) {
    let config = TrainerConfig { network: network.clone(), seed: seed as u64, ..Default::default() };
    let mut trainer = Trainer::new(config, cusgail_learner::export::numbered_schema(shape), &[Device::Cpu]);
    tch::manual_seed(seed);
    // A normaliser that is not the identity.
    let stats = Tensor::randn([256, shape.len()], tch::kind::FLOAT_CPU) * 3.0 + 1.5;
    trainer.update_normalizer(&Vec::<f32>::try_from(&stats.flatten(0, -1)).unwrap());
    let policy = Policy::from_weights(&trainer.policy_weights(7)).expect("exported weights load");
    assert_eq!(policy.version(), 7);

    let raw = Tensor::randn([batch as i64, shape.len()], tch::kind::FLOAT_CPU) * 4.0;
    let observations: Vec<f32> = Vec::try_from(&raw.flatten(0, -1)).unwrap();
    let styles: Vec<u32> = (0..batch).map(|i| if network.style_conditioning { (i % 4) as u32 } else { 0 }).collect();
    let latents: Vec<u32> = (0..batch)
        .map(|i| if network.latent_codes > 0 { (i as i64 % network.latent_codes) as u32 } else { 0 })
        .collect();
    let commands: Vec<u32> = (0..batch).map(|i| (i as i64 % network.branches()) as u32).collect();
    let ids = |v: &[u32]| Tensor::from_slice(&v.iter().map(|&x| x as i64).collect::<Vec<_>>());
    let (style, latent, command) = (ids(&styles), ids(&latents), ids(&commands));
    let expected = tch::no_grad(|| {
        let x = trainer.normalize_tensor(&raw);
        trainer.actor_critic().policy.forward(&PolicyInput {
            observation: &x,
            style: &style,
            latent: &latent,
            command: &command,
        })
    });
    let expected_mean: Vec<f32> = Vec::try_from(&expected.mean.to_kind(Kind::Float).flatten(0, -1)).unwrap();
    let expected_log_std: Vec<f32> = Vec::try_from(&expected.log_std.flatten(0, -1)).unwrap();

    let latents_in: &[u32] = if network.latent_codes > 0 { &latents } else { &[] };
    let input = ActorInput { observations: &observations, styles: &styles, latents: latents_in, commands: &commands };
    let (mut scratch, mut out) = (Scratch::default(), PolicyOutput::default());
    policy.forward(input, &mut scratch, &mut out).expect("valid input");
    assert_eq!(out.mean.len(), batch * 2);
    for (i, (a, b)) in out.mean.iter().zip(&expected_mean).enumerate() {
        assert!(
            (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
            "mean[{i}] (sample {}, branch {}): Rust {a} vs libtorch {b}",
            i / 2,
            commands[i / 2]
        );
    }
    for (i, (a, b)) in out.log_std.iter().zip(&expected_log_std).enumerate() {
        assert!((a - b).abs() <= 1e-4, "log_std[{i}]: Rust {a} vs libtorch {b}");
    }
}

const SHAPE: ObservationShape = ObservationShape { frames: 3, frame_len: 71 };

#[test]
fn mlp_policy_agrees() {
    for batch in [1, 17, 256] {
        check(NetworkConfig::default(), SHAPE, batch, batch as i64);
    }
}

#[test]
fn cil_branches_and_conditioning_agree() {
    let network = NetworkConfig {
        cil: true,
        style_conditioning: true,
        latent_codes: 4,
        hidden: vec![64, 48, 32],
        ..Default::default()
    };
    check(network, SHAPE, 100, 3);
}

#[test]
fn temporal_gru_policy_agrees() {
    let network =
        NetworkConfig { gru_hidden: 32, cil: true, style_conditioning: true, hidden: vec![64], ..Default::default() };
    check(network, SHAPE, 50, 4);
    check(NetworkConfig { gru_hidden: 16, ..Default::default() }, ObservationShape { frames: 1, frame_len: 71 }, 9, 5);
}
