//! Policy weights for the actors: the generator's variables and the
//! observation normaliser as a versioned, named tensor manifest
//! (`PolicyWeights`, `proto/cusgail/v1/weights.proto`), whose names and
//! shapes the actors' pure-Rust forward pass expects.

use std::collections::BTreeMap;

use cusgail_proto::cusgail::v1::{
    NamedTensor, ObservationFeature, ObservationSchema, PolicyArchitecture, PolicyWeights,
};
use tch::{Device, Kind, Tensor};

use crate::nets::{LogStdRange, NetworkConfig, ObservationShape};
use crate::normalizer::Normalizer;

/// The policy's log σ variable, exported clamped as the learner uses it.
const POLICY_LOG_STD: &str = "heads.log_std";

/// The manifest of the policy whose variables are `variables` (names under
/// `prefix`, which is stripped), with the normaliser it sees through.
pub fn policy_weights(
    version: u64,
    variables: &BTreeMap<String, Tensor>,
    prefix: &str,
    normalizer: &Normalizer,
    shape: ObservationShape,
    network: &NetworkConfig,
    schema: &ObservationSchema,
) -> PolicyWeights {
    let (mean, std) = normalizer.mean_and_std();
    let mut tensors =
        vec![named("normalizer.mean", &[mean.len() as u32], &mean), named("normalizer.std", &[std.len() as u32], &std)];
    for (name, variable) in variables {
        let Some(name) = name.strip_prefix(prefix) else { continue };
        let values = tch::no_grad(|| {
            let used = if name == POLICY_LOG_STD {
                LogStdRange::new(network, variable.device()).clamp(variable)
            } else {
                variable.shallow_clone()
            };
            used.to_device(Device::Cpu).to_kind(Kind::Float).contiguous()
        });
        let shape: Vec<u32> = values.size().iter().map(|&d| d as u32).collect();
        let data: Vec<f32> = Vec::try_from(&values.flatten(0, -1)).expect("f32 on the CPU");
        tensors.push(named(name, &shape, &data));
    }
    PolicyWeights {
        version,
        architecture: Some(PolicyArchitecture {
            frames: shape.frames as u32,
            frame_len: shape.frame_len as u32,
            gru_hidden: network.gru_hidden as u32,
            hidden: network.hidden.iter().map(|&h| h as u32).collect(),
            style_classes: network.style_classes() as u32,
            latent_codes: network.latent_codes as u32,
            branches: network.branches() as u32,
            action_low: network.action_low.to_vec(),
            action_high: network.action_high.to_vec(),
        }),
        schema: Some(schema.clone()),
        tensors,
        controlled_agents: 1,
        experiment: String::new(),
        // Counted by the trainer, which knows what each branch trained on.
        branch_samples: Vec::new(),
        // Set by the training loop, which knows the experiment's mechanism,
        // its next iteration's batch and whether it runs in lock-step.
        collision_avoidance: None,
        lockstep: None,
        rollout_samples: 0,
    }
}

/// A schema of `shape` with features named `f0`, `f1`, ...: for tests and
/// benchmarks that need a layout but no simulation.
pub fn numbered_schema(shape: ObservationShape) -> ObservationSchema {
    ObservationSchema {
        features: (0..shape.frame_len)
            .map(|i| ObservationFeature { name: format!("f{i}"), unit: "1".into(), group: "test".into() })
            .collect(),
        history_frames: shape.frames as u32,
        hash: 0,
    }
}

fn named(name: &str, shape: &[u32], values: &[f32]) -> NamedTensor {
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    NamedTensor { name: name.to_string(), shape: shape.to_vec(), data }
}
