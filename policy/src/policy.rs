//! Batched policy inference in pure Rust: the forward pass that
//! `PolicyArchitecture` (weights.proto) specifies, rebuilt from the learner's
//! `PolicyWeights`, plus Gaussian action sampling and log-probabilities.
//!
//! [`Policy::from_weights`] checks everything before anything runs (fields,
//! every tensor's presence, shape, length and values, no stray tensors), so
//! a bad broadcast is refused with the tensor named instead of producing
//! garbage actions. [`Policy::forward`] runs a whole batch: every matrix
//! product is a single-threaded `gemm` call over the batch (the GRU's over
//! blocks of samples: one call for the input projections of all frames, then
//! one per frame), and the buffers live in a reusable [`Scratch`].
//!
//! What this module must not do: link libtorch or spawn threads (an actor
//! runs one inference thread per core; parallelism is across actors), or
//! deviate from the learner's forward pass: results must match PyTorch's to
//! float rounding, so activations are accurate to 1e-6 relative, never
//! cheaper approximations.

use cusgail_proto::cusgail::v1::{NamedTensor, ObservationSchema, PolicyArchitecture, PolicyWeights};
use std::collections::HashMap;

/// Normalised observations are clamped to ±this, as in the learner.
const CLAMP: f32 = 10.0;
/// Samples per GRU block (see `Policy::encode`): about 1 MB of input gates
/// for 10 frames of G = 64 or 5 of G = 128, which ran fastest.
const GRU_BLOCK: usize = 128;
/// ½ ln(2π), the Gaussian's normalising constant per action dimension.
const HALF_LN_2PI: f32 = 0.918_938_5;

/// Why weights or an input batch were refused. Weight errors name the
/// architecture field or tensor; input errors name the input and sample.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PolicyError {
    #[error("policy weights have no architecture")]
    MissingArchitecture,
    #[error("policy weights have no observation schema")]
    MissingSchema,
    #[error("architecture field {field}: {problem}")]
    Architecture { field: &'static str, problem: String },
    #[error("tensor {name:?} is missing (expected shape {expected:?})")]
    MissingTensor { name: String, expected: Vec<u64> },
    #[error("tensor {name:?} appears more than once")]
    DuplicateTensor { name: String },
    #[error("tensor {name:?} (shape {shape:?}) is not part of this architecture")]
    UnexpectedTensor { name: String, shape: Vec<u32> },
    #[error("tensor {name:?} has shape {got:?}, expected {expected:?}")]
    Shape { name: String, expected: Vec<u64>, got: Vec<u32> },
    #[error("tensor {name:?} has {got} data bytes, expected {expected} (4 per element of its shape)")]
    DataLength { name: String, expected: u128, got: usize },
    #[error("tensor {name:?} element {index} is {value}, not finite")]
    NotFinite { name: String, index: usize, value: f32 },
    #[error("tensor \"normalizer.std\" element {index} is {value}; standard deviations must be positive")]
    NonPositiveStd { index: usize, value: f32 },
    #[error("input {field} has length {got}, expected {expected}")]
    InputLength { field: &'static str, expected: usize, got: usize },
    #[error("sample {sample}: observation element {index} is {value}, not finite")]
    Observation { sample: usize, index: usize, value: f32 },
    #[error("sample {sample}: style {style} is out of range (0 = unknown, 1..={classes})")]
    Style { sample: usize, style: u32, classes: u32 },
    #[error("sample {sample}: latent code {latent} is out of range (this policy has {codes} codes)")]
    Latent { sample: usize, latent: u32, codes: u32 },
    #[error("sample {sample}: command {command} is out of range (this policy has {branches} branches)")]
    Command { sample: usize, command: u32, branches: u32 },
    #[error("policy output has action_dim {action_dim} and {len} means: not a whole number of samples")]
    OutputShape { action_dim: usize, len: usize },
    #[error("branch_samples has {got} counts for {branches} branches (give one per branch, or none)")]
    BranchSamples { got: usize, branches: u32 },
}

/// One batch of B samples to run the policy on; B is `styles.len()`, and
/// the other inputs must agree with it.
#[derive(Clone, Copy, Debug)]
pub struct PolicyInput<'a> {
    /// B × L row-major, L = frames × frame_len, oldest frame first.
    pub observations: &'a [f32],
    /// B styles: 0 unknown, 1..=style_classes.
    pub styles: &'a [u32],
    /// B latent codes in 0..latent_codes; ignored (and may be empty) when
    /// the policy has no latent codes.
    pub latents: &'a [u32],
    /// B CIL commands in 0..branches; ignored when the policy has one branch.
    pub commands: &'a [u32],
}

/// The action distribution for a batch: a diagonal Gaussian per sample.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PolicyOutput {
    /// Action width A.
    pub action_dim: usize,
    /// B × A.
    pub mean: Vec<f32>,
    /// B × A.
    pub log_std: Vec<f32>,
}

/// Buffers reused across [`Policy::forward`] calls: after the largest batch
/// has been seen once, forward allocates nothing of its own (gemm still
/// allocates its small packing buffers internally).
#[derive(Debug, Default)]
pub struct Scratch {
    /// Normalised observations, B × L.
    normalized: Vec<f32>,
    /// GRU input projections of every frame of one block of samples,
    /// (block · frames) × 3G.
    gates_input: Vec<f32>,
    /// GRU hidden projections of one block for the current frame, block × 3G.
    gates_hidden: Vec<f32>,
    /// GRU hidden state, B × G.
    state: Vec<f32>,
    /// One output per trunk layer, B × H_i.
    layers: Vec<Vec<f32>>,
    /// Raw outputs of all K heads, B × K·A.
    heads: Vec<f32>,
}

impl Scratch {
    pub fn new() -> Self {
        Self::default()
    }
}

/// A fully connected layer, stored for `y = x · Wᵀ + b` as one gemm.
#[derive(Debug)]
struct Dense {
    inputs: usize,
    outputs: usize,
    /// Wᵀ for the dense inputs, inputs × outputs row-major: the layout in
    /// which gemm ran fastest for batches of 7 and more.
    weight_t: Vec<f32>,
    bias: Vec<f32>,
    /// Columns of W for the one-hot inputs (styles, then latent codes), one
    /// row of `outputs` each: a one-hot input selects one column, so adding
    /// it beats multiplying by a mostly-zero block.
    condition: Vec<f32>,
}

impl Dense {
    /// Splits `weight` ([outputs, dense + one_hot] row-major) into the
    /// transposed dense block and the one-hot columns.
    fn new(weight: &[f32], bias: Vec<f32>, dense: usize, one_hot: usize) -> Self {
        let outputs = bias.len();
        let width = dense + one_hot;
        let mut weight_t = vec![0.0; dense * outputs];
        let mut condition = vec![0.0; one_hot * outputs];
        for (o, row) in weight.chunks_exact(width).enumerate() {
            for (i, &w) in row.iter().enumerate() {
                if i < dense {
                    weight_t[i * outputs + o] = w;
                } else {
                    condition[(i - dense) * outputs + o] = w;
                }
            }
        }
        Self { inputs: dense, outputs, weight_t, bias, condition }
    }

    /// `output = input · Wᵀ + b` (+ the one-hot columns when this layer has
    /// them), for `output.len() / outputs` rows.
    fn forward(&self, input: &[f32], output: &mut [f32], condition: Condition) {
        for row in output.chunks_exact_mut(self.outputs) {
            row.copy_from_slice(&self.bias);
        }
        if !self.condition.is_empty() {
            let columns = |c: usize| &self.condition[c * self.outputs..(c + 1) * self.outputs];
            for (b, row) in output.chunks_exact_mut(self.outputs).enumerate() {
                // Styles are ignored by a policy that is not style-conditioned.
                let style = condition.styles[b] as usize;
                if condition.style_classes > 0 && style > 0 {
                    add(row, columns(style - 1));
                }
                if condition.latent_codes > 0 {
                    add(row, columns(condition.style_classes + condition.latents[b] as usize));
                }
            }
        }
        matmul_add(input, &self.weight_t, output, self.inputs, self.outputs);
    }

    fn flops(&self) -> u64 {
        2 * (self.inputs * self.outputs) as u64
    }
}

/// The one-hot inputs of the first layer.
#[derive(Clone, Copy)]
struct Condition<'a> {
    styles: &'a [u32],
    latents: &'a [u32],
    style_classes: usize,
    latent_codes: usize,
}

/// A one-layer GRU, PyTorch's gate order (r, z, n).
#[derive(Debug)]
struct Gru {
    hidden: usize,
    /// W_ihᵀ, frame_len × 3G.
    weight_ih_t: Vec<f32>,
    /// W_hhᵀ, G × 3G.
    weight_hh_t: Vec<f32>,
    bias_ih: Vec<f32>,
    bias_hh: Vec<f32>,
}

/// A validated policy network, ready for batched inference.
#[derive(Debug)]
pub struct Policy {
    version: u64,
    architecture: PolicyArchitecture,
    schema: ObservationSchema,
    frames: usize,
    frame_len: usize,
    style_classes: usize,
    latent_codes: usize,
    branches: usize,
    actions: usize,
    norm_mean: Vec<f32>,
    norm_std: Vec<f32>,
    gru: Option<Gru>,
    trunk: Vec<Dense>,
    /// All K heads as one layer of K·A outputs (branch-major).
    heads: Dense,
    /// K × A.
    head_log_std: Vec<f32>,
    action_mid: Vec<f32>,
    action_half_range: Vec<f32>,
    /// CIL: training samples per branch (empty: not counted).
    branch_samples: Vec<u64>,
}

impl Policy {
    /// Rebuilds the network from the learner's weights, refusing anything
    /// inconsistent with the architecture they declare.
    pub fn from_weights(weights: &PolicyWeights) -> Result<Self, PolicyError> {
        let arch = weights.architecture.as_ref().ok_or(PolicyError::MissingArchitecture)?;
        let schema = weights.schema.as_ref().ok_or(PolicyError::MissingSchema)?;
        check_architecture(arch, schema)?;

        let frames = arch.frames as usize;
        let frame_len = arch.frame_len as usize;
        let g = arch.gru_hidden as u64;
        let s = arch.style_classes as usize;
        let c = arch.latent_codes as usize;
        let k = arch.branches as usize;
        let a = arch.action_low.len();
        let l = arch.frames as u64 * arch.frame_len as u64;

        let mut tensors = Tensors::new(&weights.tensors)?;
        let norm_mean = tensors.take("normalizer.mean", &[l])?;
        let norm_std = tensors.take("normalizer.std", &[l])?;
        if let Some((index, &value)) = norm_std.iter().enumerate().find(|&(_, &v)| v <= 0.0) {
            return Err(PolicyError::NonPositiveStd { index, value });
        }

        let gru = if g > 0 {
            let weight_ih = tensors.take("encoder.gru.weight_ih_l0", &[3 * g, frame_len as u64])?;
            let weight_hh = tensors.take("encoder.gru.weight_hh_l0", &[3 * g, g])?;
            let bias_ih = tensors.take("encoder.gru.bias_ih_l0", &[3 * g])?;
            let bias_hh = tensors.take("encoder.gru.bias_hh_l0", &[3 * g])?;
            let g = g as usize;
            Some(Gru {
                hidden: g,
                weight_ih_t: transpose(&weight_ih, 3 * g, frame_len),
                weight_hh_t: transpose(&weight_hh, 3 * g, g),
                bias_ih,
                bias_hh,
            })
        } else {
            None
        };

        // The first layer (trunk.0, or the heads without a trunk) takes the
        // one-hot blocks; later layers only the previous layer's output.
        let mut dense = (if g > 0 { g } else { l }) as usize;
        let mut one_hot = s + c;
        let mut trunk = Vec::with_capacity(arch.hidden.len());
        for (i, &width) in arch.hidden.iter().enumerate() {
            let weight = tensors.take(&format!("trunk.{i}.weight"), &[width as u64, (dense + one_hot) as u64])?;
            let bias = tensors.take(&format!("trunk.{i}.bias"), &[width as u64])?;
            trunk.push(Dense::new(&weight, bias, dense, one_hot));
            dense = width as usize;
            one_hot = 0;
        }
        let (k64, a64, h64) = (k as u64, a as u64, (dense + one_hot) as u64);
        let head_weight = tensors.take("heads.mean.weight", &[k64, a64, h64])?;
        let head_bias = tensors.take("heads.mean.bias", &[k64, a64])?;
        let head_log_std = tensors.take("heads.log_std", &[k64, a64])?;
        tensors.finish()?;

        if !weights.branch_samples.is_empty() && weights.branch_samples.len() != k {
            return Err(PolicyError::BranchSamples { got: weights.branch_samples.len(), branches: arch.branches });
        }
        let heads = Dense::new(&head_weight, head_bias, dense, one_hot);
        let (low, high) = (&arch.action_low, &arch.action_high);
        Ok(Self {
            version: weights.version,
            architecture: arch.clone(),
            schema: schema.clone(),
            frames,
            frame_len,
            style_classes: s,
            latent_codes: c,
            branches: k,
            actions: a,
            norm_mean,
            norm_std,
            gru,
            trunk,
            heads,
            head_log_std,
            action_mid: low.iter().zip(high).map(|(lo, hi)| (hi + lo) / 2.0).collect(),
            action_half_range: low.iter().zip(high).map(|(lo, hi)| (hi - lo) / 2.0).collect(),
            branch_samples: weights.branch_samples.clone(),
        })
    }

    /// The weights' version (versions only increase).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The first of `commands` whose branch was never trained (no samples,
    /// or weights that do not say); None for a policy of one branch.
    pub fn untrained_branch(&self, commands: &[u32]) -> Option<u32> {
        if self.branches == 1 {
            return None;
        }
        commands.iter().copied().find(|&c| self.branch_samples.get(c as usize).is_none_or(|&n| n == 0))
    }

    pub fn architecture(&self) -> &PolicyArchitecture {
        &self.architecture
    }

    /// The observation layout the policy was trained on; callers compare its
    /// hash with their own before feeding observations.
    pub fn schema(&self) -> &ObservationSchema {
        &self.schema
    }

    /// L: observation floats per sample (frames × frame_len).
    pub fn observation_len(&self) -> usize {
        self.frames * self.frame_len
    }

    /// A: action floats per sample.
    pub fn action_dim(&self) -> usize {
        self.actions
    }

    /// Floating-point operations of the matrix products one sample costs in
    /// [`Policy::forward`] (2 per multiply-add), for throughput reports. It
    /// counts what is computed: the GRU's first frame skips W_hh (h0 = 0),
    /// one-hot inputs are column additions, not products, and all K heads
    /// are evaluated.
    pub fn flops_per_sample(&self) -> u64 {
        let gru = self.gru.as_ref().map_or(0, |gru| {
            let gates = 3 * gru.hidden as u64;
            2 * gates * (self.frames * self.frame_len + (self.frames - 1) * gru.hidden) as u64
        });
        gru + self.trunk.iter().map(Dense::flops).sum::<u64>() + self.heads.flops()
    }

    /// Runs the policy on a batch, writing each sample's action mean and
    /// log standard deviation to `out` (resized to B × A).
    pub fn forward(
        &self,
        input: PolicyInput<'_>,
        scratch: &mut Scratch,
        out: &mut PolicyOutput,
    ) -> Result<(), PolicyError> {
        let batch = input.styles.len();
        self.check_input(&input, batch)?;
        let Scratch { normalized, gates_input, gates_hidden, state, layers, heads } = scratch;

        let l = self.observation_len();
        let x = buffer(normalized, batch * l);
        let mut finite = true;
        for (x, obs) in x.chunks_exact_mut(l).zip(input.observations.chunks_exact(l)) {
            for (((x, &o), &m), &s) in x.iter_mut().zip(obs).zip(&self.norm_mean).zip(&self.norm_std) {
                finite &= o.is_finite();
                *x = ((o - m) / s).clamp(-CLAMP, CLAMP);
            }
        }
        if !finite {
            // Only reached on bad input, so the slow search costs nothing.
            let i = input.observations.iter().position(|o| !o.is_finite()).unwrap_or_default();
            return Err(PolicyError::Observation { sample: i / l, index: i % l, value: input.observations[i] });
        }

        let x: &[f32] = x;
        let mut features = match &self.gru {
            Some(gru) => self.encode(gru, x, batch, gates_input, gates_hidden, state),
            None => x,
        };

        let condition = Condition {
            styles: input.styles,
            latents: input.latents,
            style_classes: self.style_classes,
            latent_codes: self.latent_codes,
        };
        layers.resize_with(self.trunk.len(), Vec::new);
        for (layer, output) in self.trunk.iter().zip(layers.iter_mut()) {
            let output = buffer(output, batch * layer.outputs);
            layer.forward(features, output, condition);
            tanh_in_place(output);
            features = output;
        }
        let raw = buffer(heads, batch * self.heads.outputs);
        self.heads.forward(features, raw, condition);

        let a = self.actions;
        out.action_dim = a;
        out.mean.resize(batch * a, 0.0);
        out.log_std.resize(batch * a, 0.0);
        for (b, (mean, log_std)) in out.mean.chunks_exact_mut(a).zip(out.log_std.chunks_exact_mut(a)).enumerate() {
            let k = if self.branches > 1 { input.commands[b] as usize } else { 0 };
            let heads = &raw[b * self.heads.outputs..];
            mean.copy_from_slice(&heads[k * a..(k + 1) * a]);
            log_std.copy_from_slice(&self.head_log_std[k * a..(k + 1) * a]);
        }
        tanh_in_place(&mut out.mean);
        for mean in out.mean.chunks_exact_mut(a) {
            for ((m, &mid), &half) in mean.iter_mut().zip(&self.action_mid).zip(&self.action_half_range) {
                *m = mid + half * *m;
            }
        }
        Ok(())
    }

    fn check_input(&self, input: &PolicyInput<'_>, batch: usize) -> Result<(), PolicyError> {
        let length = |field, expected, got| {
            if expected == got { Ok(()) } else { Err(PolicyError::InputLength { field, expected, got }) }
        };
        length("observations", batch * self.observation_len(), input.observations.len())?;
        length("commands", batch, input.commands.len())?;
        if self.latent_codes > 0 || !input.latents.is_empty() {
            length("latents", batch, input.latents.len())?;
        }
        // Styles are ignored by a policy that is not style-conditioned.
        let classes = self.architecture.style_classes;
        if let Some((sample, &style)) = input.styles.iter().enumerate().find(|&(_, &s)| classes > 0 && s > classes) {
            return Err(PolicyError::Style { sample, style, classes });
        }
        let codes = self.architecture.latent_codes;
        if codes > 0
            && let Some((sample, &latent)) = input.latents.iter().enumerate().find(|&(_, &c)| c >= codes)
        {
            return Err(PolicyError::Latent { sample, latent, codes });
        }
        let branches = self.architecture.branches;
        if branches > 1
            && let Some((sample, &command)) = input.commands.iter().enumerate().find(|&(_, &c)| c >= branches)
        {
            return Err(PolicyError::Command { sample, command, branches });
        }
        Ok(())
    }

    /// The GRU's last hidden state for each sample, B × G, in `state`.
    fn encode<'s>(
        &self,
        gru: &Gru,
        x: &[f32],
        batch: usize,
        gates_input: &mut Vec<f32>,
        gates_hidden: &mut Vec<f32>,
        state: &'s mut Vec<f32>,
    ) -> &'s [f32] {
        let (g, g3, l) = (gru.hidden, 3 * gru.hidden, self.observation_len());
        let h = buffer(state, batch * g);
        // Blocks of samples keep the gate buffers in cache: over the whole
        // batch, the input projections of all frames would not fit.
        let block = GRU_BLOCK.min(batch.max(1));
        for (x, h) in x.chunks(block * l).zip(h.chunks_mut(block * g)) {
            let n = h.len() / g;
            // Frames of a sample are consecutive rows of frame_len, so all
            // input projections are one (n · frames) × frame_len product.
            let gi = buffer(gates_input, n * self.frames * g3);
            for row in gi.chunks_exact_mut(g3) {
                row.copy_from_slice(&gru.bias_ih);
            }
            matmul_add(x, &gru.weight_ih_t, gi, self.frame_len, g3);

            let gh = buffer(gates_hidden, n * g3);
            h.fill(0.0);
            for t in 0..self.frames {
                for row in gh.chunks_exact_mut(g3) {
                    row.copy_from_slice(&gru.bias_hh);
                }
                // h0 = 0, so the first frame's hidden projection is the bias.
                if t > 0 {
                    matmul_add(h, &gru.weight_hh_t, gh, g, g3);
                }
                for (b, (h, gh)) in h.chunks_exact_mut(g).zip(gh.chunks_exact(g3)).enumerate() {
                    let gi = &gi[(b * self.frames + t) * g3..][..g3];
                    gru_cell(h, gi, gh);
                }
            }
        }
        h
    }
}

/// One GRU step for one sample, in place: `gi` and `gh` are the 3G input and
/// hidden projections (biases included) in gate order r, z, n.
fn gru_cell(h: &mut [f32], gi: &[f32], gh: &[f32]) {
    let g = h.len();
    let (ir, iz, inn) = (&gi[..g], &gi[g..2 * g], &gi[2 * g..3 * g]);
    let (hr, hz, hn) = (&gh[..g], &gh[g..2 * g], &gh[2 * g..3 * g]);
    let inputs = ir.iter().zip(iz).zip(inn);
    let hidden = hr.iter().zip(hz).zip(hn);
    for (h, (((&ir, &iz), &inn), ((&hr, &hz), &hn))) in h.iter_mut().zip(inputs.zip(hidden)) {
        let r = sigmoid(ir + hr);
        let z = sigmoid(iz + hz);
        let n = tanh(inn + r * hn);
        *h = (1.0 - z) * n + z * *h;
    }
}

/// Draws actions `mean + exp(log_std) · noise` (noise: B × A standard
/// normal) and their log-probabilities under the output's Gaussians.
pub fn sample_actions(
    out: &PolicyOutput,
    noise: &[f32],
    actions: &mut [f32],
    log_probs: &mut [f32],
) -> Result<(), PolicyError> {
    check_lengths(out, &[("noise", noise.len()), ("actions", actions.len())], log_probs.len())?;
    for (a, ((&m, &s), &e)) in actions.iter_mut().zip(out.mean.iter().zip(&out.log_std).zip(noise)) {
        *a = m + s.exp() * e;
    }
    let a = out.action_dim;
    for ((lp, noise), log_std) in log_probs.iter_mut().zip(noise.chunks_exact(a)).zip(out.log_std.chunks_exact(a)) {
        *lp = noise.iter().zip(log_std).map(|(&e, &s)| gaussian_log_density(e, s)).sum();
    }
    Ok(())
}

/// The deterministic policy: actions are the means, with their
/// log-probabilities (the Gaussians' peaks).
pub fn deterministic(out: &PolicyOutput, actions: &mut [f32], log_probs: &mut [f32]) -> Result<(), PolicyError> {
    check_lengths(out, &[("actions", actions.len())], log_probs.len())?;
    actions.copy_from_slice(&out.mean);
    for (lp, log_std) in log_probs.iter_mut().zip(out.log_std.chunks_exact(out.action_dim)) {
        *lp = log_std.iter().map(|&s| gaussian_log_density(0.0, s)).sum();
    }
    Ok(())
}

/// Log-probabilities of given actions (B × A) under the output's Gaussians.
pub fn log_prob(out: &PolicyOutput, actions: &[f32], log_probs: &mut [f32]) -> Result<(), PolicyError> {
    check_lengths(out, &[("actions", actions.len())], log_probs.len())?;
    let a = out.action_dim;
    let per_sample = actions.chunks_exact(a).zip(out.mean.chunks_exact(a)).zip(out.log_std.chunks_exact(a));
    for (lp, ((actions, mean), log_std)) in log_probs.iter_mut().zip(per_sample) {
        *lp = (actions.iter().zip(mean).zip(log_std))
            .map(|((&x, &m), &s)| gaussian_log_density((x - m) * (-s).exp(), s))
            .sum();
    }
    Ok(())
}

/// log N(x; m, e^s) for standardised ε = (x − m)/e^s: −½ε² − s − ½ln(2π).
fn gaussian_log_density(e: f32, log_std: f32) -> f32 {
    -0.5 * e * e - log_std - HALF_LN_2PI
}

fn check_lengths(out: &PolicyOutput, fields: &[(&'static str, usize)], log_probs: usize) -> Result<(), PolicyError> {
    let expected = out.mean.len();
    if out.action_dim == 0 || !expected.is_multiple_of(out.action_dim) {
        return Err(PolicyError::OutputShape { action_dim: out.action_dim, len: expected });
    }
    let mismatch = |field, got| PolicyError::InputLength { field, expected, got };
    if out.log_std.len() != expected {
        return Err(mismatch("log_std", out.log_std.len()));
    }
    if let Some(&(field, got)) = fields.iter().find(|&&(_, got)| got != expected) {
        return Err(mismatch(field, got));
    }
    let samples = expected / out.action_dim;
    if log_probs != samples {
        return Err(PolicyError::InputLength { field: "log_probs", expected: samples, got: log_probs });
    }
    Ok(())
}

fn check_architecture(arch: &PolicyArchitecture, schema: &ObservationSchema) -> Result<(), PolicyError> {
    let bad = |field, problem: String| Err(PolicyError::Architecture { field, problem });
    if arch.frames == 0 {
        return bad("frames", "must be at least 1".into());
    }
    if arch.frame_len == 0 {
        return bad("frame_len", "must be at least 1".into());
    }
    if let Some(i) = arch.hidden.iter().position(|&h| h == 0) {
        return bad("hidden", format!("layer {i} has width 0"));
    }
    if arch.branches == 0 {
        return bad("branches", "must be at least 1".into());
    }
    let (low, high) = (&arch.action_low, &arch.action_high);
    if low.is_empty() || low.len() != high.len() {
        return bad("action_low", format!("{} bounds for {} upper bounds (need as many, ≥ 1)", low.len(), high.len()));
    }
    for (j, (&lo, &hi)) in low.iter().zip(high).enumerate() {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return bad("action_high", format!("action {j}: bounds [{lo}, {hi}] are not finite with low < high"));
        }
    }
    if schema.history_frames != arch.frames {
        return bad("frames", format!("{} but the schema stacks {} frames", arch.frames, schema.history_frames));
    }
    if schema.features.len() != arch.frame_len as usize {
        return bad("frame_len", format!("{} but the schema has {} features", arch.frame_len, schema.features.len()));
    }
    Ok(())
}

/// The weights' tensors by name; each expected tensor is taken out once, so
/// whatever is left at the end is unexpected.
struct Tensors<'w>(HashMap<&'w str, &'w NamedTensor>);

impl<'w> Tensors<'w> {
    fn new(tensors: &'w [NamedTensor]) -> Result<Self, PolicyError> {
        let mut map = HashMap::with_capacity(tensors.len());
        for t in tensors {
            if map.insert(t.name.as_str(), t).is_some() {
                return Err(PolicyError::DuplicateTensor { name: t.name.clone() });
            }
        }
        Ok(Self(map))
    }

    fn take(&mut self, name: &str, expected: &[u64]) -> Result<Vec<f32>, PolicyError> {
        let t = self
            .0
            .remove(name)
            .ok_or_else(|| PolicyError::MissingTensor { name: name.to_owned(), expected: expected.to_vec() })?;
        if !t.shape.iter().map(|&d| d as u64).eq(expected.iter().copied()) {
            return Err(PolicyError::Shape {
                name: name.to_owned(),
                expected: expected.to_vec(),
                got: t.shape.clone(),
            });
        }
        let bytes = 4 * t.shape.iter().map(|&d| d as u128).product::<u128>();
        if t.data.len() as u128 != bytes {
            return Err(PolicyError::DataLength { name: name.to_owned(), expected: bytes, got: t.data.len() });
        }
        let values: Vec<f32> = t.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(PolicyError::NotFinite { name: name.to_owned(), index, value });
        }
        Ok(values)
    }

    fn finish(self) -> Result<(), PolicyError> {
        match self.0.into_values().min_by(|a, b| a.name.cmp(&b.name)) {
            Some(t) => Err(PolicyError::UnexpectedTensor { name: t.name.clone(), shape: t.shape.clone() }),
            None => Ok(()),
        }
    }
}

/// `m` (rows × cols, row-major) transposed.
fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; m.len()];
    for (r, row) in m.chunks_exact(cols).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            t[c * rows + r] = v;
        }
    }
    t
}

/// The first `len` floats of `v`, growing it only when it is too short, so
/// steady-state batches reuse its memory without refilling it.
fn buffer(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

/// `y[rows × outputs] += x[rows × inputs] · w_t[inputs × outputs]`, all
/// dense row-major, on the calling thread (`cusgail-learner bench` measures
/// the machine's peak with it).
pub fn matmul_add(x: &[f32], w_t: &[f32], y: &mut [f32], inputs: usize, outputs: usize) {
    let rows = y.len() / outputs;
    assert!(x.len() == rows * inputs && w_t.len() == inputs * outputs && y.len() == rows * outputs);
    // SAFETY: the assertion makes every element gemm addresses (rows × inputs,
    // inputs × outputs and rows × outputs dense matrices with these strides)
    // lie inside its slice, and `y` is borrowed mutably, so it aliases neither
    // input.
    unsafe {
        gemm::gemm(
            rows,
            outputs,
            inputs,
            y.as_mut_ptr(),
            1,
            outputs as isize,
            true,
            x.as_ptr(),
            1,
            inputs as isize,
            w_t.as_ptr(),
            1,
            outputs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

fn add(y: &mut [f32], x: &[f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += x;
    }
}

fn tanh_in_place(v: &mut [f32]) {
    for x in v.iter_mut() {
        *x = tanh(*x);
    }
}

// The activations below are branch-free so that loops over them vectorise:
// `f32::tanh` is a libm call per element and cost more than the matrix
// products. Both stay within 1.5e-7 relative of the exact values (see the
// tests), well inside the 1e-6 this module allows.

/// eˣ for finite x (clamped to [−87, 88], where the result is a normal
/// float), Cephes' `expf`: x = n ln2 + r, eʳ by a polynomial, 2ⁿ by bits.
#[inline(always)]
fn exp(x: f32) -> f32 {
    // Adding 1.5 · 2²³ rounds to an integer held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    // ln 2 in two parts, so that n · ln2 is exact enough.
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p =
        ((((1.987_569_1e-4 * r + 1.398_2e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 0.166_666_65) * r + 0.5;
    // n + 127 is the biased exponent of 2ⁿ (wrapping only matters for NaN).
    let n_bits = t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127);
    let scale = f32::from_bits(n_bits << 23);
    (p * r * r + r + 1.0) * scale
}

/// tanh: Cephes' odd polynomial below |x| = 0.625, 1 − 2/(e²ˣ + 1) above
/// (no cancellation there, as tanh ≥ 0.55).
#[inline(always)]
fn tanh(x: f32) -> f32 {
    let a = x.abs();
    let z = x * x;
    let small =
        ((((-5.704_988_7e-3 * z + 2.063_909e-2) * z - 5.373_971_6e-2) * z + 0.133_314_42) * z - 0.333_332_8) * z * a
            + a;
    let large = 1.0 - 2.0 / (exp(2.0 * a) + 1.0);
    (if a < 0.625 { small } else { large }).copysign(x)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cusgail_proto::cusgail::v1::ObservationFeature;

    /// SplitMix64: deterministic test data without a dependency.
    struct Rng(u64);

    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        }

        /// Uniform in [lo, hi).
        fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
            lo + (hi - lo) * (self.next() >> 40) as f32 / (1u64 << 24) as f32
        }

        fn below(&mut self, n: u32) -> u32 {
            (self.next() % n as u64) as u32
        }
    }

    fn tensor(name: &str, shape: &[u32], values: &[f32]) -> NamedTensor {
        assert_eq!(values.len(), shape.iter().product::<u32>() as usize, "{name}");
        NamedTensor {
            name: name.into(),
            shape: shape.to_vec(),
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    fn schema(arch: &PolicyArchitecture) -> ObservationSchema {
        let features = (0..arch.frame_len)
            .map(|i| ObservationFeature { name: format!("f{i}"), unit: "1".into(), group: "test".into() })
            .collect();
        ObservationSchema { features, history_frames: arch.frames, hash: 0 }
    }

    /// Every tensor `arch` needs, with the proto's names and shapes, filled
    /// with uniform values: weights on PyTorch's default scale ±1/√fan_in,
    /// as the learner's would be (unit-scale weights make f32 rounding alone
    /// exceed the tests' 1e-5), standard deviations positive.
    fn random_weights(arch: &PolicyArchitecture, rng: &mut Rng) -> PolicyWeights {
        let mut random = |name: &str, shape: &[u32]| {
            let n = shape.iter().product::<u32>() as usize;
            let (lo, hi) = match name {
                "normalizer.std" => (0.5, 2.0),
                _ if name.contains("weight") => {
                    let bound = 1.0 / (shape[shape.len() - 1] as f32).sqrt();
                    (-bound, bound)
                }
                _ => (-1.0, 1.0),
            };
            tensor(name, shape, &(0..n).map(|_| rng.uniform(lo, hi)).collect::<Vec<_>>())
        };
        let l = arch.frames * arch.frame_len;
        let g = arch.gru_hidden;
        let mut tensors = vec![random("normalizer.mean", &[l]), random("normalizer.std", &[l])];
        if g > 0 {
            tensors.push(random("encoder.gru.weight_ih_l0", &[3 * g, arch.frame_len]));
            tensors.push(random("encoder.gru.weight_hh_l0", &[3 * g, g]));
            tensors.push(random("encoder.gru.bias_ih_l0", &[3 * g]));
            tensors.push(random("encoder.gru.bias_hh_l0", &[3 * g]));
        }
        let mut width = if g > 0 { g } else { l } + arch.style_classes + arch.latent_codes;
        for (i, &h) in arch.hidden.iter().enumerate() {
            tensors.push(random(&format!("trunk.{i}.weight"), &[h, width]));
            tensors.push(random(&format!("trunk.{i}.bias"), &[h]));
            width = h;
        }
        let (k, a) = (arch.branches, arch.action_low.len() as u32);
        tensors.push(random("heads.mean.weight", &[k, a, width]));
        tensors.push(random("heads.mean.bias", &[k, a]));
        tensors.push(random("heads.log_std", &[k, a]));
        PolicyWeights {
            version: 7,
            architecture: Some(arch.clone()),
            schema: Some(schema(arch)),
            tensors,
            ..PolicyWeights::default()
        }
    }

    /// The forward pass as weights.proto writes it, one sample at a time in
    /// f64 with std's activations, reading the tensors by name: independent
    /// of the packed layout and gemm.
    fn reference_forward(weights: &PolicyWeights, input: &PolicyInput<'_>) -> (Vec<f64>, Vec<f64>) {
        let arch = weights.architecture.as_ref().unwrap();
        let t = |name: &str| -> Vec<f64> {
            let t = weights.tensors.iter().find(|t| t.name == name).unwrap();
            t.data.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap()) as f64).collect()
        };
        let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
        // y = W x + b for W [rows, x.len()].
        let linear = |w: &[f64], b: &[f64], x: &[f64]| -> Vec<f64> {
            b.iter()
                .enumerate()
                .map(|(r, &b)| b + (0..x.len()).map(|i| w[r * x.len() + i] * x[i]).sum::<f64>())
                .collect()
        };
        let (frames, frame_len, g) = (arch.frames as usize, arch.frame_len as usize, arch.gru_hidden as usize);
        let l = frames * frame_len;
        let a = arch.action_low.len();
        let (mut means, mut log_stds) = (vec![], vec![]);
        for b in 0..input.styles.len() {
            let (nm, ns) = (t("normalizer.mean"), t("normalizer.std"));
            let x: Vec<f64> =
                (0..l).map(|i| ((input.observations[b * l + i] as f64 - nm[i]) / ns[i]).clamp(-10.0, 10.0)).collect();
            let mut z = if g == 0 {
                x
            } else {
                let (wih, whh) = (t("encoder.gru.weight_ih_l0"), t("encoder.gru.weight_hh_l0"));
                let (bih, bhh) = (t("encoder.gru.bias_ih_l0"), t("encoder.gru.bias_hh_l0"));
                let mut h = vec![0.0; g];
                for frame in x.chunks(frame_len) {
                    let gi = linear(&wih, &bih, frame);
                    let gh = linear(&whh, &bhh, &h);
                    h = (0..g)
                        .map(|j| {
                            let r = sigmoid(gi[j] + gh[j]);
                            let u = sigmoid(gi[g + j] + gh[g + j]);
                            let n = (gi[2 * g + j] + r * gh[2 * g + j]).tanh();
                            (1.0 - u) * n + u * h[j]
                        })
                        .collect();
                }
                h
            };
            z.extend((1..=arch.style_classes).map(|s| (s == input.styles[b]) as u8 as f64));
            z.extend((0..arch.latent_codes).map(|c| (c == input.latents[b]) as u8 as f64));
            for i in 0..arch.hidden.len() {
                z = linear(&t(&format!("trunk.{i}.weight")), &t(&format!("trunk.{i}.bias")), &z);
                z.iter_mut().for_each(|v| *v = v.tanh());
            }
            let k = if arch.branches == 1 { 0 } else { input.commands[b] as usize };
            let (w, bias) = (t("heads.mean.weight"), t("heads.mean.bias"));
            let raw = linear(&w[k * a * z.len()..(k + 1) * a * z.len()], &bias[k * a..(k + 1) * a], &z);
            for (j, raw) in raw.iter().enumerate() {
                let (lo, hi) = (arch.action_low[j] as f64, arch.action_high[j] as f64);
                means.push((hi + lo) / 2.0 + (hi - lo) / 2.0 * raw.tanh());
                log_stds.push(t("heads.log_std")[k * a + j]);
            }
        }
        (means, log_stds)
    }

    fn make_arch(
        frames: u32,
        frame_len: u32,
        gru: u32,
        hidden: &[u32],
        styles: u32,
        latents: u32,
        branches: u32,
    ) -> PolicyArchitecture {
        PolicyArchitecture {
            frames,
            frame_len,
            gru_hidden: gru,
            hidden: hidden.to_vec(),
            style_classes: styles,
            latent_codes: latents,
            branches,
            action_low: vec![-3.0, -0.5],
            action_high: vec![2.0, 0.5],
        }
    }

    /// Owned inputs for a random batch of `b` samples.
    #[derive(Clone)]
    struct Batch {
        observations: Vec<f32>,
        styles: Vec<u32>,
        latents: Vec<u32>,
        commands: Vec<u32>,
    }

    impl Batch {
        fn random(arch: &PolicyArchitecture, b: usize, rng: &mut Rng) -> Self {
            let l = (arch.frames * arch.frame_len) as usize;
            Self {
                // Wide enough that some features hit the ±10 clamp.
                observations: (0..b * l).map(|_| rng.uniform(-25.0, 25.0)).collect(),
                // A policy without style classes still gets the data's
                // styles (0..=3), and must ignore them.
                styles: (0..b)
                    .map(|_| rng.below(if arch.style_classes == 0 { 4 } else { arch.style_classes + 1 }))
                    .collect(),
                latents: if arch.latent_codes == 0 {
                    vec![]
                } else {
                    (0..b).map(|_| rng.below(arch.latent_codes)).collect()
                },
                commands: (0..b).map(|_| rng.below(arch.branches)).collect(),
            }
        }

        fn input(&self) -> PolicyInput<'_> {
            PolicyInput {
                observations: &self.observations,
                styles: &self.styles,
                latents: &self.latents,
                commands: &self.commands,
            }
        }
    }

    fn assert_close(got: &[f32], want: &[f64], tolerance: f64, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            assert!((g as f64 - w).abs() <= tolerance * w.abs().max(1.0), "{what}[{i}]: {g} vs {w}");
        }
    }

    fn run(policy: &Policy, input: PolicyInput<'_>) -> PolicyOutput {
        let mut out = PolicyOutput::default();
        policy.forward(input, &mut Scratch::new(), &mut out).unwrap();
        out
    }

    #[test]
    fn hand_computed_two_branch_network() {
        // L = 2, one style class, hidden [2], K = 2 branches, A = 2, no GRU.
        let arch = PolicyArchitecture {
            frames: 1,
            frame_len: 2,
            gru_hidden: 0,
            hidden: vec![2],
            style_classes: 1,
            latent_codes: 0,
            branches: 2,
            action_low: vec![-1.0, 0.0],
            action_high: vec![3.0, 1.0],
        };
        let weights = PolicyWeights {
            version: 3,
            schema: Some(schema(&arch)),
            architecture: Some(arch),
            tensors: vec![
                tensor("normalizer.mean", &[2], &[1.0, 1.0]),
                tensor("normalizer.std", &[2], &[2.0, 1.0]),
                // Columns: x0, x1, style 1.
                tensor("trunk.0.weight", &[2, 3], &[1.0, 0.5, 0.25, 0.0, -1.0, -1.0]),
                tensor("trunk.0.bias", &[2], &[0.0, 0.5]),
                tensor("heads.mean.weight", &[2, 2, 2], &[1.0, 0.0, 0.0, 1.0, 0.0, 2.0, -1.0, 0.0]),
                tensor("heads.mean.bias", &[2, 2], &[0.0, 0.0, 0.5, -0.5]),
                tensor("heads.log_std", &[2, 2], &[-1.0, -2.0, 0.1, 0.2]),
            ],
            ..PolicyWeights::default()
        };
        let policy = Policy::from_weights(&weights).unwrap();
        assert_eq!(policy.version(), 3);
        assert_eq!(policy.architecture().branches, 2);
        let input = PolicyInput {
            // Sample 0: x = (1, −2), style unknown, branch 0.
            // Sample 1: x = (clamped 10, 0), style 1, branch 1.
            observations: &[3.0, -1.0, 100.0, 1.0],
            styles: &[0, 1],
            latents: &[],
            commands: &[0, 1],
        };
        let out = run(&policy, input);

        let th = |x: f64| x.tanh();
        // Sample 0: trunk pre-activations (1 − 1, 2 + 0.5) = (0, 2.5).
        let h0 = [0.0, th(2.5)];
        // Branch 0 is the identity: raw = h.
        let mean0 = [1.0 + 2.0 * th(h0[0]), 0.5 + 0.5 * th(h0[1])];
        // Sample 1: pre-activations (10 + 0.25, −1 + 0.5) = (10.25, −0.5).
        let h1 = [th(10.25), th(-0.5)];
        // Branch 1: raw = (2 h1[1] + 0.5, −h1[0] − 0.5).
        let mean1 = [1.0 + 2.0 * th(2.0 * h1[1] + 0.5), 0.5 + 0.5 * th(-h1[0] - 0.5)];
        assert_close(&out.mean, &[mean0[0], mean0[1], mean1[0], mean1[1]], 1e-6, "mean");
        assert_eq!(out.log_std, [-1.0, -2.0, 0.1, 0.2]);
        assert_eq!(out.action_dim, 2);
        // Trunk 2·2 dense inputs (style is a column add), 2 heads × 2 × 2.
        assert_eq!(policy.flops_per_sample(), 2 * (4 + 8));
    }

    #[test]
    fn gru_matches_scalar_reference() {
        let mut rng = Rng(11);
        for (frames, frame_len, g) in [(1, 3, 4), (4, 5, 6), (3, 2, 17), (6, 9, 33)] {
            let arch = make_arch(frames, frame_len, g, &[8], 0, 0, 1);
            let weights = random_weights(&arch, &mut rng);
            let policy = Policy::from_weights(&weights).unwrap();
            // Within one block of samples, and over several with a partial last one.
            for b in [9, 2 * GRU_BLOCK + 3] {
                let batch = Batch::random(&arch, b, &mut rng);
                let out = run(&policy, batch.input());
                let (mean, log_std) = reference_forward(&weights, &batch.input());
                assert_close(&out.mean, &mean, 1e-5, &format!("B={b}, GRU {frames}×{frame_len}→{g} mean"));
                assert_close(&out.log_std, &log_std, 0.0, "log_std");
            }
            let gates = 3 * g as u64;
            let gru = 2 * gates * (frames * frame_len + (frames - 1) * g) as u64;
            assert_eq!(policy.flops_per_sample(), gru + 2 * (g as u64 * 8 + 8 * 2));
        }
    }

    #[test]
    fn gemm_path_matches_reference_forward() {
        let mut rng = Rng(5);
        let mut scratch = Scratch::new();
        let mut out = PolicyOutput::default();
        for &b in &[0, 1, 7, 64] {
            for &branches in &[1, 5] {
                for &(styles, latents) in &[(0, 0), (4, 3)] {
                    for &gru in &[0, 1] {
                        let hidden: Vec<u32> = (0..1 + rng.below(3)).map(|_| 1 + rng.below(40)).collect();
                        let (frames, frame_len) = (1 + rng.below(4), 1 + rng.below(12));
                        let g = gru * (1 + rng.below(24));
                        let arch = make_arch(frames, frame_len, g, &hidden, styles, latents, branches);
                        let weights = random_weights(&arch, &mut rng);
                        let policy = Policy::from_weights(&weights).unwrap();
                        let batch = Batch::random(&arch, b, &mut rng);
                        // One scratch across all shapes: buffers must resize correctly.
                        policy.forward(batch.input(), &mut scratch, &mut out).unwrap();
                        let (mean, log_std) = reference_forward(&weights, &batch.input());
                        let what = format!("B={b} {arch:?}");
                        assert_close(&out.mean, &mean, 1e-5, &what);
                        assert_close(&out.log_std, &log_std, 0.0, &what);
                    }
                }
            }
        }
    }

    #[test]
    fn policy_without_trunk_conditions_its_heads() {
        let mut rng = Rng(8);
        let arch = make_arch(2, 3, 0, &[], 2, 2, 3);
        let weights = random_weights(&arch, &mut rng);
        let policy = Policy::from_weights(&weights).unwrap();
        let batch = Batch::random(&arch, 20, &mut rng);
        let (mean, _) = reference_forward(&weights, &batch.input());
        assert_close(&run(&policy, batch.input()).mean, &mean, 1e-5, "mean");
    }

    #[test]
    fn scratch_is_reused_without_growing() {
        let mut rng = Rng(9);
        let arch = make_arch(3, 4, 5, &[16, 8], 2, 2, 3);
        let policy = Policy::from_weights(&random_weights(&arch, &mut rng)).unwrap();
        let (large, small) = (Batch::random(&arch, 64, &mut rng), Batch::random(&arch, 7, &mut rng));
        let (mut scratch, mut out) = (Scratch::new(), PolicyOutput::default());
        policy.forward(large.input(), &mut scratch, &mut out).unwrap();
        let first = out.clone();
        let pointers = |s: &Scratch| {
            let mut p = vec![s.normalized.as_ptr(), s.gates_input.as_ptr(), s.gates_hidden.as_ptr(), s.state.as_ptr()];
            p.extend(s.layers.iter().map(|l| l.as_ptr()));
            p.push(s.heads.as_ptr());
            p
        };
        let before = (pointers(&scratch), out.mean.as_ptr(), out.log_std.as_ptr());
        policy.forward(small.input(), &mut scratch, &mut out).unwrap();
        assert_eq!(out, run(&policy, small.input()));
        policy.forward(large.input(), &mut scratch, &mut out).unwrap();
        assert_eq!(out, first);
        assert_eq!((pointers(&scratch), out.mean.as_ptr(), out.log_std.as_ptr()), before);
    }

    #[test]
    fn weight_errors_name_the_tensor() {
        let mut rng = Rng(1);
        let arch = make_arch(2, 3, 4, &[5], 1, 0, 2);
        let good = random_weights(&arch, &mut rng);
        let refuse = |edit: &dyn Fn(&mut PolicyWeights)| {
            let mut w = good.clone();
            edit(&mut w);
            Policy::from_weights(&w).unwrap_err()
        };
        let position = |w: &PolicyWeights, name: &str| w.tensors.iter().position(|t| t.name == name).unwrap();

        let e = refuse(&|w| w.tensors.retain(|t| t.name != "encoder.gru.weight_hh_l0"));
        assert_eq!(e, PolicyError::MissingTensor { name: "encoder.gru.weight_hh_l0".into(), expected: vec![12, 4] });
        assert!(e.to_string().contains("encoder.gru.weight_hh_l0"), "{e}");

        let e = refuse(&|w| {
            let i = position(w, "trunk.0.weight");
            w.tensors[i] = tensor("trunk.0.weight", &[5, 4], &[0.5; 20]);
        });
        assert_eq!(e, PolicyError::Shape { name: "trunk.0.weight".into(), expected: vec![5, 5], got: vec![5, 4] });
        assert!(e.to_string().contains("[5, 4], expected [5, 5]"), "{e}");

        let e = refuse(&|w| {
            let i = position(w, "heads.mean.bias");
            w.tensors[i].data[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
        });
        assert!(matches!(&e, PolicyError::NotFinite { name, index: 1, .. } if name == "heads.mean.bias"), "{e}");

        let e = refuse(&|w| {
            let i = position(w, "heads.log_std");
            w.tensors[i].data.pop();
        });
        assert_eq!(e, PolicyError::DataLength { name: "heads.log_std".into(), expected: 16, got: 15 });

        let e = refuse(&|w| w.tensors.push(tensor("trunk.1.weight", &[1], &[0.0])));
        assert_eq!(e, PolicyError::UnexpectedTensor { name: "trunk.1.weight".into(), shape: vec![1] });

        let e = refuse(&|w| w.tensors.push(w.tensors[0].clone()));
        assert_eq!(e, PolicyError::DuplicateTensor { name: "normalizer.mean".into() });

        let e = refuse(&|w| {
            let i = position(w, "normalizer.std");
            w.tensors[i].data[8..12].copy_from_slice(&0f32.to_le_bytes());
        });
        assert_eq!(e, PolicyError::NonPositiveStd { index: 2, value: 0.0 });

        let e = refuse(&|w| w.architecture.as_mut().unwrap().action_high[1] = -1.0);
        assert!(matches!(e, PolicyError::Architecture { field: "action_high", .. }), "{e}");
        let e = refuse(&|w| w.architecture.as_mut().unwrap().hidden = vec![5, 0]);
        assert!(matches!(e, PolicyError::Architecture { field: "hidden", .. }), "{e}");
        let e = refuse(&|w| w.schema.as_mut().unwrap().history_frames = 1);
        assert!(matches!(e, PolicyError::Architecture { field: "frames", .. }), "{e}");
        assert_eq!(refuse(&|w| w.architecture = None), PolicyError::MissingArchitecture);
        assert_eq!(refuse(&|w| w.schema = None), PolicyError::MissingSchema);
    }

    #[test]
    fn input_errors_name_the_sample() {
        let mut rng = Rng(2);
        let arch = make_arch(1, 3, 0, &[4], 2, 3, 4);
        let policy = Policy::from_weights(&random_weights(&arch, &mut rng)).unwrap();
        let good = Batch::random(&arch, 5, &mut rng);
        let refuse = |edit: &dyn Fn(&mut Batch)| {
            let mut b = good.clone();
            edit(&mut b);
            policy.forward(b.input(), &mut Scratch::new(), &mut PolicyOutput::default()).unwrap_err()
        };
        assert_eq!(
            refuse(&|b| b.observations.push(0.0)),
            PolicyError::InputLength { field: "observations", expected: 15, got: 16 }
        );
        assert_eq!(refuse(&|b| b.latents.clear()), PolicyError::InputLength { field: "latents", expected: 5, got: 0 });
        assert_eq!(refuse(&|b| b.styles[3] = 3), PolicyError::Style { sample: 3, style: 3, classes: 2 });
        assert_eq!(refuse(&|b| b.latents[2] = 3), PolicyError::Latent { sample: 2, latent: 3, codes: 3 });
        assert_eq!(refuse(&|b| b.commands[4] = 4), PolicyError::Command { sample: 4, command: 4, branches: 4 });
        assert_eq!(
            refuse(&|b| b.observations[7] = f32::INFINITY),
            PolicyError::Observation { sample: 2, index: 1, value: f32::INFINITY }
        );

        // One branch and no latent codes: commands and latents are not read.
        let arch = make_arch(1, 3, 0, &[4], 0, 0, 1);
        let policy = Policy::from_weights(&random_weights(&arch, &mut rng)).unwrap();
        let input = PolicyInput { observations: &[0.0; 6], styles: &[0, 0], latents: &[9, 9], commands: &[7, 7] };
        policy.forward(input, &mut Scratch::new(), &mut PolicyOutput::default()).unwrap();
    }

    #[test]
    fn sampling_and_log_probabilities() {
        let out = PolicyOutput { action_dim: 2, mean: vec![1.0, -2.0, 0.0, 0.5], log_std: vec![0.0, 1.0, -1.0, 0.5] };
        let noise = [0.5, -1.0, 2.0, 0.0];
        let (mut actions, mut lp) = ([0.0; 4], [0.0; 2]);
        sample_actions(&out, &noise, &mut actions, &mut lp).unwrap();
        let e1 = std::f64::consts::E;
        assert_close(&actions, &[1.5, -2.0 - e1, 2.0 / e1, 0.5], 1e-6, "actions");
        let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let want = [
            -0.5 * 0.25 - 0.0 - half_ln_2pi + -0.5 - 1.0 - half_ln_2pi,
            -0.5 * 4.0 + 1.0 - half_ln_2pi + -0.5 - half_ln_2pi,
        ];
        assert_close(&lp, &want, 1e-6, "sampled log_prob");

        let mut again = [0.0; 2];
        log_prob(&out, &actions, &mut again).unwrap();
        assert_close(&again, &want, 1e-6, "log_prob of the sampled actions");

        deterministic(&out, &mut actions, &mut lp).unwrap();
        assert_eq!(actions.as_slice(), out.mean.as_slice());
        assert_close(&lp, &[-1.0 - 2.0 * half_ln_2pi, 0.5 - 2.0 * half_ln_2pi], 1e-6, "deterministic log_prob");

        assert_eq!(
            sample_actions(&out, &noise[..3], &mut actions, &mut lp),
            Err(PolicyError::InputLength { field: "noise", expected: 4, got: 3 })
        );
        assert_eq!(
            log_prob(&out, &actions, &mut [0.0; 3]),
            Err(PolicyError::InputLength { field: "log_probs", expected: 2, got: 3 })
        );
    }

    #[test]
    fn activations_are_accurate() {
        // Every 61st float (and its negation) up to 40 in magnitude, past which
        // both functions are constant in f32, plus the regions' boundaries.
        let mut worst = (0f64, 0f64);
        let check = |x: f32, worst: &mut (f64, f64)| {
            let t = (x as f64).tanh();
            if t != 0.0 {
                worst.0 = worst.0.max(((tanh(x) as f64 - t) / t).abs());
            }
            let s = 1.0 / (1.0 + (-(x as f64)).exp());
            worst.1 = worst.1.max(((sigmoid(x) as f64 - s) / s).abs());
        };
        let mut bits = 0u32;
        while f32::from_bits(bits) <= 40.0 {
            check(f32::from_bits(bits), &mut worst);
            check(-f32::from_bits(bits), &mut worst);
            bits += 61;
        }
        for x in [0.625f32, 0.625f32.next_down(), 0.625f32.next_up(), 9.0, 44.0, 87.0] {
            check(x, &mut worst);
            check(-x, &mut worst);
        }
        assert!(worst.0 < 2e-7 && worst.1 < 2e-7, "worst relative errors (tanh, sigmoid): {worst:?}");
        assert_eq!((tanh(f32::INFINITY), tanh(f32::NEG_INFINITY), tanh(-0.0)), (1.0, -1.0, -0.0));
        assert!(tanh(-0.0).is_sign_negative() && tanh(f32::NAN).is_nan() && sigmoid(f32::NAN).is_nan());
        assert_eq!(sigmoid(f32::INFINITY), 1.0);
        assert!((0.0..1e-37).contains(&sigmoid(-200.0)));
    }
}
