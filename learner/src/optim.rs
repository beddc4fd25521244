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
    /// them in place; returns the norm before clipping.
    pub fn step(&mut self, variables: &BTreeMap<String, Tensor>) -> f64 {
        let c = self.config;
        tch::no_grad(|| {
            let grads: Vec<(&String, Tensor)> = variables.iter().map(|(name, v)| (name, v.grad())).collect();
            let norm = grads
                .iter()
                .filter(|(_, g)| g.defined())
                .map(|(_, g)| g.square().sum(tch::Kind::Double).double_value(&[]))
                .sum::<f64>()
                .sqrt();
            let scale =
                if c.max_grad_norm > 0.0 && norm > c.max_grad_norm { c.max_grad_norm / (norm + 1e-6) } else { 1.0 };
            self.step += 1;
            let bias1 = 1.0 - c.beta1.powi(self.step as i32);
            let bias2_sqrt = (1.0 - c.beta2.powi(self.step as i32)).sqrt();
            for (name, grad) in grads {
                if !grad.defined() {
                    continue;
                }
                let grad = if scale < 1.0 { grad * scale } else { grad };
                let (m, v) = self.moments.get_mut(name).expect("Adam was built for these variables");
                let _ = m.g_mul_scalar_(c.beta1).g_add_(&(&grad * (1.0 - c.beta1)));
                let _ = v.g_mul_scalar_(c.beta2).g_add_(&(grad.square() * (1.0 - c.beta2)));
                let denominator = v.sqrt() / bias2_sqrt + c.epsilon;
                let mut variable = variables[name].shallow_clone();
                let _ = variable.g_sub_(&(&*m / &denominator * (c.learning_rate / bias1)));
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
}
