//! The PPO generator update (CleanRL's `ppo_continuous_action` loop, for
//! one batch of rollouts whose advantages are already computed): epochs ×
//! shuffled minibatches, each one data-parallel optimisation step of
//!
//! L = L^CLIP + c_V·L^V − c_H·E[H(π)]     (losses in [`crate::losses`])
//!
//! with advantages normalised per minibatch (before the batch is split
//! across devices, so that replicas see the same statistics).

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::epoch::{Diagnostics, run_epoch};
use crate::losses::{SurrogateDiagnostics, entropy_bonus, ppo_clipped_surrogate, value_loss};
use crate::nets::{ActionDistribution, ActorCritic, PolicyInput};
use crate::optim::AdamConfig;
use crate::parallel::Replicated;
use crate::shuffle::Shuffler;

/// `[ppo]` in an experiment config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    pub adam: AdamConfig,
    /// ε of the clipped surrogate.
    pub clip: f64,
    pub epochs: usize,
    pub minibatch: usize,
    /// Discount γ and GAE λ.
    pub gamma: f32,
    pub gae_lambda: f32,
    pub value_coefficient: f64,
    pub entropy_coefficient: f64,
    pub normalize_advantages: bool,
    /// Stop an update's epochs early once an epoch's mean approximate KL
    /// to the behaviour policy exceeds this (CleanRL's `target_kl`; 0: off).
    pub target_kl: f64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            adam: AdamConfig::with_learning_rate(3e-4),
            clip: 0.2,
            epochs: 4,
            minibatch: 512,
            gamma: 0.99,
            gae_lambda: 0.95,
            value_coefficient: 0.5,
            entropy_coefficient: 0.0,
            normalize_advantages: true,
            target_kl: 0.0,
        }
    }
}

impl PpoConfig {
    pub fn validate(&self) -> Result<(), String> {
        self.adam.validate("ppo.adam")?;
        let checks = [
            (self.clip > 0.0 && self.clip < 1.0, "ppo.clip must be in (0, 1)"),
            (self.epochs >= 1, "ppo.epochs must be >= 1"),
            (self.minibatch >= 1, "ppo.minibatch must be >= 1"),
            ((0.0..=1.0).contains(&self.gamma), "ppo.gamma must be in [0, 1]"),
            ((0.0..=1.0).contains(&self.gae_lambda), "ppo.gae_lambda must be in [0, 1]"),
            (self.value_coefficient >= 0.0, "ppo.value_coefficient must be >= 0"),
            (self.entropy_coefficient >= 0.0, "ppo.entropy_coefficient must be >= 0"),
            (self.target_kl >= 0.0, "ppo.target_kl must be >= 0 (0 = no early stop)"),
        ];
        checks.iter().find(|(ok, _)| !ok).map_or(Ok(()), |(_, message)| Err(message.to_string()))
    }
}

/// On-policy samples with their advantages, on the master device.
pub struct RolloutBatch {
    /// Normalised observations [N, L].
    pub observation: Tensor,
    /// [N, A] as sampled.
    pub action: Tensor,
    /// log π_old(a | s) [N].
    pub old_log_prob: Tensor,
    pub advantage: Tensor,
    pub returns: Tensor,
    /// [N] float: 1 where the policy chose the action, 0 where the
    /// collision-avoidance mechanism did (left out of the policy loss).
    pub policy_mask: Tensor,
    /// [N] i64.
    pub style: Tensor,
    pub latent: Tensor,
    pub command: Tensor,
}
crate::shard_by_rows!(RolloutBatch {
    observation,
    action,
    old_log_prob,
    advantage,
    returns,
    policy_mask,
    style,
    latent,
    command
});

/// Means over an update's minibatches: what CleanRL logs per iteration.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct PpoStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    /// The policy's mean σ per action (acceleration m/s², yaw rate rad/s):
    /// what `network.min_std` floors.
    pub std: [f64; 2],
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub grad_norm: f64,
    pub minibatches: usize,
    pub samples: usize,
}

/// What one shard of a step reports.
#[derive(Default)]
struct ShardStats {
    policy_loss: f64,
    value_loss: f64,
    entropy: f64,
    std: [f64; 2],
    surrogate: SurrogateDiagnostics,
}

impl Diagnostics for ShardStats {
    fn add_weighted(&mut self, weight: f64, other: &Self) {
        self.policy_loss += weight * other.policy_loss;
        self.value_loss += weight * other.value_loss;
        self.entropy += weight * other.entropy;
        for (sum, std) in self.std.iter_mut().zip(other.std) {
            *sum += weight * std;
        }
        self.surrogate.approx_kl += weight * other.surrogate.approx_kl;
        self.surrogate.clip_fraction += weight * other.surrogate.clip_fraction;
    }
}

/// One epoch: every sample of `batch` once, in shuffled minibatches.
pub fn ppo_epoch(
    actor_critic: &mut Replicated<ActorCritic>,
    batch: &RolloutBatch,
    config: &PpoConfig,
    shuffler: &mut Shuffler,
) -> PpoStats {
    let normalize = |minibatch: &mut RolloutBatch| {
        if config.normalize_advantages && minibatch.advantage.size()[0] > 1 {
            let a = &minibatch.advantage;
            minibatch.advantage = (a - a.mean(Kind::Float)) / (a.std(true) + 1e-8);
        }
    };
    let minibatches = batch.shuffled_minibatches(config.minibatch, shuffler);
    let means = run_epoch(actor_critic, minibatches, normalize, |model, shard| {
        let input = PolicyInput {
            observation: &shard.observation,
            style: &shard.style,
            latent: &shard.latent,
            command: &shard.command,
        };
        let distribution = model.policy.forward(&input);
        let (policy_loss, surrogate) = ppo_clipped_surrogate(
            &distribution.log_prob(&shard.action),
            &shard.old_log_prob,
            &shard.advantage,
            &shard.policy_mask,
            config.clip,
        );
        let value_loss = value_loss(&model.value.forward(&input), &shard.returns);
        let entropy = entropy_bonus(&distribution);
        let loss = &policy_loss + config.value_coefficient * &value_loss - config.entropy_coefficient * &entropy;
        let stats = ShardStats {
            policy_loss: policy_loss.double_value(&[]),
            value_loss: value_loss.double_value(&[]),
            entropy: entropy.double_value(&[]),
            std: mean_std(&distribution),
            surrogate,
        };
        (loss, stats)
    });
    let shards = &means.diagnostics;
    PpoStats {
        policy_loss: shards.policy_loss,
        value_loss: shards.value_loss,
        entropy: shards.entropy,
        std: shards.std,
        approx_kl: shards.surrogate.approx_kl,
        clip_fraction: shards.surrogate.clip_fraction,
        grad_norm: means.grad_norm,
        minibatches: means.minibatches,
        samples: means.rows,
    }
}

/// σ per action, averaged over the rows (each row's CIL branch has its own).
fn mean_std(distribution: &ActionDistribution) -> [f64; 2] {
    let std = distribution.log_std.detach().exp().reshape([-1, 2]).mean_dim(0i64, false, Kind::Float);
    [std.double_value(&[0]), std.double_value(&[1])]
}

/// GAE over a batch of rollout samples as replay serves them: rows of many
/// agents, each agent's steps in order. Rows are grouped by (actor, episode,
/// agent); a group whose last row is not terminal is bootstrapped with that
/// row's value (its successor is in a later batch, or was cut at the
/// horizon). Returns (advantages, returns), one per row.
pub fn advantages_by_agent(
    samples: &cusgail_proto::cusgail::v1::TrajectoryChunk,
    rewards: &[f32],
    values: &[f32],
    discount: crate::losses::Discount,
) -> (Vec<f32>, Vec<f32>) {
    let n = samples.samples as usize;
    let mut groups: std::collections::HashMap<(u32, u64, u32), Vec<usize>> = std::collections::HashMap::new();
    for row in 0..n {
        groups.entry((samples.actor_id[row], samples.episode_id[row], samples.agent_id[row])).or_default().push(row);
    }
    let (mut advantages, mut returns) = (vec![0.0; n], vec![0.0; n]);
    let (mut r, mut v, mut d, mut a, mut ret) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for rows in groups.values() {
        r.clear();
        v.clear();
        d.clear();
        r.extend(rows.iter().map(|&i| rewards[i]));
        v.extend(rows.iter().map(|&i| values[i]));
        d.extend(rows.iter().map(|&i| samples.done[i]));
        a.resize(rows.len(), 0.0);
        ret.resize(rows.len(), 0.0);
        let bootstrap = *v.last().unwrap();
        crate::losses::generalised_advantage_estimation(&r, &v, &d, bootstrap, discount, &mut a, &mut ret);
        for (k, &i) in rows.iter().enumerate() {
            advantages[i] = a[k];
            returns[i] = ret[k];
        }
    }
    (advantages, returns)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::losses::Discount;
    use cusgail_proto::cusgail::v1::TrajectoryChunk;

    #[test]
    fn advantages_follow_each_agent_separately() {
        // Two agents interleaved; agent 1 ends terminal, agent 2 is bootstrapped.
        let samples = TrajectoryChunk {
            samples: 4,
            done: vec![false, false, true, false],
            agent_id: vec![1, 2, 1, 2],
            episode_id: vec![5, 5, 5, 5],
            actor_id: vec![0; 4],
            ..Default::default()
        };
        let discount = Discount { gamma: 0.5, lambda: 1.0 };
        let (a, r) = advantages_by_agent(&samples, &[1.0, 2.0, 1.0, 2.0], &[0.0, 1.0, 0.0, 1.0], discount);
        // Agent 1: Â_1 = 1 (terminal); Â_0 = 1 + 0.5·0 − 0 + 0.5·1 = 1.5.
        assert_eq!((a[0], a[2]), (1.5, 1.0));
        // Agent 2: bootstrap V = 1: Â_1 = 2 + 0.5 − 1 = 1.5; Â_0 = 2 + 0.5 − 1 + 0.5·1.5 = 2.25.
        assert_eq!((a[1], a[3]), (2.25, 1.5));
        assert_eq!(r[1], 3.25);
    }

    #[test]
    fn mean_std_averages_each_action_over_the_rows() {
        // Two rows on different CIL branches: σ (0.2, 0.01) and (0.4, 0.03).
        let log_std = Tensor::from_slice(&[0.2f32, 0.01, 0.4, 0.03]).reshape([2, 2]).log();
        let distribution = ActionDistribution { mean: Tensor::zeros([2, 2], tch::kind::FLOAT_CPU), log_std };
        let [acceleration, yaw_rate] = mean_std(&distribution);
        assert!((acceleration - 0.3).abs() < 1e-6 && (yaw_rate - 0.02).abs() < 1e-6, "{acceleration} {yaw_rate}");
    }
}
