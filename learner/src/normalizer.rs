//! Running observation normalisation: x̂ = clamp((x − μ) / √(σ² + ε), −10, 10)
//! per feature, with μ and σ² merged batch by batch (Chan et al.'s parallel
//! update, in f64 so that millions of samples do not drift). Every network
//! sees normalised observations; the actors get μ and the denominator with
//! the policy weights (`normalizer.mean`, `normalizer.std`).
//!
//! A feature that never varied in training (a signal's distance on a road
//! without signals) gets the denominator [`UNSEEN_STD`], so it reads as 0
//! wherever it is used: the networks cannot have learnt anything from it,
//! and dividing an unseen value by √ε would feed them ±10 where they only
//! ever saw 0.

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// Normalised observations are clipped to ±this.
pub const CLIP: f64 = 10.0;
const EPSILON: f64 = 1e-8;
/// Below this variance a feature counts as never having varied.
const CONSTANT_VARIANCE: f64 = 1e-12;
/// The denominator of a feature that never varied: (x − μ) / it is
/// below 1e-20 for any observation value the features can take.
pub const UNSEEN_STD: f32 = 1e30;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    count: f64,
    mean: Vec<f64>,
    /// Sum of squared deviations from the mean.
    m2: Vec<f64>,
}

impl Normalizer {
    pub fn new(len: usize) -> Self {
        Self { count: 0.0, mean: vec![0.0; len], m2: vec![0.0; len] }
    }

    pub fn len(&self) -> usize {
        self.mean.len()
    }

    pub fn is_empty(&self) -> bool {
        self.mean.is_empty()
    }

    pub fn count(&self) -> f64 {
        self.count
    }

    /// Merges the statistics of `rows` (row-major, `len()` per row).
    pub fn update(&mut self, rows: &[f32]) {
        let len = self.len();
        assert_eq!(rows.len() % len, 0, "rows of {len} features");
        let n = (rows.len() / len) as f64;
        if n == 0.0 {
            return;
        }
        let mut batch_mean = vec![0.0f64; len];
        for row in rows.chunks_exact(len) {
            for (m, &x) in batch_mean.iter_mut().zip(row) {
                *m += x as f64;
            }
        }
        batch_mean.iter_mut().for_each(|m| *m /= n);
        let mut batch_m2 = vec![0.0f64; len];
        for row in rows.chunks_exact(len) {
            for ((s, &m), &x) in batch_m2.iter_mut().zip(&batch_mean).zip(row) {
                *s += (x as f64 - m) * (x as f64 - m);
            }
        }
        let total = self.count + n;
        for j in 0..len {
            let delta = batch_mean[j] - self.mean[j];
            self.mean[j] += delta * n / total;
            self.m2[j] += batch_m2[j] + delta * delta * self.count * n / total;
        }
        self.count = total;
    }

    /// μ and √(σ² + ε) as f32, what the actors apply.
    pub fn mean_and_std(&self) -> (Vec<f32>, Vec<f32>) {
        let mean = self.mean.iter().map(|&m| m as f32).collect();
        let std = self
            .m2
            .iter()
            .map(|&s| {
                let variance = if self.count > 0.0 { s / self.count } else { 1.0 };
                if variance < CONSTANT_VARIANCE { UNSEEN_STD } else { (variance + EPSILON).sqrt() as f32 }
            })
            .collect();
        (mean, std)
    }

    /// The normalisation as tensors on `device`, ready for [`Self::apply`].
    pub fn tensors(&self, device: Device) -> NormalizerTensors {
        let (mean, std) = self.mean_and_std();
        NormalizerTensors {
            mean: Tensor::from_slice(&mean).to_device(device),
            std: Tensor::from_slice(&std).to_device(device),
        }
    }
}

pub struct NormalizerTensors {
    pub mean: Tensor,
    pub std: Tensor,
}

impl NormalizerTensors {
    /// [B, L] → [B, L].
    pub fn apply(&self, observations: &Tensor) -> Tensor {
        ((observations - &self.mean) / &self.std).clamp(-CLIP, CLIP).to_kind(Kind::Float)
    }
}

/// Reward normalisation (`[reward] normalize`): the running moments of every
/// reward the generator was paid so far, merged batch by batch like the
/// observations', and checkpointed with them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardScale(Normalizer);

impl Default for RewardScale {
    fn default() -> Self {
        Self(Normalizer::new(1))
    }
}

impl RewardScale {
    /// Merges `rewards` into the moments and divides each by their running
    /// standard deviation (1 while the rewards have not varied); returns the
    /// divisor. No mean is subtracted: GAIL's reward −log(1 − D) is
    /// positive and also pays for staying on the road, which a shift would
    /// turn into a price.
    pub fn apply(&mut self, rewards: &mut [f32]) -> f32 {
        self.0.update(rewards);
        let std = self.0.mean_and_std().1[0];
        let divisor = if std >= UNSEEN_STD { 1.0 } else { std };
        rewards.iter_mut().for_each(|r| *r /= divisor);
        divisor
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merged_batches_match_one_pass() {
        let rows: Vec<f32> = (0..60).map(|i| ((i * 37) % 11) as f32 * 0.5 - 1.0).collect();
        let mut whole = Normalizer::new(3);
        whole.update(&rows);
        let mut parts = Normalizer::new(3);
        parts.update(&rows[..21]);
        parts.update(&rows[21..]);
        let ((m1, s1), (m2, s2)) = (whole.mean_and_std(), parts.mean_and_std());
        for j in 0..3 {
            assert!((m1[j] - m2[j]).abs() < 1e-6 && (s1[j] - s2[j]).abs() < 1e-6);
            let column: Vec<f64> = rows.iter().skip(j).step_by(3).map(|&x| x as f64).collect();
            let mean = column.iter().sum::<f64>() / 20.0;
            let var = column.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 20.0;
            assert!((m1[j] as f64 - mean).abs() < 1e-6 && (s1[j] as f64 - var.sqrt()).abs() < 1e-5);
        }
    }

    #[test]
    fn a_feature_that_never_varied_reads_as_zero() {
        let mut n = Normalizer::new(2);
        n.update(&[150.0, -1.0, 150.0, 1.0]);
        assert_eq!(n.mean_and_std().1[0], UNSEEN_STD);
        let x = n.tensors(Device::Cpu).apply(&Tensor::from_slice(&[20.0f32, 1.0]).view([1, 2]));
        let x: Vec<f32> = Vec::try_from(&x.flatten(0, -1)).unwrap();
        assert!(x[0].abs() < 1e-20, "an unseen signal distance must not saturate the input: {}", x[0]);
        assert!((x[1] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn apply_clips() {
        let mut n = Normalizer::new(1);
        n.update(&[-1.0, 1.0]);
        let x = n.tensors(Device::Cpu).apply(&Tensor::from_slice(&[0.5f32, 100.0]).view([2, 1]));
        let x: Vec<f32> = Vec::try_from(&x.flatten(0, -1)).unwrap();
        assert!((x[0] - 0.5).abs() < 1e-6 && x[1] == 10.0);
    }

    #[test]
    fn reward_scale_divides_by_the_running_std_of_every_batch_so_far() {
        let mut scale = RewardScale::default();
        let mut constant = vec![2.0f32; 4];
        assert_eq!(scale.apply(&mut constant), 1.0, "no spread yet: unscaled");
        assert_eq!(constant, [2.0; 4]);
        // All eight rewards (five 2s, 0, 6, 4): mean 2.5, variance 22/8 = 2.75.
        let mut rewards = vec![0.0f32, 6.0, 4.0, 2.0];
        let divisor = scale.apply(&mut rewards);
        assert!((divisor - 2.75f32.sqrt()).abs() < 1e-4, "{divisor}");
        assert!((rewards[1] - 6.0 / 2.75f32.sqrt()).abs() < 1e-4 && rewards[0] == 0.0);
    }
}
