//! Behaviour cloning: a [`GaussianPolicy`] fitted to the expert's (s, a) by
//! maximum likelihood ([`bc_negative_log_likelihood`]). It is an algorithm of
//! its own (the BC baseline) and π_exp, the expert policy of Cus-GAIL's
//! collision-avoidance mechanism (trained before the generator, then frozen).

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::epoch::run_epoch;
use crate::losses::bc_negative_log_likelihood;
use crate::nets::{GaussianPolicy, NetworkConfig, PolicyInput};
use crate::optim::AdamConfig;
use crate::parallel::Replicated;
use crate::shuffle::Shuffler;

/// `[bc]` in an experiment config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    pub adam: AdamConfig,
    pub minibatch: usize,
    /// Hidden layer widths of the BC net (empty: `network.hidden`). A
    /// smaller π_exp makes the collision-avoidance mechanism cheaper in the
    /// actors, which run it beside the generator at every step.
    pub hidden: Vec<i64>,
}

impl Default for BcConfig {
    fn default() -> Self {
        Self {
            adam: AdamConfig { max_grad_norm: 1.0, ..AdamConfig::with_learning_rate(1e-3) },
            minibatch: 256,
            hidden: Vec::new(),
        }
    }
}

impl BcConfig {
    pub fn validate(&self) -> Result<(), String> {
        self.adam.validate("bc.adam")?;
        if self.minibatch == 0 {
            return Err("bc.minibatch must be >= 1".into());
        }
        if self.hidden.iter().any(|&w| !(1..=8192).contains(&w)) {
            return Err(format!("bc.hidden = {:?}: layer widths in 1..=8192 (empty: network.hidden)", self.hidden));
        }
        Ok(())
    }

    /// The BC net's shape: `network`'s, with this config's hidden layers.
    pub fn network(&self, network: &NetworkConfig) -> NetworkConfig {
        let hidden = if self.hidden.is_empty() { network.hidden.clone() } else { self.hidden.clone() };
        NetworkConfig { hidden, ..network.clone() }
    }
}

/// Expert samples: normalised observations [N, L], actions [N, A], and the
/// conditioning columns [N] i64.
pub struct ExpertBatch {
    pub observation: Tensor,
    pub action: Tensor,
    pub style: Tensor,
    pub latent: Tensor,
    pub command: Tensor,
}
crate::shard_by_rows!(ExpertBatch { observation, action, style, latent, command });

#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct BcStats {
    pub negative_log_likelihood: f64,
    /// RMSE of the policy mean against the expert action, per action unit.
    pub action_rmse: f64,
    pub minibatches: usize,
}

/// One epoch of maximum-likelihood steps over `batch`, on the policy that
/// `policy_of` picks out of the replicated model (the BC policy itself, or
/// the generator when GAIL starts from the BC solution).
pub fn bc_epoch<M: Send>(
    model: &mut Replicated<M>,
    policy_of: fn(&M) -> &GaussianPolicy,
    batch: &ExpertBatch,
    config: &BcConfig,
    shuffler: &mut Shuffler,
) -> BcStats {
    let minibatches = batch.shuffled_minibatches(config.minibatch, shuffler);
    let means = run_epoch(
        model,
        minibatches,
        |_| {},
        |model, shard| {
            let distribution = policy_of(model).forward(&input(shard));
            (bc_negative_log_likelihood(&distribution, &shard.action), ())
        },
    );
    BcStats {
        negative_log_likelihood: means.loss,
        action_rmse: action_rmse(policy_of(model.model()), batch),
        minibatches: means.minibatches,
    }
}

/// √E[(μ(s) − a_E)²] over all samples and action components.
pub fn action_rmse(policy: &GaussianPolicy, batch: &ExpertBatch) -> f64 {
    tch::no_grad(|| {
        let mean = policy.forward(&input(batch)).mean;
        (mean - &batch.action).square().mean(Kind::Float).sqrt().double_value(&[])
    })
}

fn input(batch: &ExpertBatch) -> PolicyInput<'_> {
    PolicyInput { observation: &batch.observation, style: &batch.style, latent: &batch.latent, command: &batch.command }
}
