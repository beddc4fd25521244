//! The networks, in tch: the Gaussian policy with its CIL branches and
//! optional temporal encoder, the value network, the discriminator (binary
//! for GAIL, four classes for Cus-GAIL's DC), InfoGAIL's posterior Q(c | s, a).
//! BC trains a [`GaussianPolicy`] of its own.
//!
//! Every network takes *normalised* observations (the learner's
//! [`Normalizer`](crate::normalizer::Normalizer) runs first) and is built
//! under an `nn::Path` whose variable names are the tensor names of the
//! weights manifest (`proto/cusgail/v1/weights.proto`), so exporting the
//! policy is a copy, and the actors' pure-Rust forward pass can be checked
//! against [`GaussianPolicy::forward`] tensor by tensor.

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor, nn, nn::Module, nn::RNN};

/// Width of an action: (acceleration m/s², yaw rate rad/s).
pub const ACTION_WIDTH: i64 = 2;
/// Driver styles of the data (conservative, normal, aggressive: labels 1..=3
/// of `DriverStyle`; 0 is unknown).
pub const STYLE_CLASSES: i64 = 3;
/// Classes of the DC discriminator: fake, then one per driver style.
pub const DC_CLASSES: i64 = 1 + STYLE_CLASSES;
/// Branches when CIL is on: one per command of `sim::road::Command`.
pub const CIL_COMMANDS: i64 = cusgail_sim::road::Command::COUNT as i64;
/// The smallest σ of the policy's Gaussian, so exploration never vanishes.
pub const MIN_STD: f64 = 0.0067;

/// Shapes of every network; `[network]` in an experiment config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    /// Widths of the policy trunk's tanh layers.
    pub hidden: Vec<i64>,
    /// Temporal generator: hidden size of a GRU over the history frames
    /// (0: an MLP over the stacked frames).
    pub gru_hidden: i64,
    /// Condition the policy and value on the driver style (one-hot); set
    /// by `[cus_gail] driver_classes` (experiments refuse it in `[network]`).
    pub style_conditioning: bool,
    /// InfoGAIL latent codes per agent episode (0: none).
    pub latent_codes: i64,
    /// CIL: one policy branch per command; set by `[cus_gail] cil`
    /// (experiments refuse it in `[network]`).
    pub cil: bool,
    /// Bounds of (acceleration, yaw rate) that the policy mean stays within.
    pub action_low: [f32; 2],
    pub action_high: [f32; 2],
    /// σ of the policy's Gaussian per action before training, in action
    /// units: exploration noise on the scale of each action (a yaw rate of
    /// 0.5 rad/s is not a small wobble, an acceleration of 0.5 m/s² is).
    pub initial_std: [f32; 2],
    /// The largest σ per action that training may reach, so PPO cannot
    /// drown the discriminator's signal in noise.
    pub max_std: [f32; 2],
    /// The smallest σ per action (at least [`MIN_STD`]): a floor that keeps
    /// the policy exploring where adversarial training would collapse it.
    pub min_std: [f32; 2],
    pub value_hidden: Vec<i64>,
    pub discriminator_hidden: Vec<i64>,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            gru_hidden: 0,
            style_conditioning: false,
            latent_codes: 0,
            cil: false,
            action_low: [-6.0, -0.5],
            action_high: [4.0, 0.5],
            initial_std: [0.5, 0.2],
            max_std: [2.0, 0.4],
            min_std: [MIN_STD as f32; 2],
            value_hidden: vec![256, 256],
            discriminator_hidden: vec![256, 256],
        }
    }
}

impl NetworkConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (key, widths) in [
            ("hidden", &self.hidden),
            ("value_hidden", &self.value_hidden),
            ("discriminator_hidden", &self.discriminator_hidden),
        ] {
            if widths.is_empty() || widths.iter().any(|&w| !(1..=8192).contains(&w)) {
                return Err(format!("network.{key} = {widths:?}: give 1 or more layer widths in 1..=8192"));
            }
        }
        if !(0..=4096).contains(&self.gru_hidden) {
            return Err(format!("network.gru_hidden = {}: must be in 0..=4096 (0 = no GRU)", self.gru_hidden));
        }
        if !(0..=64).contains(&self.latent_codes) {
            return Err(format!("network.latent_codes = {}: must be in 0..=64", self.latent_codes));
        }
        for j in 0..2 {
            let (low, high) = (self.action_low[j], self.action_high[j]);
            if !(low.is_finite() && high.is_finite() && low < high) {
                return Err(format!("network.action_low/high[{j}] = {low}/{high}: need finite low < high"));
            }
            let (initial, max) = (self.initial_std[j] as f64, self.max_std[j] as f64);
            let min = self.min_std[j] as f64;
            if !(MIN_STD as f32 as f64..=initial).contains(&min) {
                return Err(format!(
                    "network.min_std[{j}] = {min}: need {MIN_STD} <= min_std <= initial_std ({initial})"
                ));
            }
            if !(MIN_STD..=1e3).contains(&max) || !(MIN_STD..=max).contains(&initial) {
                return Err(format!(
                    "network.initial_std/max_std[{j}] = {initial}/{max}: need {MIN_STD} <= initial_std <= max_std <= 1000"
                ));
            }
        }
        Ok(())
    }

    pub fn branches(&self) -> i64 {
        if self.cil { CIL_COMMANDS } else { 1 }
    }

    pub fn style_classes(&self) -> i64 {
        if self.style_conditioning { STYLE_CLASSES } else { 0 }
    }
}

/// The range log σ is clamped to per action, [ln min_std, ln max_std]: what
/// the policy uses, and so what it exports.
#[derive(Debug)]
pub struct LogStdRange {
    low: Tensor,
    high: Tensor,
}

impl LogStdRange {
    pub fn new(config: &NetworkConfig, device: tch::Device) -> Self {
        let bound = |values: [f32; 2]| Tensor::from_slice(&values.map(f32::ln)).to_device(device);
        Self { low: bound(config.min_std), high: bound(config.max_std) }
    }

    /// `log_std` ([.., A]) clamped into the range.
    pub fn clamp(&self, log_std: &Tensor) -> Tensor {
        log_std.maximum(&self.low).minimum(&self.high)
    }
}

/// Observation shape: `frames` stacked frames of `frame_len` features each,
/// oldest first (`sim::observation::History`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObservationShape {
    pub frames: i64,
    pub frame_len: i64,
}

impl ObservationShape {
    pub fn len(&self) -> i64 {
        self.frames * self.frame_len
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What a policy or value network sees of one batch of B samples.
pub struct PolicyInput<'a> {
    /// Normalised observations, [B, L] f32.
    pub observation: &'a Tensor,
    /// Driver style labels 0..=3, [B] i64 (used only when style-conditioned).
    pub style: &'a Tensor,
    /// InfoGAIL latent codes, [B] i64 (used only when latent_codes > 0).
    pub latent: &'a Tensor,
    /// CIL command (road type), [B] i64 (used only with CIL).
    pub command: &'a Tensor,
}

/// `one_hot(style - 1)` with unknown style (0) as a zero row, and the
/// latent code one-hot: the conditioning block appended to a trunk input.
fn condition(features: Tensor, input: &PolicyInput, style_classes: i64, latent_codes: i64) -> Tensor {
    let mut parts = vec![features];
    if style_classes > 0 {
        let classes = Tensor::arange_start(1, style_classes + 1, (Kind::Int64, input.style.device()));
        parts.push(input.style.unsqueeze(1).eq_tensor(&classes.unsqueeze(0)).to_kind(Kind::Float));
    }
    if latent_codes > 0 {
        parts.push(input.latent.one_hot(latent_codes).to_kind(Kind::Float));
    }
    if parts.len() == 1 { parts.pop().unwrap() } else { Tensor::cat(&parts, 1) }
}

/// Linear layers with tanh between and after them (no output layer).
#[derive(Debug)]
struct Trunk {
    layers: Vec<nn::Linear>,
}

impl Trunk {
    fn new(path: &nn::Path, input: i64, widths: &[i64]) -> Self {
        let mut layers = Vec::with_capacity(widths.len());
        let mut width_in = input;
        for (i, &width) in widths.iter().enumerate() {
            layers.push(nn::linear(path / i, width_in, width, Default::default()));
            width_in = width;
        }
        Self { layers }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.layers.iter().fold(x.shallow_clone(), |h, layer| layer.forward(&h).tanh())
    }
}

/// A tanh MLP with a linear output layer.
#[derive(Debug)]
struct Mlp {
    trunk: Trunk,
    out: nn::Linear,
}

impl Mlp {
    fn new(path: &nn::Path, input: i64, widths: &[i64], outputs: i64) -> Self {
        let trunk = Trunk::new(&(path / "trunk"), input, widths);
        let out = nn::linear(path / "out", *widths.last().unwrap(), outputs, Default::default());
        Self { trunk, out }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.out.forward(&self.trunk.forward(x))
    }
}

/// The box the policy's mean stays in; also scales actions to [-1, 1] for
/// the discriminator and posterior.
#[derive(Debug)]
pub struct ActionBounds {
    mid: Tensor,
    half_range: Tensor,
}

impl ActionBounds {
    pub fn new(config: &NetworkConfig, device: tch::Device) -> Self {
        let low = Tensor::from_slice(&config.action_low).to_device(device);
        let high = Tensor::from_slice(&config.action_high).to_device(device);
        Self { mid: (&high + &low) / 2.0, half_range: (&high - &low) / 2.0 }
    }

    /// mid + half_range ⊙ tanh(raw): [B, A] inside the box.
    fn squash(&self, raw: &Tensor) -> Tensor {
        &self.mid + &self.half_range * raw.tanh()
    }

    /// Actions [B, A] to [-1, 1] (clamped: sampled actions can leave the box).
    pub fn scale(&self, actions: &Tensor) -> Tensor {
        ((actions - &self.mid) / &self.half_range).clamp(-1.0, 1.0)
    }
}

/// Diagonal Gaussian over actions, [B, A] each.
pub struct ActionDistribution {
    pub mean: Tensor,
    pub log_std: Tensor,
}

impl ActionDistribution {
    /// log π(a | s) = Σ_j −½((a_j − μ_j)/σ_j)² − log σ_j − ½ log 2π, [B].
    pub fn log_prob(&self, actions: &Tensor) -> Tensor {
        let z = (actions - &self.mean) * (-&self.log_std).exp();
        (z.square() * -0.5 - &self.log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim_intlist(
            -1,
            false,
            Kind::Float,
        )
    }

    /// H = Σ_j log σ_j + ½(1 + log 2π), [B].
    pub fn entropy(&self) -> Tensor {
        (&self.log_std + 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln())).sum_dim_intlist(-1, false, Kind::Float)
    }
}

/// The generator π(a | s, style, c, command): Gaussian over (acceleration,
/// yaw rate) with bounded mean, a state-independent log σ per branch, and
/// CIL branches selected per sample by the command, so only the selected
/// branch's head is active and receives gradient.
#[derive(Debug)]
pub struct GaussianPolicy {
    shape: ObservationShape,
    encoder: Option<nn::GRU>,
    trunk: Trunk,
    /// [K, A, H]: the K branch heads stacked.
    head_weight: Tensor,
    /// [K, A]
    head_bias: Tensor,
    /// [K, A]
    log_std: Tensor,
    branches: i64,
    style_classes: i64,
    latent_codes: i64,
    bounds: ActionBounds,
    log_std_range: LogStdRange,
}

impl GaussianPolicy {
    pub fn new(path: &nn::Path, shape: ObservationShape, config: &NetworkConfig) -> Self {
        let (encoder, encoded) = if config.gru_hidden > 0 {
            let gru = nn::gru(path / "encoder" / "gru", shape.frame_len, config.gru_hidden, Default::default());
            (Some(gru), config.gru_hidden)
        } else {
            (None, shape.len())
        };
        let conditioned = encoded + config.style_classes() + config.latent_codes;
        let trunk = Trunk::new(&(path / "trunk"), conditioned, &config.hidden);
        let last = *config.hidden.last().unwrap();
        let branches = config.branches();
        let heads = path / "heads";
        let mean = &heads / "mean";
        let bound = 1.0 / (last as f64).sqrt();
        let head_weight =
            mean.var("weight", &[branches, ACTION_WIDTH, last], nn::Init::Uniform { lo: -bound, up: bound });
        let head_bias = mean.var("bias", &[branches, ACTION_WIDTH], nn::Init::Const(0.0));
        let mut log_std = heads.var("log_std", &[branches, ACTION_WIDTH], nn::Init::Const(0.0));
        let initial_log_std = Tensor::from_slice(&config.initial_std.map(f32::ln)).to_device(path.device());
        tch::no_grad(|| log_std.copy_(&initial_log_std.expand([branches, ACTION_WIDTH], false)));
        Self {
            shape,
            encoder,
            trunk,
            head_weight,
            head_bias,
            log_std,
            branches,
            style_classes: config.style_classes(),
            latent_codes: config.latent_codes,
            bounds: ActionBounds::new(config, path.device()),
            log_std_range: LogStdRange::new(config, path.device()),
        }
    }

    pub fn forward(&self, input: &PolicyInput) -> ActionDistribution {
        let batch = input.observation.size()[0];
        let encoded = match &self.encoder {
            None => input.observation.shallow_clone(),
            Some(gru) => {
                let frames = input.observation.view([batch, self.shape.frames, self.shape.frame_len]);
                let (_, state) = gru.seq(&frames);
                state.value().squeeze_dim(0)
            }
        };
        let h = self.trunk.forward(&condition(encoded, input, self.style_classes, self.latent_codes));
        let branch = if self.branches == 1 {
            Tensor::zeros([batch], (Kind::Int64, h.device()))
        } else {
            input.command.shallow_clone()
        };
        // All K heads at once ([B, K, A]; a head is A × H, tiny), then the
        // selected one per sample: the others get no gradient.
        let last = *h.size().last().unwrap();
        let all = h.matmul(&self.head_weight.view([self.branches * ACTION_WIDTH, last]).tr());
        let all = all.view([batch, self.branches, ACTION_WIDTH]) + &self.head_bias;
        let pick = branch.view([batch, 1, 1]).expand([batch, 1, ACTION_WIDTH], false);
        let raw = all.gather(1, &pick, false).squeeze_dim(1);
        let log_std = self.log_std_range.clamp(&self.log_std.index_select(0, &branch));
        ActionDistribution { mean: self.bounds.squash(&raw), log_std }
    }
}

/// V(s, style, c): the PPO critic.
#[derive(Debug)]
pub struct ValueNet {
    mlp: Mlp,
    style_classes: i64,
    latent_codes: i64,
}

impl ValueNet {
    pub fn new(path: &nn::Path, shape: ObservationShape, config: &NetworkConfig) -> Self {
        let input = shape.len() + config.style_classes() + config.latent_codes;
        Self {
            mlp: Mlp::new(path, input, &config.value_hidden, 1),
            style_classes: config.style_classes(),
            latent_codes: config.latent_codes,
        }
    }

    /// [B]
    pub fn forward(&self, input: &PolicyInput) -> Tensor {
        let x = condition(input.observation.shallow_clone(), input, self.style_classes, self.latent_codes);
        self.mlp.forward(&x).squeeze_dim(-1)
    }
}

/// The generator and its critic: trained together by PPO under one
/// optimiser. Variables live under `policy.` and `value.`.
#[derive(Debug)]
pub struct ActorCritic {
    pub policy: GaussianPolicy,
    pub value: ValueNet,
}

impl ActorCritic {
    pub const POLICY_PREFIX: &'static str = "policy.";

    pub fn new(root: &nn::Path, shape: ObservationShape, config: &NetworkConfig) -> Self {
        Self {
            policy: GaussianPolicy::new(&(root / "policy"), shape, config),
            value: ValueNet::new(&(root / "value"), shape, config),
        }
    }
}

/// Logits over (s, a) pairs: one logit for GAIL (D = σ(logit) is the
/// probability that the pair is the expert's), or [`DC_CLASSES`] for
/// Cus-GAIL's DC (softmax over fake / conservative / normal / aggressive).
#[derive(Debug)]
pub struct Discriminator {
    mlp: Mlp,
    bounds: ActionBounds,
    pub classes: i64,
}

impl Discriminator {
    pub fn new(path: &nn::Path, shape: ObservationShape, config: &NetworkConfig, classes: i64) -> Self {
        Self {
            mlp: Mlp::new(path, shape.len() + ACTION_WIDTH, &config.discriminator_hidden, classes),
            bounds: ActionBounds::new(config, path.device()),
            classes,
        }
    }

    /// `observation` normalised [B, L], `action` [B, A]: logits [B, classes]
    /// (GAIL's single logit squeezed to [B]).
    pub fn forward(&self, observation: &Tensor, action: &Tensor) -> Tensor {
        self.logits(&self.input(observation, action))
    }

    /// What the network reads: the observation beside the action scaled to
    /// [-1, 1], [B, L + A] (the gradient penalty interpolates here).
    pub fn input(&self, observation: &Tensor, action: &Tensor) -> Tensor {
        Tensor::cat(&[observation, &self.bounds.scale(action)], 1)
    }

    /// Logits of an [`Self::input`].
    pub fn logits(&self, input: &Tensor) -> Tensor {
        let logits = self.mlp.forward(input);
        if self.classes == 1 { logits.squeeze_dim(-1) } else { logits }
    }
}

/// InfoGAIL's posterior Q(c | s, a): logits over the latent codes.
#[derive(Debug)]
pub struct Posterior {
    mlp: Mlp,
    bounds: ActionBounds,
}

impl Posterior {
    pub fn new(path: &nn::Path, shape: ObservationShape, config: &NetworkConfig) -> Self {
        Self {
            mlp: Mlp::new(path, shape.len() + ACTION_WIDTH, &config.discriminator_hidden, config.latent_codes),
            bounds: ActionBounds::new(config, path.device()),
        }
    }

    /// `observation` normalised [B, L], `action` [B, A]: logits [B, latent_codes].
    pub fn forward(&self, observation: &Tensor, action: &Tensor) -> Tensor {
        self.mlp.forward(&Tensor::cat(&[observation, &self.bounds.scale(action)], 1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn input(batch: i64, len: i64, command: &[i64]) -> (Tensor, Tensor, Tensor, Tensor) {
        (
            Tensor::randn([batch, len], (Kind::Float, Device::Cpu)),
            Tensor::from_slice(&vec![2i64; batch as usize]),
            Tensor::zeros([batch], (Kind::Int64, Device::Cpu)),
            Tensor::from_slice(command),
        )
    }

    #[test]
    fn log_std_starts_at_the_initial_std_and_stays_below_the_max() {
        let vs = nn::VarStore::new(Device::Cpu);
        let shape = ObservationShape { frames: 1, frame_len: 3 };
        let config =
            NetworkConfig { hidden: vec![4], initial_std: [0.5, 0.05], max_std: [1.0, 0.1], ..Default::default() };
        let mut policy = GaussianPolicy::new(&vs.root(), shape, &config);
        let (obs, style, latent, command) = input(2, shape.len(), &[0, 0]);
        let log_std = |policy: &GaussianPolicy| {
            let dist =
                policy.forward(&PolicyInput { observation: &obs, style: &style, latent: &latent, command: &command });
            Vec::<f32>::try_from(&dist.log_std.get(0)).unwrap()
        };
        let start = log_std(&policy);
        assert!((start[0] - 0.5f32.ln()).abs() < 1e-6 && (start[1] - 0.05f32.ln()).abs() < 1e-6, "{start:?}");
        tch::no_grad(|| {
            let _ = policy.log_std.fill_(3.0);
        });
        let clamped = log_std(&policy);
        assert!((clamped[0] - 1.0f32.ln()).abs() < 1e-6 && (clamped[1] - 0.1f32.ln()).abs() < 1e-6, "{clamped:?}");
        // The export applies the same clamp to the raw variable.
        let range = LogStdRange::new(&config, Device::Cpu);
        let exported = Vec::<f32>::try_from(&range.clamp(&policy.log_std).get(0)).unwrap();
        assert_eq!(exported, clamped);
        // And the floor from below.
        let floored = NetworkConfig { min_std: [0.2, 0.02], ..config.clone() };
        let mut policy = GaussianPolicy::new(&(vs.root() / "floored"), shape, &floored);
        tch::no_grad(|| {
            let _ = policy.log_std.fill_(-20.0);
        });
        let low = log_std(&policy);
        assert!((low[0] - 0.2f32.ln()).abs() < 1e-6 && (low[1] - 0.02f32.ln()).abs() < 1e-6, "{low:?}");
        assert!(
            NetworkConfig { min_std: [0.6, 0.02], ..config }.validate().unwrap_err().contains("network.min_std[0]")
        );
    }

    #[test]
    fn only_the_selected_cil_branch_receives_gradient() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let shape = ObservationShape { frames: 2, frame_len: 5 };
        let config = NetworkConfig { cil: true, hidden: vec![16], gru_hidden: 8, ..Default::default() };
        let policy = GaussianPolicy::new(&vs.root(), shape, &config);
        let (obs, style, latent, command) = input(4, shape.len(), &[1, 3, 3, 1]);
        let dist =
            policy.forward(&PolicyInput { observation: &obs, style: &style, latent: &latent, command: &command });
        assert_eq!(dist.mean.size(), [4, 2]);
        dist.log_prob(&Tensor::zeros([4, 2], (Kind::Float, Device::Cpu))).sum(Kind::Float).backward();
        // Every branch-specific parameter (the mean head's weight and bias,
        // the log σ): only the rows of branches 1 and 3 get a gradient.
        for (name, parameter) in [
            ("heads.mean.weight", &policy.head_weight),
            ("heads.mean.bias", &policy.head_bias),
            ("heads.log_std", &policy.log_std),
        ] {
            let grad = parameter.grad().abs().flatten(1, -1).sum_dim_intlist(1, false, Kind::Float);
            let per_branch: Vec<f32> = Vec::try_from(&grad).unwrap();
            assert_eq!(per_branch.len() as i64, CIL_COMMANDS);
            for (k, g) in per_branch.iter().enumerate() {
                assert_eq!(*g > 0.0, k == 1 || k == 3, "{name}, branch {k}: |grad| = {g}");
            }
        }
    }

    #[test]
    fn mean_stays_within_the_action_bounds() {
        let vs = nn::VarStore::new(Device::Cpu);
        let shape = ObservationShape { frames: 1, frame_len: 3 };
        let config = NetworkConfig { hidden: vec![8], ..Default::default() };
        let policy = GaussianPolicy::new(&vs.root(), shape, &config);
        let (obs, style, latent, command) = input(64, 3, &[0; 64]);
        let obs = obs * 1e4;
        let dist =
            policy.forward(&PolicyInput { observation: &obs, style: &style, latent: &latent, command: &command });
        let mean: Vec<f32> = Vec::try_from(&dist.mean.flatten(0, -1)).unwrap();
        for pair in mean.chunks(2) {
            assert!((-6.0..=4.0).contains(&pair[0]) && (-0.5..=0.5).contains(&pair[1]), "{pair:?}");
        }
    }

    #[test]
    fn unknown_style_conditions_as_zeros() {
        let style = Tensor::from_slice(&[0i64, 1, 3]);
        let latent = Tensor::from_slice(&[0i64, 1, 0]);
        let empty = Tensor::zeros([3, 0], (Kind::Float, Device::Cpu));
        let input = PolicyInput { observation: &empty, style: &style, latent: &latent, command: &latent };
        let block: Vec<f32> = Vec::try_from(&condition(empty.shallow_clone(), &input, 3, 2).flatten(0, -1)).unwrap();
        // Rows: [style one-hot (3) | latent one-hot (2)].
        assert_eq!(block, [0., 0., 0., 1., 0., 1., 0., 0., 0., 1., 0., 0., 1., 1., 0.]);
    }
}
