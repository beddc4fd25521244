//! The skeleton every update shares (PPO, the discriminator, BC): one epoch
//! over shuffled minibatches, one optimisation step of the replicated model
//! per minibatch, and the epoch's means of what each step reports.

use tch::Tensor;

use crate::parallel::{Replicated, Shard};

/// Per-step diagnostics that average: a step reports the share-weighted sum
/// of its shards' values, an epoch the mean of its steps'.
pub trait Diagnostics: Default {
    /// Adds `weight`·`other` to `self`.
    fn add_weighted(&mut self, weight: f64, other: &Self);
}

/// Means over an epoch's minibatches (what CleanRL logs per update).
#[derive(Clone, Copy, Debug, Default)]
pub struct EpochMeans<S> {
    pub diagnostics: S,
    /// The minimised loss.
    pub loss: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    pub minibatches: usize,
    /// Rows seen (each row of the batch once).
    pub rows: usize,
}

/// One optimisation step per minibatch (`prepare` may adjust it first,
/// e.g. normalise its advantages); `loss` gives a shard's loss and its
/// diagnostics.
pub fn run_epoch<M: Send, B: Shard, S: Diagnostics + Send>(
    model: &mut Replicated<M>,
    minibatches: Vec<B>,
    mut prepare: impl FnMut(&mut B),
    loss: impl Fn(&M, &B) -> (Tensor, S) + Sync,
) -> EpochMeans<S> {
    let mut means = EpochMeans::<S> { minibatches: minibatches.len(), ..EpochMeans::default() };
    let per_step = 1.0 / minibatches.len().max(1) as f64;
    for mut minibatch in minibatches {
        prepare(&mut minibatch);
        means.rows += minibatch.rows() as usize;
        let report = model.step(&minibatch, &loss);
        for (share, shard) in &report.shards {
            means.diagnostics.add_weighted(per_step * share, shard);
        }
        means.loss += per_step * report.loss;
        means.grad_norm += per_step * report.grad_norm;
    }
    means
}

impl Diagnostics for () {
    fn add_weighted(&mut self, _: f64, _: &Self) {}
}
