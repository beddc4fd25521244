//! FLOPs of one learner iteration, counted from the networks' shapes: the
//! matrix products of the dense (and GRU) layers, 2 FLOPs per
//! multiply-add, in every pass the iteration runs. Elementwise work (tanh,
//! losses, Adam) is left out: for the default 256-256 networks it is about
//! 1 % of the products. `cusgail-learner bench` divides the machine's
//! measured matrix-product peak by this count for the roofline of training
//! throughput; `python/learner_bench.py --count-flops` counts the same
//! passes with PyTorch's FlopCounterMode (the bench prints both).

use serde::Serialize;

use crate::discriminator::DiscriminatorKind;
use crate::nets::ObservationShape;
use crate::trainer::TrainerConfig;

/// A chain of dense layers, (inputs, outputs) each, as one sample meets it.
#[derive(Clone, Debug)]
struct Layers(Vec<(f64, f64)>);

impl Layers {
    /// An MLP: `input`, then `hidden`, then `outputs` (0: no output layer).
    fn mlp(input: i64, hidden: &[i64], outputs: i64) -> Self {
        let widths: Vec<i64> =
            std::iter::once(input).chain(hidden.iter().copied()).chain((outputs > 0).then_some(outputs)).collect();
        Self(widths.windows(2).map(|w| (w[0] as f64, w[1] as f64)).collect())
    }

    /// y = x·Wᵀ + b, each layer: 2·in·out.
    fn forward(&self) -> f64 {
        self.0.iter().map(|&(i, o)| 2.0 * i * o).sum()
    }

    /// Forward, then backward to the weights (2·in·out a layer) and to each
    /// layer's input (2·in·out) but the first's: the data needs no gradient.
    fn training(&self) -> f64 {
        let first = self.0.first().map_or(0.0, |&(i, o)| 2.0 * i * o);
        3.0 * self.forward() - first
    }

    /// WGAN-GP's pass over interpolated inputs x̂ (a leaf that needs a
    /// gradient): the forward; ∇_x̂ with its graph (every layer's input
    /// product); then the loss's backward through both graphs: two products
    /// for each input-gradient product of a hidden layer (to its input and
    /// its weights) and two for its forward (the same). The output layer's
    /// forward is in the loss only where the score is not linear in the
    /// logits (`output_in_loss`: DC's logit of 1 − p_fake): then it costs
    /// the same four, else one (its weights' gradient).
    fn gradient_penalty(&self, output_in_loss: bool) -> f64 {
        let Some((&(i, o), hidden)) = self.0.split_last() else { return 0.0 };
        let output = 2.0 * i * o;
        let hidden: f64 = hidden.iter().map(|&(i, o)| 2.0 * i * o).sum();
        2.0 * self.forward() + 4.0 * hidden + if output_in_loss { 4.0 * output } else { output }
    }
}

/// FLOPs per sample of the batch, by pass, for one iteration.
#[derive(Clone, Debug, Default, Serialize)]
pub struct IterationFlops {
    /// The discriminator's reward pass over the generated samples (and
    /// InfoGAIL's posterior bonus).
    pub reward: f64,
    /// The critic's values for GAE.
    pub value: f64,
    /// `ppo.epochs` of policy and value forward and backward.
    pub ppo: f64,
    /// `discriminator.epochs` over pairs: expert and generated forward and
    /// backward, the gradient penalty's pass, InfoGAIL's posterior.
    pub discriminator: f64,
    pub total: f64,
}

/// What one adversarial iteration of `config` costs per rollout sample, on
/// observations of `shape`. Each PPO epoch runs (`ppo.target_kl` may stop
/// them sooner: this is the full count) and every discriminator epoch
/// (`max_accuracy` may skip them; its check pass is counted where set).
pub fn iteration_flops(config: &TrainerConfig, shape: ObservationShape) -> IterationFlops {
    let net = &config.network;
    let conditioned = net.style_classes() + net.latent_codes;
    // The policy's GRU over the frames (three gates of (input + hidden) ×
    // hidden a frame) runs in its training passes alone: the value net reads
    // the stacked frames, and rollouts are the actors'.
    let (policy_input, encoder_training) = if net.gru_hidden > 0 {
        let h = net.gru_hidden as f64;
        let frames = shape.frames as f64;
        let forward = frames * 3.0 * 2.0 * (shape.frame_len as f64 + h) * h;
        let input_side = frames * 3.0 * 2.0 * shape.frame_len as f64 * h;
        // The trunk's first layer then passes its gradient on to the GRU
        // (one product over its whole input), which `training` leaves out.
        let trunk_input = net.gru_hidden + conditioned;
        let to_encoder = 2.0 * trunk_input as f64 * net.hidden[0] as f64;
        (trunk_input, 3.0 * forward - input_side + to_encoder)
    } else {
        (shape.len() + conditioned, 0.0)
    };
    let policy = Layers::mlp(policy_input, &net.hidden, net.branches() * 2);
    let value = Layers::mlp(shape.len() + conditioned, &net.value_hidden, 1);
    let classes = config.discriminator_kind.unwrap_or(DiscriminatorKind::Binary).classes();
    let discriminator = Layers::mlp(shape.len() + 2, &net.discriminator_hidden, classes);
    let posterior =
        (net.latent_codes > 0).then(|| Layers::mlp(shape.len() + 2, &net.discriminator_hidden, net.latent_codes));
    let d = &config.discriminator;

    let reward = discriminator.forward() + posterior.as_ref().map_or(0.0, Layers::forward);
    let value_pass = value.forward();
    let ppo = config.ppo.epochs as f64 * (encoder_training + policy.training() + value.training());
    let check = if d.max_accuracy < 1.0 { 2.0 * discriminator.forward() } else { 0.0 };
    let penalty = if d.gradient_penalty > 0.0 { discriminator.gradient_penalty(classes > 1) } else { 0.0 };
    let per_epoch = 2.0 * discriminator.training() + penalty + posterior.as_ref().map_or(0.0, Layers::training);
    let discriminator_total = check + d.epochs as f64 * per_epoch;
    IterationFlops {
        reward,
        value: value_pass,
        ppo,
        discriminator: discriminator_total,
        total: reward + value_pass + ppo + discriminator_total,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::ExperimentConfig;

    /// The default experiment's count, pass by pass, against what PyTorch's
    /// FlopCounterMode formulas counted on the same passes
    /// (`python/learner_bench.py --batch 4096 --observation-len 288
    /// --gradient-penalty 10 --count-flops`, 2026-12-21).
    #[test]
    fn the_default_experiments_count_is_what_pytorch_counts() {
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../experiments/ps-gail.toml")).unwrap();
        let experiment = ExperimentConfig::from_toml(&text, "ps-gail.toml").unwrap();
        let flops = iteration_flops(&experiment.trainer(), ObservationShape { frames: 4, frame_len: 72 });
        assert_eq!(flops.reward, 280_064.0);
        assert_eq!(flops.value, 279_040.0);
        assert_eq!(flops.ppo, 4.0 * 1_380_864.0);
        assert_eq!(flops.discriminator, 3_062_272.0);
        assert_eq!(flops.total, 280_064.0 + 279_040.0 + 4.0 * 1_380_864.0 + 3_062_272.0);
    }

    #[test]
    fn a_pass_counts_every_layer_it_runs() {
        // 3 → 4 → 1: forward 2·(12 + 4) = 32; training adds the weights'
        // gradients (32) and the second layer's input gradient (8).
        let layers = Layers::mlp(3, &[4], 1);
        assert_eq!(layers.forward(), 32.0);
        assert_eq!(layers.training(), 72.0);
        // 2·32 + 4·24 (the hidden layer) + 8 (the output layer's weights).
        assert_eq!(layers.gradient_penalty(false), 168.0);
        // DC: the output layer's forward is in the loss too: 3 × 8 more.
        assert_eq!(layers.gradient_penalty(true), 192.0);
    }
}
