//! Every loss and reward of the algorithms, each in one function named after
//! the paper's term, with its equation. Tensor shapes: B samples, A action
//! width, C classes. Losses return scalars to *minimise*.
//!
//! Seeds: 001 is the PS-GAIL paper with the balance penalty (§2.2, eqs. 1–5),
//! 000 is the Cus-GAIL paper (DC, CIL); PPO is Schulman et al. 2017; GAE is
//! Schulman et al. 2016; InfoGAIL is Li et al. 2017.

use tch::{Kind, Reduction, Tensor};

use crate::nets::ActionDistribution;

/// PPO's clipped surrogate objective, negated, over the samples whose
/// action the policy chose (mask m = 1):
///
/// L^CLIP = −Σ m·min(ρ·Â, clip(ρ, 1 − ε, 1 + ε)·Â) / Σ m,  ρ = π(a|s) / π_old(a|s)
///
/// A sample whose action the collision-avoidance mechanism took from its
/// state library (m = 0) was not drawn from π_old, so ρ is no importance
/// ratio for it: it is left out here (its reward still trains the critic).
/// `log_prob`, `old_log_prob`, `advantages`, `mask`: [B]. Also returns what
/// PPO users watch: the approximate KL E[(ρ − 1) − log ρ] and the fraction
/// of samples whose ratio was clipped.
pub fn ppo_clipped_surrogate(
    log_prob: &Tensor,
    old_log_prob: &Tensor,
    advantages: &Tensor,
    mask: &Tensor,
    clip: f64,
) -> (Tensor, SurrogateDiagnostics) {
    let log_ratio = log_prob - old_log_prob;
    let ratio = log_ratio.exp();
    let unclipped = &ratio * advantages;
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * advantages;
    let loss = -(unclipped.minimum(&clipped) * mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0);
    let diagnostics = tch::no_grad(|| SurrogateDiagnostics {
        approx_kl: ((&ratio - 1.0) - &log_ratio).mean(Kind::Float).double_value(&[]),
        clip_fraction: (&ratio - 1.0).abs().gt(clip).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]),
    });
    (loss, diagnostics)
}

#[derive(Clone, Copy, Debug, Default)]
pub struct SurrogateDiagnostics {
    pub approx_kl: f64,
    pub clip_fraction: f64,
}

/// The critic's regression to the GAE returns: L^V = ½·E[(V(s) − R̂)²].
/// `values`, `returns`: [B].
pub fn value_loss(values: &Tensor, returns: &Tensor) -> Tensor {
    0.5 * (values - returns).square().mean(Kind::Float)
}

/// Entropy bonus term E[H(π(·|s))] (subtracted from the loss, scaled by the
/// entropy coefficient, to keep exploring).
pub fn entropy_bonus(distribution: &ActionDistribution) -> Tensor {
    distribution.entropy().mean(Kind::Float)
}

/// GAE's discount γ and its bias–variance trade-off λ.
#[derive(Clone, Copy, Debug)]
pub struct Discount {
    pub gamma: f32,
    pub lambda: f32,
}

/// Generalised advantage estimation over one agent's consecutive steps:
///
/// δ_t = r_t + γ·V(s_{t+1})·(1 − done_t) − V(s_t)
/// Â_t = δ_t + γλ·(1 − done_t)·Â_{t+1},   R̂_t = Â_t + V(s_t)
///
/// `next_value` is V of the state after the last step (ignored when that
/// step is terminal). A step that ends an episode without being terminal
/// (truncated at the horizon) must be the last of the slice: its successor is
/// bootstrapped from `next_value`. Writes advantages and returns.
pub fn generalised_advantage_estimation(
    rewards: &[f32],
    values: &[f32],
    done: &[bool],
    next_value: f32,
    Discount { gamma, lambda }: Discount,
    advantages: &mut [f32],
    returns: &mut [f32],
) {
    let n = rewards.len();
    assert!(values.len() == n && done.len() == n && advantages.len() == n && returns.len() == n);
    let mut next_advantage = 0.0;
    let mut next_value = next_value;
    for t in (0..n).rev() {
        let alive = if done[t] { 0.0 } else { 1.0 };
        let delta = rewards[t] + gamma * next_value * alive - values[t];
        next_advantage = delta + gamma * lambda * alive * next_advantage;
        advantages[t] = next_advantage;
        returns[t] = next_advantage + values[t];
        next_value = values[t];
    }
}

/// GAIL's discriminator loss with seed 001's balance penalty (eqs. 1, 4, 5),
/// negated to be minimised:
///
/// L_D = −E_E[log D(s, a)] − E_G[log(1 − D(s, a))] + γ·E[(D(s_E, a_E) − D(s_G, a_G))²]
///
/// with D = σ(logit), the probability that a pair is the expert's.
/// `expert_logits`, `generated_logits`: [B] (paired row by row for the
/// penalty). γ = 0 turns the penalty off.
pub fn gail_discriminator_loss(
    expert_logits: &Tensor,
    generated_logits: &Tensor,
    balance_penalty: f64,
) -> (Tensor, DiscriminatorDiagnostics) {
    let bce = expert_logits.binary_cross_entropy_with_logits::<Tensor>(
        &expert_logits.ones_like(),
        None,
        None,
        Reduction::Mean,
    ) + generated_logits.binary_cross_entropy_with_logits::<Tensor>(
        &generated_logits.zeros_like(),
        None,
        None,
        Reduction::Mean,
    );
    let (d_expert, d_generated) = (expert_logits.sigmoid(), generated_logits.sigmoid());
    let penalty = balance_penalty_term(&d_expert, &d_generated, balance_penalty);
    let diagnostics = DiscriminatorDiagnostics::of(&bce, &penalty, &d_expert, &d_generated);
    (bce + penalty, diagnostics)
}

/// Cus-GAIL's DC discriminator loss: cross-entropy of a softmax over {fake,
/// conservative, normal, aggressive}, where an expert pair's class is its
/// driver style and every generated pair's class is fake; plus the balance
/// penalty with D(s, a) = 1 − p_fake(s, a):
///
/// L_DC = −E_E[log p_{style}(s, a)] − E_G[log p_fake(s, a)] + γ·E[(D(s_E, a_E) − D(s_G, a_G))²]
///
/// `expert_logits`, `generated_logits`: [B, 4]; `expert_style`: [B] i64 in
/// 1..=3.
pub fn dc_discriminator_loss(
    expert_logits: &Tensor,
    expert_style: &Tensor,
    generated_logits: &Tensor,
    balance_penalty: f64,
) -> (Tensor, DiscriminatorDiagnostics) {
    let fake = generated_logits.zeros_like().select(1, 0).to_kind(Kind::Int64);
    let cross_entropy =
        expert_logits.cross_entropy_for_logits(expert_style) + generated_logits.cross_entropy_for_logits(&fake);
    let d_expert = 1.0 - expert_logits.softmax(-1, Kind::Float).select(1, 0);
    let d_generated = 1.0 - generated_logits.softmax(-1, Kind::Float).select(1, 0);
    let penalty = balance_penalty_term(&d_expert, &d_generated, balance_penalty);
    let diagnostics = DiscriminatorDiagnostics::of(&cross_entropy, &penalty, &d_expert, &d_generated);
    (cross_entropy + penalty, diagnostics)
}

/// Seed 001 eq. 4: p = γ·E[(D(s_E, a_E) − D(s_G, a_G))²]. It vanishes when
/// the discriminator rates both sides alike (at convergence) and grows as it
/// runs to the extremes that precede a collapse.
fn balance_penalty_term(d_expert: &Tensor, d_generated: &Tensor, gamma: f64) -> Tensor {
    gamma * (d_expert - d_generated).square().mean(Kind::Float)
}

/// WGAN-GP's gradient penalty (Gulrajani et al., 2017; the original PS-GAIL's
/// critic had it) on the discriminator's input x = (s, a):
///
/// GP = λ·E[(‖∇_x̂ f(x̂)‖₂ − 1)²],  x̂ = ε·x_E + (1 − ε)·x_G,  ε ~ U[0, 1)
///
/// on lines between paired expert and generated inputs, f the logit of D
/// ([`dc_expert_logit`] for DC). It keeps D's slope near 1 between the two
/// distributions, so D cannot grow arbitrarily sharp and sure ahead of the
/// generator. `score`: [N, L + A] → [N]; `mix`: ε, [N].
pub fn gradient_penalty(
    score: impl Fn(&Tensor) -> Tensor,
    expert_input: &Tensor,
    generated_input: &Tensor,
    mix: &Tensor,
    lambda: f64,
) -> Tensor {
    let epsilon = mix.unsqueeze(1);
    let rest: Tensor = 1.0 - &epsilon;
    let expert_part: Tensor = &epsilon * expert_input;
    let between = (expert_part + rest * generated_input).detach().set_requires_grad(true);
    let gradient = Tensor::run_backward(&[score(&between).sum(Kind::Float)], &[&between], true, true).remove(0);
    let norm = (gradient.square().sum_dim_intlist(1, false, Kind::Float) + 1e-12).sqrt();
    lambda * (norm - 1.0).square().mean(Kind::Float)
}

/// DC's D = 1 − p_fake as a logit, from the four logits [B, 4]:
/// log Σ_style p_style − log p_fake = logsumexp(styles' logits) − fake's logit.
pub fn dc_expert_logit(logits: &Tensor) -> Tensor {
    logits.narrow(1, 1, logits.size()[1] - 1).logsumexp(1, false) - logits.select(1, 0)
}

/// What a GAIL practitioner watches to see a collapse coming.
#[derive(Clone, Copy, Debug, Default)]
pub struct DiscriminatorDiagnostics {
    /// Cross-entropy part of the loss.
    pub cross_entropy: f64,
    pub penalty: f64,
    /// The gradient penalty (0 when off).
    pub gradient_penalty: f64,
    /// Mean D on expert and generated pairs.
    pub d_expert: f64,
    pub d_generated: f64,
    /// Share of pairs on the right side of D = ½.
    pub accuracy: f64,
}

impl crate::epoch::Diagnostics for DiscriminatorDiagnostics {
    fn add_weighted(&mut self, weight: f64, other: &Self) {
        self.cross_entropy += weight * other.cross_entropy;
        self.penalty += weight * other.penalty;
        self.gradient_penalty += weight * other.gradient_penalty;
        self.d_expert += weight * other.d_expert;
        self.d_generated += weight * other.d_generated;
        self.accuracy += weight * other.accuracy;
    }
}

impl DiscriminatorDiagnostics {
    fn of(cross_entropy: &Tensor, penalty: &Tensor, d_expert: &Tensor, d_generated: &Tensor) -> Self {
        tch::no_grad(|| {
            let right = d_expert.gt(0.5).to_kind(Kind::Float).sum(Kind::Float)
                + d_generated.le(0.5).to_kind(Kind::Float).sum(Kind::Float);
            let pairs = (d_expert.numel() + d_generated.numel()) as f64;
            Self {
                cross_entropy: cross_entropy.double_value(&[]),
                penalty: penalty.double_value(&[]),
                gradient_penalty: 0.0,
                d_expert: d_expert.mean(Kind::Float).double_value(&[]),
                d_generated: d_generated.mean(Kind::Float).double_value(&[]),
                accuracy: right.double_value(&[]) / pairs,
            }
        })
    }
}

/// GAIL's reward (seed 001 eq. 2): r = −log(1 − D(s, a)) = softplus(logit).
/// `logits`: [B] → [B].
pub fn gail_reward(logits: &Tensor) -> Tensor {
    logits.softplus()
}

/// RAIL's reward augmentation (Bhattacharyya et al., 2019: PS-GAIL with
/// domain knowledge added to the reward): the imitation reward minus a
/// penalty on the step that ended in a collision or off the road,
///
/// r' = r − λ_c·1[collision] − λ_o·1[off-road]
///
/// `reward`, `collided`, `off_road`: [B] each, flags 0 or 1 → [B].
pub fn augmented_reward(
    reward: &[f32],
    collided: &[f32],
    off_road: &[f32],
    collision_penalty: f32,
    off_road_penalty: f32,
) -> Vec<f32> {
    reward
        .iter()
        .zip(collided.iter().zip(off_road))
        .map(|(&r, (&c, &o))| r - collision_penalty * c - off_road_penalty * o)
        .collect()
}

/// Cus-GAIL's class-aware reward for a generated pair of an agent of style k:
///
/// r = w(d)·softplus(log p_k(s, a) − log p_fake(s, a)),
/// w(d) = w_min + (1 − w_min)·exp(−d² / 2σ²)
///
/// softplus(log p_k − log p_fake) is GAIL's −log(1 − D_k) for the two-class
/// discriminator D_k = p_k / (p_k + p_fake) ("does this look like an expert
/// of *my* style rather than fake?"); it is positive, so the cluster-centre
/// weight w, which falls with the distance d of the pair's style features
/// from style k's k-means centre, gives higher reward to pairs near their
/// centre. `logits` [B, 4], `style` [B] i64 in 1..=3, `centre_distance` [B].
pub fn dc_reward(
    logits: &Tensor,
    style: &Tensor,
    centre_distance: &Tensor,
    centre_scale: f64,
    min_weight: f64,
) -> Tensor {
    let log_p = logits.log_softmax(-1, Kind::Float);
    let log_p_style = log_p.gather(1, &style.unsqueeze(1), false).squeeze_dim(1);
    let log_p_fake = log_p.select(1, 0);
    let weight =
        min_weight + (1.0 - min_weight) * (centre_distance.square() / (-2.0 * centre_scale * centre_scale)).exp();
    weight * (log_p_style - log_p_fake).softplus()
}

/// DC's reward for a pair whose style is unknown (style 0): GAIL's
/// −log(1 − D) with D = 1 − p_fake, the probability of any expert class,
/// i.e. r = −log p_fake(s, a). `logits` [B, 4].
pub fn dc_unknown_style_reward(logits: &Tensor) -> Tensor {
    -(logits.softmax(-1, Kind::Float).select(1, 0).clamp_min(1e-8)).log()
}

/// InfoGAIL's variational mutual-information term (Li et al. 2017, eq. 4):
/// L_I(π, Q) = E_{c, (s,a)~π}[log Q(c | s, a)] + H(c) ≤ I(c; (s, a)).
/// The posterior maximises it, so its loss is the cross-entropy
/// −E[log Q(c | s, a)] (H(c) is constant); the generator receives
/// λ_I·log Q(c | s, a) ([`infogail_reward`]). `logits` [B, C], `codes` [B].
pub fn infogail_posterior_loss(logits: &Tensor, codes: &Tensor) -> Tensor {
    logits.cross_entropy_for_logits(codes)
}

/// The generator's mutual-information bonus λ_I·log Q(c | s, a), [B].
pub fn infogail_reward(logits: &Tensor, codes: &Tensor, lambda_info: f64) -> Tensor {
    lambda_info * logits.log_softmax(-1, Kind::Float).gather(1, &codes.unsqueeze(1), false).squeeze_dim(1)
}

/// Behaviour cloning: the negative log-likelihood of the expert's actions,
/// L_BC = −E_E[log π(a_E | s_E)]. `expert_actions`: [B, A].
pub fn bc_negative_log_likelihood(distribution: &ActionDistribution, expert_actions: &Tensor) -> Tensor {
    -distribution.log_prob(expert_actions).mean(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(values: &[f32]) -> Tensor {
        Tensor::from_slice(values)
    }

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-5, "{a} != {b}");
    }

    #[test]
    fn surrogate_clips_the_ratio() {
        // ρ = e^0.5 ≈ 1.65 with Â = 1 is clipped to 1.2; ρ = 1 is not.
        let (loss, d) = ppo_clipped_surrogate(&t(&[0.5, 0.0]), &t(&[0.0, 0.0]), &t(&[1.0, 1.0]), &t(&[1.0, 1.0]), 0.2);
        close(loss.double_value(&[]), -(1.2 + 1.0) / 2.0);
        close(d.clip_fraction, 0.5);
        close(d.approx_kl, ((0.5f64.exp() - 1.0) - 0.5) / 2.0);
    }

    #[test]
    fn surrogate_leaves_out_the_samples_the_mechanism_drove() {
        // The second sample's action came from the state library: only the first counts.
        let log_prob = t(&[0.1, 3.0]).set_requires_grad(true);
        let (loss, _) = ppo_clipped_surrogate(&log_prob, &t(&[0.0, 0.0]), &t(&[1.0, 5.0]), &t(&[1.0, 0.0]), 0.2);
        close(loss.double_value(&[]), -(0.1f64.exp()));
        loss.backward();
        close(log_prob.grad().double_value(&[1]), 0.0);
        assert!(log_prob.grad().double_value(&[0]) < 0.0);
    }

    #[test]
    fn gae_by_hand() {
        // γ = 0.5, λ = 1: Â_1 = 1 + 0.5·4 − 2 = 1; Â_0 = 1 + 0.5·2 − 1 + 0.5·1 = 1.5.
        const HALF: Discount = Discount { gamma: 0.5, lambda: 1.0 };
        let (mut adv, mut ret) = ([0.0; 2], [0.0; 2]);
        generalised_advantage_estimation(&[1.0, 1.0], &[1.0, 2.0], &[false, false], 4.0, HALF, &mut adv, &mut ret);
        assert_eq!(adv, [1.5, 1.0]);
        assert_eq!(ret, [2.5, 3.0]);
        // A terminal last step ignores the bootstrap.
        generalised_advantage_estimation(&[1.0, 1.0], &[1.0, 2.0], &[false, true], 4.0, HALF, &mut adv, &mut ret);
        assert_eq!(adv, [0.5, -1.0]);
    }

    #[test]
    fn balance_penalty_is_gamma_times_mean_squared_gap() {
        // D_E = σ(0) = ½ and D_G = σ(−∞) ≈ 0: penalty = γ·¼.
        let (loss0, d0) = gail_discriminator_loss(&t(&[0.0, 0.0]), &t(&[-30.0, -30.0]), 0.0);
        let (loss, d) = gail_discriminator_loss(&t(&[0.0, 0.0]), &t(&[-30.0, -30.0]), 1.5);
        close(d0.penalty, 0.0);
        close(d.penalty, 1.5 * 0.25);
        close(loss.double_value(&[]) - loss0.double_value(&[]), 1.5 * 0.25);
        close(d.cross_entropy, 2f64.ln());
        close(d.d_expert, 0.5);
        close(d.accuracy, 0.5);
    }

    #[test]
    fn dc_loss_and_reward_follow_the_style_classes() {
        // An expert of style 2 classified as 2, a generated pair as fake: low loss.
        let expert = t(&[0.0, 0.0, 10.0, 0.0]).view([1, 4]);
        let generated = t(&[10.0, 0.0, 0.0, 0.0]).view([1, 4]);
        let (loss, d) = dc_discriminator_loss(&expert, &Tensor::from_slice(&[2i64]), &generated, 1.5);
        assert!(d.cross_entropy < 1e-3 && d.accuracy == 1.0, "{d:?}");
        close(loss.double_value(&[]), d.cross_entropy + d.penalty);
        // Reward: looking like style 2 pays a style-2 agent (≈ 10), not a
        // style-1 one (ln 2: as likely style 1 as fake); nearer the centre pays more.
        let r = |style: i64, distance: f32| {
            dc_reward(&expert, &Tensor::from_slice(&[style]), &t(&[distance]), 1.0, 0.5).double_value(&[0])
        };
        assert!(r(2, 0.0) > 9.0 && (r(1, 0.0) - 2f64.ln()).abs() < 1e-4);
        assert!(r(2, 0.0) > r(2, 1.0) && r(2, 1.0) > r(2, 3.0) && r(2, 100.0) > 0.5 * r(2, 0.0) - 1e-6);
    }

    #[test]
    fn gail_reward_is_minus_log_one_minus_d() {
        let logits = t(&[-2.0, 0.0, 3.0]);
        let r: Vec<f32> = Vec::try_from(&gail_reward(&logits)).unwrap();
        for (r, x) in r.iter().zip([-2.0f32, 0.0, 3.0]) {
            let d = 1.0 / (1.0 + (-x).exp());
            assert!((r + (1.0 - d).ln()).abs() < 1e-5);
        }
    }

    #[test]
    fn augmented_reward_penalises_only_the_terminal_events() {
        let r = augmented_reward(&[0.5, 0.5, 0.5, 0.5], &[0.0, 1.0, 0.0, 1.0], &[0.0, 0.0, 1.0, 1.0], 10.0, 4.0);
        assert_eq!(r, [0.5, -9.5, -3.5, -13.5]);
    }

    #[test]
    fn infogail_terms() {
        let logits = t(&[0.0, 0.0]).view([1, 2]);
        let codes = Tensor::from_slice(&[1i64]);
        close(infogail_posterior_loss(&logits, &codes).double_value(&[]), 2f64.ln());
        close(infogail_reward(&logits, &codes, 0.1).double_value(&[0]), -0.1 * 2f64.ln());
    }

    #[test]
    fn gradient_penalty_of_a_linear_critic_is_its_slope_away_from_one() {
        // f(x) = w·x has ∇f = w at every x̂: GP = λ(‖w‖ − 1)² = 2·(5 − 1)²,
        // and its gradient reaches w: 2λ(‖w‖ − 1)·w/‖w‖ = [9.6, 12.8].
        let w = t(&[3.0, 4.0]).set_requires_grad(true);
        let score = |x: &Tensor| x.matmul(&w);
        let (expert, generated) =
            (Tensor::randn([8, 2], tch::kind::FLOAT_CPU), Tensor::randn([8, 2], tch::kind::FLOAT_CPU));
        let mix = Tensor::rand([8], tch::kind::FLOAT_CPU);
        let penalty = gradient_penalty(score, &expert, &generated, &mix, 2.0);
        close(penalty.double_value(&[]), 32.0);
        penalty.backward();
        let slope: Vec<f32> = Vec::try_from(&w.grad()).unwrap();
        close(slope[0] as f64, 9.6);
        close(slope[1] as f64, 12.8);
    }

    #[test]
    fn dc_expert_logit_is_the_logit_of_one_minus_p_fake() {
        // Equal logits: p_fake = ¼, D = ¾, logit ln 3.
        close(dc_expert_logit(&Tensor::zeros([1, 4], tch::kind::FLOAT_CPU)).double_value(&[0]), 3f64.ln());
        let logits = t(&[1.0, -0.5, 2.0, 0.3]).view([1, 4]);
        let p_fake = logits.softmax(-1, Kind::Float).double_value(&[0, 0]);
        close(dc_expert_logit(&logits).double_value(&[0]), ((1.0 - p_fake) / p_fake).ln());
    }

    #[test]
    fn bc_nll_of_a_unit_gaussian() {
        let distribution = ActionDistribution {
            mean: Tensor::zeros([1, 2], tch::kind::FLOAT_CPU),
            log_std: Tensor::zeros([1, 2], tch::kind::FLOAT_CPU),
        };
        let nll = bc_negative_log_likelihood(&distribution, &t(&[1.0, 0.0]).view([1, 2])).double_value(&[]);
        close(nll, 0.5 + (2.0 * std::f64::consts::PI).ln());
    }
}
