//! The share rule of lock-step mode (`Lockstep` in `weights.proto`): which
//! actor produces how many of a version's rollout samples. The learner
//! checks each batch against it and the actors produce by it, so it is
//! written once, here.

use crate::cusgail::v1::Lockstep;

/// Rollout samples actor `actor_id` produces for a version announcing
/// `lockstep`: an equal share, one more for the first `rollout_samples mod
/// actors` ids; None for an id outside 0 .. actors−1, which takes no part.
pub fn share(lockstep: &Lockstep, actor_id: u32) -> Option<u32> {
    (actor_id < lockstep.actors).then(|| {
        let (each, rest) = (lockstep.rollout_samples / lockstep.actors, lockstep.rollout_samples % lockstep.actors);
        each + u32::from(actor_id < rest)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_add_up_to_the_batch_and_differ_by_one_at_most() {
        for (rollout_samples, actors) in [(4096, 2), (4096, 3), (5, 8), (0, 4), (1, 1)] {
            let lockstep = Lockstep { actors, rollout_samples };
            let shares: Vec<u32> = (0..actors).map(|k| share(&lockstep, k).unwrap()).collect();
            assert_eq!(shares.iter().sum::<u32>(), rollout_samples, "{shares:?}");
            assert!(shares.iter().max().unwrap() - shares.iter().min().unwrap() <= 1, "{shares:?}");
            assert_eq!(share(&lockstep, actors), None, "an id past the last takes no part");
        }
    }
}
