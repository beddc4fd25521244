//! The discriminator update and the rewards it gives the generator.
//!
//! GAIL's discriminator is binary (expert vs generated); Cus-GAIL's DC
//! discriminator has four classes (fake, conservative, normal, aggressive).
//! Both carry seed 001's balance penalty (losses in [`crate::losses`]).

use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::epoch::run_epoch;
use crate::losses::{
    DiscriminatorDiagnostics, dc_discriminator_loss, dc_expert_logit, dc_reward, dc_unknown_style_reward,
    gail_discriminator_loss, gail_reward, gradient_penalty,
};
use crate::nets::{DC_CLASSES, Discriminator};
use crate::optim::AdamConfig;
use crate::parallel::{Replicated, Shard};
use crate::shuffle::Shuffler;

/// Which discriminator an algorithm uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DiscriminatorKind {
    /// GAIL: D(s, a) = P(expert).
    Binary,
    /// Cus-GAIL's DC: softmax over fake and the driver styles.
    DriverClasses,
}

impl DiscriminatorKind {
    pub fn classes(self) -> i64 {
        match self {
            Self::Binary => 1,
            Self::DriverClasses => DC_CLASSES,
        }
    }
}

/// `[discriminator]` in an experiment config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DiscriminatorConfig {
    pub adam: AdamConfig,
    /// γ of the balance penalty γ·E[(D(s_E, a_E) − D(s_G, a_G))²]; 0 turns it off.
    pub balance_penalty: f64,
    pub epochs: usize,
    /// Pairs (one expert, one generated sample each) per minibatch.
    pub minibatch: usize,
    /// DC reward: σ of the cluster-centre weight and its floor.
    pub centre_scale: f64,
    pub centre_min_weight: f64,
    /// The update schedule: an iteration skips the discriminator's epochs
    /// when, before them, it already tells the iteration's pairs apart
    /// better than this accuracy (1: never skips), so it cannot run away
    /// from the generator.
    pub max_accuracy: f64,
    /// λ of WGAN-GP's gradient penalty λ·E[(‖∇_x̂ logit D(x̂)‖ − 1)²] on
    /// points between expert and generated pairs; 0 turns it off.
    pub gradient_penalty: f64,
}

impl Default for DiscriminatorConfig {
    fn default() -> Self {
        Self {
            adam: AdamConfig { max_grad_norm: 1.0, ..AdamConfig::with_learning_rate(1e-4) },
            balance_penalty: 1.5,
            epochs: 1,
            minibatch: 512,
            centre_scale: 1.0,
            centre_min_weight: 0.5,
            max_accuracy: 1.0,
            gradient_penalty: 0.0,
        }
    }
}

impl DiscriminatorConfig {
    pub fn validate(&self) -> Result<(), String> {
        self.adam.validate("discriminator.adam")?;
        if !(self.balance_penalty >= 0.0 && self.balance_penalty.is_finite()) {
            return Err(format!("discriminator.balance_penalty = {}: must be >= 0 (0 = off)", self.balance_penalty));
        }
        if self.epochs == 0 || self.minibatch == 0 {
            return Err("discriminator.epochs and discriminator.minibatch must be >= 1".into());
        }
        if !(self.centre_scale > 0.0 && (0.0..=1.0).contains(&self.centre_min_weight)) {
            return Err("discriminator.centre_scale must be > 0 and centre_min_weight in [0, 1]".into());
        }
        if !(0.0..=1e4).contains(&self.gradient_penalty) {
            return Err(format!(
                "discriminator.gradient_penalty = {}: must be in [0, 10000] (0 = off; WGAN-GP uses 10)",
                self.gradient_penalty
            ));
        }
        if !(0.5..=1.0).contains(&self.max_accuracy) {
            return Err(format!(
                "discriminator.max_accuracy = {}: must be in [0.5, 1] (1: never skip an update)",
                self.max_accuracy
            ));
        }
        Ok(())
    }
}

/// Expert and generated pairs, row i of one beside row i of the other.
pub struct PairBatch {
    /// Normalised observations [N, L] and actions [N, A].
    pub expert_observation: Tensor,
    pub expert_action: Tensor,
    /// [N] i64 in 1..=3 (DC only).
    pub expert_style: Tensor,
    pub generated_observation: Tensor,
    pub generated_action: Tensor,
}
crate::shard_by_rows!(PairBatch {
    expert_observation,
    expert_action,
    expert_style,
    generated_observation,
    generated_action
});

/// Means over an update's minibatches.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct DiscriminatorStats {
    pub loss: f64,
    pub cross_entropy: f64,
    pub penalty: f64,
    pub gradient_penalty: f64,
    pub d_expert: f64,
    pub d_generated: f64,
    pub accuracy: f64,
    pub grad_norm: f64,
    pub minibatches: usize,
    pub pairs: usize,
}

/// A minibatch of pairs with, when the gradient penalty is on, each pair's
/// interpolation weight ε (drawn from the trainer's shuffler, so a resumed
/// run draws the same ones).
struct Minibatch {
    pairs: PairBatch,
    mix: Option<Tensor>,
}

impl Shard for Minibatch {
    fn rows(&self) -> i64 {
        self.pairs.rows()
    }

    fn shard(&self, start: i64, len: i64, device: tch::Device) -> Self {
        Self {
            pairs: self.pairs.shard(start, len, device),
            mix: self.mix.as_ref().map(|mix| mix.narrow(0, start, len).to_device(device)),
        }
    }
}

/// One epoch over the pairs of `batch`, in shuffled minibatches.
pub fn discriminator_epoch(
    discriminator: &mut Replicated<Discriminator>,
    batch: &PairBatch,
    config: &DiscriminatorConfig,
    shuffler: &mut Shuffler,
) -> DiscriminatorStats {
    let minibatches = batch
        .shuffled_minibatches(config.minibatch, shuffler)
        .into_iter()
        .map(|pairs| {
            let mix = (config.gradient_penalty > 0.0)
                .then(|| shuffler.uniform(pairs.rows() as usize, pairs.expert_observation.device()));
            Minibatch { pairs, mix }
        })
        .collect();
    let means = run_epoch(
        discriminator,
        minibatches,
        |_| {},
        |d, minibatch| {
            let (loss, mut diagnostics) = discriminator_loss(d, &minibatch.pairs, config);
            let Some(mix) = &minibatch.mix else { return (loss, diagnostics) };
            let pairs = &minibatch.pairs;
            let score = |input: &Tensor| {
                let logits = d.logits(input);
                if d.classes == 1 { logits } else { dc_expert_logit(&logits) }
            };
            let penalty = gradient_penalty(
                score,
                &d.input(&pairs.expert_observation, &pairs.expert_action),
                &d.input(&pairs.generated_observation, &pairs.generated_action),
                mix,
                config.gradient_penalty,
            );
            diagnostics.gradient_penalty = penalty.double_value(&[]);
            (loss + penalty, diagnostics)
        },
    );
    let d = &means.diagnostics;
    DiscriminatorStats {
        loss: means.loss,
        cross_entropy: d.cross_entropy,
        penalty: d.penalty,
        gradient_penalty: d.gradient_penalty,
        d_expert: d.d_expert,
        d_generated: d.d_generated,
        accuracy: d.accuracy,
        grad_norm: means.grad_norm,
        minibatches: means.minibatches,
        pairs: means.rows,
    }
}

/// GAIL's or DC's loss of `d` on `pairs`, with its diagnostics.
fn discriminator_loss(
    d: &Discriminator,
    pairs: &PairBatch,
    config: &DiscriminatorConfig,
) -> (Tensor, DiscriminatorDiagnostics) {
    let expert = d.forward(&pairs.expert_observation, &pairs.expert_action);
    let generated = d.forward(&pairs.generated_observation, &pairs.generated_action);
    if d.classes == 1 {
        gail_discriminator_loss(&expert, &generated, config.balance_penalty)
    } else {
        dc_discriminator_loss(&expert, &pairs.expert_style, &generated, config.balance_penalty)
    }
}

/// `d`'s loss and diagnostics on all of `batch`, without an update (no
/// minibatches): the update schedule's test (`max_accuracy`).
pub fn discriminator_check(d: &Discriminator, batch: &PairBatch, config: &DiscriminatorConfig) -> DiscriminatorStats {
    let (loss, diagnostics) = tch::no_grad(|| discriminator_loss(d, batch, config));
    DiscriminatorStats {
        loss: loss.double_value(&[]),
        cross_entropy: diagnostics.cross_entropy,
        penalty: diagnostics.penalty,
        d_expert: diagnostics.d_expert,
        d_generated: diagnostics.d_generated,
        accuracy: diagnostics.accuracy,
        pairs: batch.expert_observation.size()[0] as usize,
        ..Default::default()
    }
}

/// The generator's reward for generated pairs: −log(1 − D) for GAIL; for DC
/// the class-aware reward of an agent of `style` (1..=3; 0 = unknown is
/// rewarded as GAIL would, with D = 1 − p_fake) at `centre_distance` from
/// its style's centre. All [N]; returns [N] without gradient.
pub fn generator_reward(
    discriminator: &Discriminator,
    observation: &Tensor,
    action: &Tensor,
    style: &Tensor,
    centre_distance: &Tensor,
    config: &DiscriminatorConfig,
) -> Tensor {
    tch::no_grad(|| {
        let logits = discriminator.forward(observation, action);
        if discriminator.classes == 1 {
            return gail_reward(&logits);
        }
        let known = style.gt(0);
        let class_aware =
            dc_reward(&logits, &style.clamp_min(1), centre_distance, config.centre_scale, config.centre_min_weight);
        class_aware.where_self(&known, &dc_unknown_style_reward(&logits))
    })
}
