//! Adam (Kingma & Ba 2015) with global gradient-norm clipping, written out
//! so that its state is named, saved in checkpoints and restored exactly, and
//! so that one step serves any number of data-parallel replicas (it updates
//! the master copy's variables from gradients already averaged into them).
//!
//! m ← β1·m + (1 − β1)·g,  v ← β2·v + (1 − β2)·g²
//! θ ← θ − lr / (1 − β1ᵗ) · m / (√v / √(1 − β2ᵗ) + ε)   (PyTorch's arrangement)

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use tch::Tensor;

/// `[*.adam]` in an experiment config; keys left out take [`Default`]'s values.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    pub learning_rate: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub epsilon: f64,
    /// Gradients are scaled down to this global L2 norm (0: no clipping).
    pub max_grad_norm: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self::with_learning_rate(3e-4)
    }
}

impl AdamConfig {
    pub fn with_learning_rate(learning_rate: f64) -> Self {
        Self { learning_rate, beta1: 0.9, beta2: 0.999, epsilon: 1e-8, max_grad_norm: 0.5 }
    }

    pub fn validate(&self, key: &str) -> Result<(), String> {
        let ok = self.learning_rate > 0.0
            && self.learning_rate.is_finite()
            && (0.0..1.0).contains(&self.beta1)
            && (0.0..1.0).contains(&self.beta2)
            && self.epsilon > 0.0
            && self.max_grad_norm >= 0.0;
        if ok {
            Ok(())
        } else {
            Err(format!("{key}: {self:?}: need learning_rate > 0, betas in [0, 1), epsilon > 0, max_grad_norm >= 0"))
        }
    }
}

/// Adam's moments for each named variable, and its step count.
pub struct Adam {
    pub config: AdamConfig,
    step: u64,
    moments: BTreeMap<String, (Tensor, Tensor)>,
}

impl Adam {
    pub fn new(config: AdamConfig, variables: &BTreeMap<String, Tensor>) -> Self {
        let moments = variables.iter().map(|(name, v)| (name.clone(), (v.zeros_like(), v.zeros_like()))).collect();
        Self { config, step: 0, moments }
    }

    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Clips the gradients of `variables` to the global norm and updates
    /// them in place; returns the norm before clipping. Every step but the
    /// square and the root is in place: a step is a few passes over each
    /// variable, and at PPO's minibatches of 512 it is a large share of the
    /// update (BENCHMARKS.md).
    pub fn step(&mut self, variables: &BTreeMap<String, Tensor>) -> f64 {
        let c = self.config;
        tch::no_grad(|| {
            let grads: Vec<(&String, Tensor)> =
                variables.iter().map(|(name, v)| (name, v.grad())).filter(|(_, g)| g.defined()).collect();
            let norms: Vec<Tensor> = grads.iter().map(|(_, g)| g.norm()).collect();
            let norm = if norms.is_empty() { 0.0 } else { Tensor::stack(&norms, 0).norm().double_value(&[]) };
            let scale =
                if c.max_grad_norm > 0.0 && norm > c.max_grad_norm { c.max_grad_norm / (norm + 1e-6) } else { 1.0 };
            self.step += 1;
            let bias1 = 1.0 - c.beta1.powi(self.step as i32);
            let bias2_sqrt = (1.0 - c.beta2.powi(self.step as i32)).sqrt();
            // θ ← θ − lr/bias1 · m / (√v/bias2_sqrt + ε)
            //   = θ + m / ((√v + ε·bias2_sqrt) · −bias1/(lr·bias2_sqrt))
            let denominator_scale = -bias1 / (c.learning_rate * bias2_sqrt);
            for (name, mut grad) in grads {
                if scale < 1.0 {
                    let _ = grad.g_mul_scalar_(scale);
                }
                let (m, v) = self.moments.get_mut(name).expect("Adam was built for these variables");
                let _ = m.lerp_(&grad, 1.0 - c.beta1);
                let _ = v.lerp_(&grad.square(), 1.0 - c.beta2);
                let mut denominator = v.sqrt();
                let _ = denominator.g_add_scalar_(c.epsilon * bias2_sqrt).g_mul_scalar_(denominator_scale);
                let _ = variables[name].shallow_clone().addcdiv_(m, &denominator);
            }
            norm
        })
    }

    /// Moments as named tensors (`{prefix}m.{name}`, `{prefix}v.{name}`).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.moments.len());
        for (name, (m, v)) in &self.moments {
            out.push((format!("{prefix}m.{name}"), m.shallow_clone()));
            out.push((format!("{prefix}v.{name}"), v.shallow_clone()));
        }
        out
    }

    pub fn load_state(&mut self, prefix: &str, step: u64, tensors: &BTreeMap<String, Tensor>) -> Result<(), String> {
        for (name, (m, v)) in self.moments.iter_mut() {
            for (which, moment) in [("m", m), ("v", v)] {
                let key = format!("{prefix}{which}.{name}");
                let saved = tensors.get(&key).ok_or_else(|| format!("checkpoint lacks {key}"))?;
                if saved.size() != moment.size() {
                    return Err(format!("{key}: shape {:?} in the checkpoint, {:?} here", saved.size(), moment.size()));
                }
                tch::no_grad(|| moment.copy_(saved));
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_by_the_learning_rate_and_clips() {
        // After one step Adam moves each coordinate by lr·sign(g) (m̂/√v̂ = ±1).
        let x = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let variables = BTreeMap::from([("x".to_string(), x.shallow_clone())]);
        let mut adam = Adam::new(AdamConfig { max_grad_norm: 1.0, ..AdamConfig::with_learning_rate(0.1) }, &variables);
        (&x * Tensor::from_slice(&[3.0f32, -4.0])).sum(tch::Kind::Float).backward();
        let norm = adam.step(&variables);
        assert!((norm - 5.0).abs() < 1e-6);
        let after: Vec<f32> = Vec::try_from(&x.detach()).unwrap();
        assert!((after[0] - 0.9).abs() < 1e-5 && (after[1] + 1.9).abs() < 1e-5, "{after:?}");
    }

    #[test]
    fn steps_follow_adams_equations_with_and_without_clipping() {
        // Twelve steps on two variables, the gradients large enough that
        // some steps clip, against the equations in f64.
        let config = AdamConfig { max_grad_norm: 3.0, ..AdamConfig::with_learning_rate(0.05) };
        let start = [[0.5f64, -1.0, 2.0], [0.25, 3.0, -0.75]];
        let xs: Vec<Tensor> =
            start.iter().map(|values| Tensor::from_slice(&values.map(|x| x as f32)).set_requires_grad(true)).collect();
        let variables: BTreeMap<String, Tensor> =
            xs.iter().enumerate().map(|(i, x)| (format!("x{i}"), x.shallow_clone())).collect();
        let mut adam = Adam::new(config, &variables);
        let (mut theta, mut m, mut v) = (start, [[0.0f64; 3]; 2], [[0.0f64; 3]; 2]);
        for t in 1..=12 {
            // loss = Σ k·x³ with k = t (so the gradient 3·t·x² grows, and clips).
            let loss = xs.iter().map(|x| x.pow_tensor_scalar(3).sum(tch::Kind::Float) * t as f64).sum::<Tensor>();
            loss.backward();
            let grads = theta.map(|row| row.map(|x| 3.0 * t as f64 * x * x));
            let norm = grads.iter().flatten().map(|g| g * g).sum::<f64>().sqrt();
            let scale = if norm > config.max_grad_norm { config.max_grad_norm / (norm + 1e-6) } else { 1.0 };
            let reported = adam.step(&variables);
            assert!((reported - norm).abs() < 1e-4 * norm, "step {t}: norm {reported} against {norm}");
            let (bias1, bias2) = (1.0 - config.beta1.powi(t), 1.0 - config.beta2.powi(t));
            for i in 0..2 {
                for j in 0..3 {
                    let g = grads[i][j] * scale;
                    m[i][j] = config.beta1 * m[i][j] + (1.0 - config.beta1) * g;
                    v[i][j] = config.beta2 * v[i][j] + (1.0 - config.beta2) * g * g;
                    let denominator = v[i][j].sqrt() / bias2.sqrt() + config.epsilon;
                    theta[i][j] -= config.learning_rate / bias1 * m[i][j] / denominator;
                }
                let ours: Vec<f32> = Vec::try_from(&xs[i].detach()).unwrap();
                for (ours, expected) in ours.iter().zip(theta[i]) {
                    assert!((f64::from(*ours) - expected).abs() < 1e-4, "step {t}: {ours} against {expected}");
                }
                // The equations use their own θ; keep the two on one path.
                theta[i] = ours.iter().map(|&x| f64::from(x)).collect::<Vec<_>>().try_into().unwrap();
            }
            for x in &xs {
                let mut grad = x.grad();
                let _ = grad.zero_();
            }
        }
    }
}
