//! Samples of a `TrajectoryChunk` picked by position, every column at once
//! (an absent optional column stays absent): the actors cut a chunk to
//! their lock-step share with it, the learner puts a batch in actor order.

use crate::cusgail::v1::TrajectoryChunk;

/// The samples of `chunk` at `rows`, in that order.
pub fn select(chunk: &TrajectoryChunk, rows: &[usize]) -> TrajectoryChunk {
    fn pick<T: Copy>(column: &[T], width: usize, rows: &[usize]) -> Vec<T> {
        if column.is_empty() {
            return Vec::new();
        }
        rows.iter().flat_map(|&k| column[k * width..(k + 1) * width].iter().copied()).collect()
    }
    let observation_width = chunk.observation.len().checked_div(chunk.samples as usize).unwrap_or(0);
    TrajectoryChunk {
        samples: rows.len() as u32,
        observation: pick(&chunk.observation, observation_width, rows),
        action: pick(&chunk.action, 2, rows),
        behaviour_log_prob: pick(&chunk.behaviour_log_prob, 1, rows),
        reward: pick(&chunk.reward, 1, rows),
        done: pick(&chunk.done, 1, rows),
        truncated: pick(&chunk.truncated, 1, rows),
        agent_id: pick(&chunk.agent_id, 1, rows),
        episode_id: pick(&chunk.episode_id, 1, rows),
        style: pick(&chunk.style, 1, rows),
        command: pick(&chunk.command, 1, rows),
        policy_version: pick(&chunk.policy_version, 1, rows),
        actor_id: pick(&chunk.actor_id, 1, rows),
        style_distance: pick(&chunk.style_distance, 1, rows),
        latent: pick(&chunk.latent, 1, rows),
        avoided: pick(&chunk.avoided, 1, rows),
        synthesized: pick(&chunk.synthesized, 1, rows),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_column_follows_the_rows_and_absent_ones_stay_absent() {
        let chunk = TrajectoryChunk {
            samples: 3,
            observation: vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5],
            action: vec![0.0, -0.0, 1.0, -1.0, 2.0, -2.0],
            agent_id: vec![10, 11, 12],
            done: vec![false, true, false],
            ..Default::default()
        };
        let picked = select(&chunk, &[2, 0]);
        assert_eq!(picked.samples, 2);
        assert_eq!(picked.observation, [2.0, 2.5, 0.0, 0.5]);
        assert_eq!(picked.action, [2.0, -2.0, 0.0, -0.0]);
        assert_eq!((picked.agent_id, picked.done), (vec![12, 10], vec![false, false]));
        assert!(picked.reward.is_empty() && picked.latent.is_empty() && picked.synthesized.is_empty());
    }
}
