//! InfoGAIL's posterior Q(c | s, a) (Li et al. 2017): one epoch of its
//! update on the generated pairs and the codes their agents drove with, and
//! the mutual-information bonus it gives the generator. The losses are
//! `losses::infogail_posterior_loss` and `losses::infogail_reward`.

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::epoch::{Diagnostics, run_epoch};
use crate::losses::{infogail_posterior_loss, infogail_reward};
use crate::nets::Posterior;
use crate::parallel::Replicated;
use crate::shuffle::Shuffler;

/// `[infogail]`: the weight of the mutual-information bonus.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InfoGailConfig {
    /// λ_I in r = r_GAIL + λ_I·log Q(c | s, a).
    pub mutual_information_weight: f64,
}

impl Default for InfoGailConfig {
    fn default() -> Self {
        Self { mutual_information_weight: 0.1 }
    }
}

impl InfoGailConfig {
    pub fn validate(&self) -> Result<(), String> {
        let weight = self.mutual_information_weight;
        if !(weight.is_finite() && (0.0..=100.0).contains(&weight)) {
            return Err(format!("infogail.mutual_information_weight = {weight}: must be in 0..=100"));
        }
        Ok(())
    }
}

/// Generated pairs with the latent code each agent drove with.
pub struct LatentBatch {
    /// Normalised observations [N, L] and actions [N, A].
    pub observation: Tensor,
    pub action: Tensor,
    /// [N] i64 in 0..latent_codes.
    pub latent: Tensor,
}
crate::shard_by_rows!(LatentBatch { observation, action, latent });

#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct PosteriorStats {
    /// −E[log Q(c | s, a)].
    pub loss: f64,
    /// Share of pairs whose most likely code is the one driven.
    pub accuracy: f64,
}

#[derive(Default)]
struct Accuracy(f64);

impl Diagnostics for Accuracy {
    fn add_weighted(&mut self, weight: f64, other: &Self) {
        self.0 += weight * other.0;
    }
}

/// One epoch of the posterior over `batch` in shuffled minibatches.
pub fn posterior_epoch(
    posterior: &mut Replicated<Posterior>,
    batch: &LatentBatch,
    minibatch: usize,
    shuffler: &mut Shuffler,
) -> PosteriorStats {
    let means = run_epoch(
        posterior,
        batch.shuffled_minibatches(minibatch, shuffler),
        |_| {},
        |q, shard| {
            let logits = q.forward(&shard.observation, &shard.action);
            let hits = logits.argmax(-1, false).eq_tensor(&shard.latent).to_kind(Kind::Float).mean(Kind::Float);
            (infogail_posterior_loss(&logits, &shard.latent), Accuracy(hits.double_value(&[])))
        },
    );
    PosteriorStats { loss: means.loss, accuracy: means.diagnostics.0 }
}

/// λ_I·log Q(c | s, a) for every pair of `batch`, [N], without gradient.
pub fn mutual_information_bonus(posterior: &Posterior, batch: &LatentBatch, weight: f64) -> Tensor {
    tch::no_grad(|| infogail_reward(&posterior.forward(&batch.observation, &batch.action), &batch.latent, weight))
}
