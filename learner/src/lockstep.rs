//! Lock-step mode on the learner's side (`[lockstep]`): what each version
//! announces to the actors, and the check and order of the batch they send
//! back. The share rule itself is the contract's (`cusgail_proto::lockstep`).

use crate::experiment::ExperimentConfig;
use anyhow::ensure;
use cusgail_proto::cusgail::v1::{Lockstep, TrajectoryChunk};

/// What the version published before iteration `next_iteration` announces:
/// a batch of rollouts where that iteration is adversarial, none where it is
/// BC (the warm start included) or past the last one.
pub fn announcement(config: &ExperimentConfig, next_iteration: u64) -> Option<Lockstep> {
    let lockstep = config.lockstep.as_ref()?;
    Some(Lockstep { actors: lockstep.actors, rollout_samples: config.rollout_samples_after(next_iteration) })
}

/// The batch of `version` in actor order (each actor's samples in the order
/// it sent them), after checking that every sample is of `version` and
/// every actor sent exactly its share: replay hands samples over in the
/// order they arrived, which the actors' timing decides.
pub fn in_actor_order(batch: TrajectoryChunk, version: u64, lockstep: &Lockstep) -> anyhow::Result<TrajectoryChunk> {
    let n = batch.samples as usize;
    ensure!(batch.actor_id.len() == n, "lock-step: the rollout batch does not say which actor sent each sample");
    if let Some(stale) = batch.policy_version.iter().find(|&&v| v != version) {
        anyhow::bail!("lock-step: a rollout sample of version {stale} in the batch of version {version}");
    }
    let mut counts = vec![0u32; lockstep.actors as usize];
    for &actor in &batch.actor_id {
        ensure!(
            actor < lockstep.actors,
            "lock-step: a sample from actor {actor}, past the {} taking part",
            lockstep.actors
        );
        counts[actor as usize] += 1;
    }
    for (actor, &count) in counts.iter().enumerate() {
        let share = cusgail_proto::lockstep::share(lockstep, actor as u32).expect("an actor taking part");
        ensure!(
            count == share,
            "lock-step: actor {actor} sent {count} samples of version {version}, its share is {share}"
        );
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&k| batch.actor_id[k]); // stable: each actor's own order stays
    Ok(cusgail_proto::chunk::select(&batch, &order))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::LockstepConfig;

    /// Actor `a`'s k-th sample carries 10a + k in its observation (width 3).
    fn batch(arrival: &[(u32, u32)]) -> TrajectoryChunk {
        let mut chunk = TrajectoryChunk { samples: arrival.len() as u32, ..Default::default() };
        for &(actor, k) in arrival {
            let tag = (10 * actor + k) as f32;
            chunk.observation.extend([tag; 3]);
            chunk.action.extend([tag, -tag]);
            chunk.actor_id.push(actor);
            chunk.agent_id.push(k);
            chunk.policy_version.push(7);
            chunk.done.push(k == 1);
        }
        chunk
    }

    #[test]
    fn any_arrival_order_gives_one_batch() {
        let lockstep = Lockstep { actors: 2, rollout_samples: 4 };
        let first = in_actor_order(batch(&[(0, 0), (0, 1), (1, 0), (1, 1)]), 7, &lockstep).unwrap();
        let other = in_actor_order(batch(&[(1, 0), (1, 1), (0, 0), (0, 1)]), 7, &lockstep).unwrap();
        assert_eq!(first, other);
        assert_eq!(first.observation[..6], [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        assert_eq!(first.action[6..], [11.0, -11.0]);
        assert_eq!(first.done, [false, true, false, true]);
    }

    #[test]
    fn a_short_share_a_stale_sample_or_a_stranger_is_refused() {
        let lockstep = Lockstep { actors: 2, rollout_samples: 4 };
        let short = in_actor_order(batch(&[(0, 0), (0, 1), (0, 2), (1, 0)]), 7, &lockstep).unwrap_err();
        assert!(short.to_string().contains("actor 0 sent 3 samples"), "{short}");
        let stale = in_actor_order(batch(&[(0, 0), (0, 1), (1, 0), (1, 1)]), 8, &lockstep).unwrap_err();
        assert!(stale.to_string().contains("version 7 in the batch of version 8"), "{stale}");
        let stranger = in_actor_order(batch(&[(0, 0), (0, 1), (2, 0), (1, 1)]), 7, &lockstep).unwrap_err();
        assert!(stranger.to_string().contains("actor 2"), "{stranger}");
    }

    #[test]
    fn only_adversarial_iterations_ask_for_rollouts() {
        let config = ExperimentConfig {
            iterations: 10,
            bc_warm_start_iterations: 3,
            lockstep: Some(LockstepConfig { actors: 2 }),
            ..Default::default()
        };
        let asked = |i| announcement(&config, i).unwrap().rollout_samples;
        assert_eq!(
            (asked(0), asked(2), asked(3), asked(9), asked(10)),
            (0, 0, config.rollout.batch, config.rollout.batch, 0)
        );
        let bc = ExperimentConfig { algorithm: crate::experiment::Algorithm::Bc, ..config.clone() };
        assert_eq!(announcement(&bc, 5).unwrap().rollout_samples, 0);
        assert!(announcement(&ExperimentConfig::default(), 5).is_none(), "free-running: nothing announced");
    }
}
