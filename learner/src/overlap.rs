//! How one adversarial update shares the CPU's intra-op threads between the
//! generator's PPO epochs and the discriminator's epochs.
//!
//! The two read and write disjoint networks, so nothing orders them but
//! the threads. libtorch runs each operation of a minibatch step on every
//! intra-op thread (OpenMP), and at the default minibatch most of an
//! operation is too small to split well: the threads meet at a barrier per
//! operation, and on a host whose actors share the cores a thread that an
//! actor preempts holds the other at every one. Overlapped, the
//! discriminator's epochs run on a thread of their own beside the first PPO
//! epochs, each side on half the threads (one each on two cores); the PPO
//! epochs left then take every thread.
//!
//! Which epochs run on how many threads follows from the configuration
//! alone, never from timing (libtorch's sums depend on the thread count),
//! so a run stays bit-reproducible on one machine.

use serde::Serialize;
use tch::Device;

use crate::flops::iteration_flops;
use crate::nets::ObservationShape;
use crate::trainer::TrainerConfig;

/// The order of an adversarial update's two parts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum UpdateSchedule {
    /// PPO's epochs, then the discriminator's, each on every intra-op thread.
    Sequential,
    /// The discriminator's epochs beside the first `ppo_epochs` PPO epochs
    /// (each side on half the threads), then the remaining PPO epochs on
    /// every thread.
    Overlapped { ppo_epochs: usize },
}

impl UpdateSchedule {
    /// The schedule for `config` on `device` with this thread's intra-op
    /// `threads`: overlapped on a CPU with two threads or more, beside as
    /// many PPO epochs as come closest to the discriminator's FLOPs (so the
    /// two sides take about as long); sequential on a GPU, where both
    /// sides' kernels queue on one stream anyway.
    pub fn for_config(config: &TrainerConfig, shape: ObservationShape, device: Device, threads: i32) -> Self {
        let epochs = config.ppo.epochs;
        if device != Device::Cpu || threads < 2 || epochs == 0 || config.discriminator.epochs == 0 {
            return Self::Sequential;
        }
        let flops = iteration_flops(config, shape);
        let per_ppo_epoch = flops.ppo / epochs as f64;
        let beside = (flops.discriminator / per_ppo_epoch).round() as usize;
        Self::Overlapped { ppo_epochs: beside.clamp(1, epochs) }
    }
}

/// Runs `beside` on a thread of its own and `here` on the calling thread at
/// once, each with half of this thread's intra-op `threads` (at least one),
/// and restores `threads` before returning both results.
pub fn run_beside<A: Send, B>(threads: i32, beside: impl FnOnce() -> A + Send, here: impl FnOnce() -> B) -> (A, B) {
    let theirs = (threads / 2).max(1);
    let results = std::thread::scope(|scope| {
        let handle = scope.spawn(move || {
            // A new thread starts from libtorch's process-wide count.
            tch::set_num_threads(theirs);
            beside()
        });
        tch::set_num_threads((threads - theirs).max(1));
        let mine = here();
        match handle.join() {
            Ok(their_result) => (their_result, mine),
            Err(panic) => std::panic::resume_unwind(panic),
        }
    });
    tch::set_num_threads(threads);
    results
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHAPE: ObservationShape = ObservationShape { frames: 4, frame_len: 72 };

    #[test]
    fn the_default_experiment_overlaps_the_discriminator_with_two_of_its_four_ppo_epochs() {
        let config = TrainerConfig {
            discriminator: crate::discriminator::DiscriminatorConfig { gradient_penalty: 10.0, ..Default::default() },
            ..Default::default()
        };
        assert_eq!(config.ppo.epochs, 4);
        // The discriminator's 3.06 MFLOP a sample against 1.38 a PPO epoch.
        assert_eq!(
            UpdateSchedule::for_config(&config, SHAPE, Device::Cpu, 2),
            UpdateSchedule::Overlapped { ppo_epochs: 2 }
        );
        assert_eq!(UpdateSchedule::for_config(&config, SHAPE, Device::Cpu, 1), UpdateSchedule::Sequential);
        assert_eq!(UpdateSchedule::for_config(&config, SHAPE, Device::Cuda(0), 2), UpdateSchedule::Sequential);
        let one_epoch = TrainerConfig { ppo: crate::ppo::PpoConfig { epochs: 1, ..Default::default() }, ..config };
        assert_eq!(
            UpdateSchedule::for_config(&one_epoch, SHAPE, Device::Cpu, 2),
            UpdateSchedule::Overlapped { ppo_epochs: 1 }
        );
    }

    #[test]
    fn both_sides_run_and_the_thread_count_comes_back() {
        tch::set_num_threads(2);
        let (theirs, mine) = run_beside(2, tch::get_num_threads, tch::get_num_threads);
        assert_eq!((theirs, mine), (1, 1));
        assert_eq!(tch::get_num_threads(), 2);
    }
}
