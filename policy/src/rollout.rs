//! An actor's rollouts: E envs stepped together with one batched forward
//! pass and sampled actions, and the samples gathered into
//! `TrajectoryChunk`s in which each agent's segment is contiguous.
//!
//! A segment is one agent's consecutive samples within one chunk, keyed by
//! (episode id, agent id); it ends with `done` or `truncated` set when the
//! agent's episode ended there, and with neither when the chunk was cut
//! first (the learner bootstraps such a segment's value). Episode ids are
//! unique per actor: `actor_id << 40 | counter`.
//!
//! What this module must not do: touch the network or the clock (the
//! process loop in `run` does), or allocate per step once its buffers have
//! grown (chunks are filled into a buffer the caller keeps).

use crate::avoidance::CollisionAvoidance;
use crate::env::{Batch, Env, EnvConfig, ExpertScenes, StepResult, mark_terminal};
use crate::policy::{Policy, PolicyError, PolicyOutput, Scratch, log_prob, sample_actions};
use cusgail_proto::cusgail::v1::TrajectoryChunk;
use cusgail_sim::rng::Rng;
use std::collections::HashMap;
use std::ops::Range;

/// Bits of an episode id below the actor id.
const EPISODE_COUNTER_BITS: u32 = 40;

/// One sample as the builder takes it.
#[derive(Clone, Copy, Debug)]
pub struct Sample<'a> {
    pub observation: &'a [f32],
    pub action: &'a [f32],
    pub log_prob: f32,
    pub result: StepResult,
    pub episode_id: u64,
    pub style: u32,
    /// Distance from the style's centre (DC), if measured.
    pub style_distance: Option<f32>,
    /// The agent's latent code (InfoGAIL), if the policy has codes.
    pub latent: Option<u32>,
    pub command: u32,
    pub policy_version: u64,
    /// Whether the collision-avoidance mechanism chose the action, if it ran.
    pub avoided: Option<bool>,
}

/// One agent's samples within the chunk being built.
#[derive(Debug, Default)]
struct Segment {
    episode_id: u64,
    agent_id: u32,
    observation: Vec<f32>,
    action: Vec<f32>,
    log_prob: Vec<f32>,
    done: Vec<bool>,
    truncated: Vec<bool>,
    style: Vec<u32>,
    style_distance: Vec<f32>,
    latent: Vec<u32>,
    command: Vec<u32>,
    policy_version: Vec<u64>,
    avoided: Vec<bool>,
}

impl Segment {
    fn clear(&mut self) {
        self.observation.clear();
        self.action.clear();
        self.log_prob.clear();
        self.done.clear();
        self.truncated.clear();
        self.style.clear();
        self.style_distance.clear();
        self.latent.clear();
        self.command.clear();
        self.policy_version.clear();
        self.avoided.clear();
    }
}

/// Gathers samples into a chunk with contiguous per-agent segments.
#[derive(Debug, Default)]
pub struct ChunkBuilder {
    /// Segments of the current chunk, in order of their first sample; those
    /// past `used` are spare buffers kept for their capacity.
    segments: Vec<Segment>,
    used: usize,
    open: HashMap<(u64, u32), usize>,
    samples: usize,
}

impl ChunkBuilder {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn push(&mut self, sample: Sample<'_>) {
        let key = (sample.episode_id, sample.result.agent_id);
        let index = *self.open.entry(key).or_insert_with(|| {
            if self.used == self.segments.len() {
                self.segments.push(Segment::default());
            }
            self.used += 1;
            self.used - 1
        });
        let segment = &mut self.segments[index];
        (segment.episode_id, segment.agent_id) = key;
        segment.observation.extend_from_slice(sample.observation);
        segment.action.extend_from_slice(sample.action);
        segment.log_prob.push(sample.log_prob);
        segment.done.push(sample.result.done);
        segment.truncated.push(sample.result.truncated);
        segment.style.push(sample.style);
        segment.style_distance.extend(sample.style_distance);
        segment.latent.extend(sample.latent);
        segment.command.push(sample.command);
        segment.policy_version.push(sample.policy_version);
        segment.avoided.extend(sample.avoided);
        self.samples += 1;
    }

    /// Fills `chunk` with everything gathered (segment after segment) and
    /// starts a new chunk; false, with `chunk` untouched, if there is nothing.
    pub fn take(&mut self, actor_id: u32, chunk: &mut TrajectoryChunk) -> bool {
        if self.samples == 0 {
            return false;
        }
        *chunk = TrajectoryChunk { samples: self.samples as u32, ..TrajectoryChunk::default() };
        for segment in &mut self.segments[..self.used] {
            let n = segment.done.len();
            chunk.observation.extend_from_slice(&segment.observation);
            chunk.action.extend_from_slice(&segment.action);
            chunk.behaviour_log_prob.extend_from_slice(&segment.log_prob);
            chunk.done.extend_from_slice(&segment.done);
            chunk.truncated.extend_from_slice(&segment.truncated);
            chunk.agent_id.extend(std::iter::repeat_n(segment.agent_id, n));
            chunk.episode_id.extend(std::iter::repeat_n(segment.episode_id, n));
            chunk.style.extend_from_slice(&segment.style);
            // Every sample of an actor has them, or none.
            chunk.style_distance.extend_from_slice(&segment.style_distance);
            chunk.latent.extend_from_slice(&segment.latent);
            chunk.command.extend_from_slice(&segment.command);
            chunk.policy_version.extend_from_slice(&segment.policy_version);
            chunk.avoided.extend_from_slice(&segment.avoided);
            segment.clear();
        }
        chunk.actor_id = vec![actor_id; self.samples];
        self.used = 0;
        self.samples = 0;
        self.open.clear();
        true
    }
}

/// How an actor runs its envs.
#[derive(Clone, Copy, Debug)]
pub struct RolloutConfig {
    pub sims: usize,
    pub env: EnvConfig,
    pub actor_id: u32,
    pub seed: u64,
}

/// E envs stepped as one batch, and the chunk of their samples.
pub struct Rollouts<'s> {
    config: RolloutConfig,
    envs: Vec<Env<'s>>,
    /// Per env, its current episode's id.
    episode_ids: Vec<u64>,
    episodes: u64,
    /// Episode starts and latent codes.
    rng: Rng,
    /// Exploration noise.
    noise_rng: Rng,
    batch: Batch,
    rows: Vec<Range<usize>>,
    scratch: Scratch,
    output: PolicyOutput,
    noise: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    results: Vec<StepResult>,
    chunk: ChunkBuilder,
    avoidance: Option<CollisionAvoidance>,
    triggered: Vec<bool>,
}

impl<'s> Rollouts<'s> {
    /// Envs over `scenes`: env `e` runs on `scenes[e % scenes.len()]`, so
    /// several roads (data sets) share the actor's simulations evenly.
    pub fn new(scenes: &[&'s ExpertScenes], config: RolloutConfig) -> Self {
        assert!(!scenes.is_empty(), "rollouts need expert scenes");
        let mut rng = Rng::new(config.seed);
        let envs = (0..config.sims)
            .map(|e| Env::new(scenes[e % scenes.len()], config.env, rng.fork(e as u64).next_u64()))
            .collect();
        let noise_rng = rng.fork(u64::MAX);
        Self {
            config,
            envs,
            episode_ids: vec![0; config.sims],
            episodes: 0,
            rng,
            noise_rng,
            batch: Batch::default(),
            rows: Vec::with_capacity(config.sims),
            scratch: Scratch::new(),
            output: PolicyOutput::default(),
            noise: Vec::new(),
            actions: Vec::new(),
            log_probs: Vec::new(),
            results: Vec::new(),
            chunk: ChunkBuilder::new(),
            avoidance: None,
            triggered: Vec::new(),
        }
    }

    /// Drives with the collision-avoidance mechanism correcting the sampled
    /// actions; each sample then says whether its action was the mechanism's.
    pub fn with_avoidance(mut self, avoidance: CollisionAvoidance) -> Self {
        self.avoidance = Some(avoidance);
        self
    }

    /// Agents driving now, over all envs.
    pub fn agents(&self) -> usize {
        self.batch.len()
    }

    /// One step of every env: envs whose episode ended start a new one with
    /// `controlled_agents` agents, every agent acts on an action sampled from
    /// `policy`, and the samples join the chunk. Returns how many there were.
    pub fn step(&mut self, policy: &Policy, controlled_agents: usize) -> Result<usize, PolicyError> {
        for (env, episode_id) in self.envs.iter_mut().zip(&mut self.episode_ids) {
            if env.finished() {
                env.reset(controlled_agents, &mut self.rng);
                *episode_id = (self.config.actor_id as u64) << EPISODE_COUNTER_BITS | self.episodes;
                self.episodes += 1;
            }
        }
        self.batch.clear();
        self.rows.clear();
        for env in &mut self.envs {
            self.rows.push(env.observe(&mut self.batch));
        }
        let rows = self.batch.len();
        if rows > 0 {
            policy.forward(self.batch.input(), &mut self.scratch, &mut self.output)?;
            self.noise.clear();
            self.noise.extend((0..2 * rows).map(|_| self.noise_rng.normal() as f32));
            self.actions.resize(2 * rows, 0.0);
            self.log_probs.resize(rows, 0.0);
            sample_actions(&self.output, &self.noise, &mut self.actions, &mut self.log_probs)?;
            if let Some(avoidance) = &mut self.avoidance
                && avoidance.apply(self.batch.input(), &self.output.mean, &mut self.actions, &mut self.triggered)? > 0
            {
                // The behaviour log-probability of the executed action under
                // the policy (the learner leaves these samples out of PPO's
                // policy loss, but the column must still be true).
                log_prob(&self.output, &self.actions, &mut self.log_probs)?;
            }
        }
        let width = self.config.env.history_frames * cusgail_sim::observation::OBSERVATION_LEN;
        for ((env, range), &episode_id) in self.envs.iter_mut().zip(&self.rows).zip(&self.episode_ids) {
            if range.is_empty() {
                continue;
            }
            self.results.clear();
            env.step(&self.actions[2 * range.start..2 * range.end], &mut self.results);
            for (row, result) in range.clone().zip(&self.results) {
                let observation = &mut self.batch.observations[row * width..(row + 1) * width];
                if result.done {
                    mark_terminal(observation, result);
                }
                self.chunk.push(Sample {
                    observation,
                    action: &self.actions[2 * row..2 * row + 2],
                    log_prob: self.log_probs[row],
                    result: *result,
                    episode_id,
                    style: self.batch.styles[row],
                    style_distance: self.batch.style_distances.get(row).copied(),
                    latent: self.batch.latents.get(row).copied(),
                    command: self.batch.commands[row],
                    policy_version: policy.version(),
                    avoided: self.avoidance.is_some().then(|| self.triggered[row]),
                });
            }
        }
        Ok(rows)
    }

    /// Fills `chunk` with the samples gathered since the last call (see
    /// [`ChunkBuilder::take`]).
    pub fn take_chunk(&mut self, chunk: &mut TrajectoryChunk) -> bool {
        self.chunk.take(self.config.actor_id, chunk)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{random_policy, scenes};
    use cusgail_sim::observation::{Feature, OBSERVATION_LEN};

    #[test]
    fn chunks_hold_each_agents_samples_contiguously_with_their_flags() {
        let (history, actor_id, chunk_steps) = (2, 9, 25);
        let env = EnvConfig { history_frames: history, horizon_steps: 30, ..EnvConfig::default() };
        let mut rollouts = Rollouts::new(&[scenes()], RolloutConfig { sims: 3, env, actor_id, seed: 4 });
        // Wild enough that some agents crash or leave the road before the horizon.
        let policy = random_policy(history, 2.0, 5);
        let (mut chunk, mut chunks, mut stepped) = (TrajectoryChunk::default(), Vec::new(), 0);
        for step in 1..=100 {
            stepped += rollouts.step(&policy, 4).unwrap();
            if step % chunk_steps == 0 && rollouts.take_chunk(&mut chunk) {
                chunks.push(chunk.clone());
            }
        }
        assert!(!rollouts.take_chunk(&mut chunk), "100 steps are 4 whole chunks");
        let samples: usize = chunks.iter().map(|c| c.samples as usize).sum();
        assert_eq!((chunks.len(), samples), (4, stepped));

        let width = history * OBSERVATION_LEN;
        let mut ended = std::collections::HashSet::new();
        let (mut done, mut truncated) = (0, 0);
        for c in &chunks {
            let n = c.samples as usize;
            assert_eq!(c.observation.len(), n * width);
            assert_eq!(c.action.len(), 2 * n);
            for len in [c.behaviour_log_prob.len(), c.done.len(), c.truncated.len(), c.agent_id.len()] {
                assert_eq!(len, n);
            }
            for len in [c.episode_id.len(), c.style.len(), c.command.len(), c.policy_version.len(), c.actor_id.len()] {
                assert_eq!(len, n);
            }
            assert!(c.reward.is_empty());
            assert!(c.actor_id.iter().all(|&a| a == actor_id) && c.policy_version.iter().all(|&v| v == 3));
            assert!(c.episode_id.iter().all(|&e| e >> EPISODE_COUNTER_BITS == actor_id as u64));
            let mut seen = std::collections::HashSet::new();
            for k in 0..n {
                let key = (c.episode_id[k], c.agent_id[k]);
                let continues = k > 0 && key == (c.episode_id[k - 1], c.agent_id[k - 1]);
                assert!(continues || seen.insert(key), "the segment of {key:?} is split within a chunk");
                assert!(!ended.contains(&key), "{key:?} has samples after its episode ended");
                assert!(!(c.done[k] && c.truncated[k]));
                if c.done[k] || c.truncated[k] {
                    let last_of_segment = k + 1 == n || key != (c.episode_id[k + 1], c.agent_id[k + 1]);
                    assert!(last_of_segment, "{key:?} ends in the middle of its segment");
                    ended.insert(key);
                }
                let newest = &c.observation[(k + 1) * width - OBSERVATION_LEN..(k + 1) * width];
                let flagged = newest[Feature::Collision as usize] == 1.0 || newest[Feature::OffRoad as usize] == 1.0;
                assert_eq!(flagged, c.done[k], "terminal indicators are set exactly on done samples");
                done += c.done[k] as usize;
                truncated += c.truncated[k] as usize;
            }
        }
        assert!(done > 0 && truncated > 0, "{done} done, {truncated} truncated");
        // Every episode ends at the 30-step horizon at the latest, so over 100
        // steps each env started at least 4 episodes.
        let episodes: std::collections::HashSet<u64> = chunks.iter().flat_map(|c| c.episode_id.clone()).collect();
        assert!(episodes.len() >= 3 * 4, "{} episodes", episodes.len());
    }

    #[test]
    fn with_the_mechanism_every_sample_says_whether_it_drove_and_keeps_a_true_log_prob() {
        use crate::avoidance::{AvoidanceConfig, CollisionAvoidance, StateLibrary};
        let history = 2;
        let env = EnvConfig { history_frames: history, horizon_steps: 30, ..EnvConfig::default() };
        let data = cusgail_dataset::read(&crate::testing::dataset()).unwrap();
        let states = cusgail_dataset::expert_samples(&data, "fixture", 1).unwrap();
        let settings = AvoidanceConfig { threshold: 2.0, ..Default::default() };
        let library = StateLibrary::build(&states, &settings).unwrap();
        let mechanism = CollisionAvoidance::new(random_policy(history, 0.01, 3), library, &settings).unwrap();
        let config = RolloutConfig { sims: 2, env, actor_id: 1, seed: 4 };
        let mut rollouts = Rollouts::new(&[scenes()], config).with_avoidance(mechanism);
        // Far from π_exp in some states only.
        let policy = random_policy(history, 0.05, 5);
        for _ in 0..20 {
            rollouts.step(&policy, 3).unwrap();
        }
        let mut chunk = TrajectoryChunk::default();
        assert!(rollouts.take_chunk(&mut chunk));
        let n = chunk.samples as usize;
        assert_eq!(chunk.avoided.len(), n);
        let avoided = chunk.avoided.iter().filter(|&&a| a).count();
        assert!(avoided > 0 && avoided < n, "{avoided} of {n} avoided");
        // Each behaviour log-prob is the policy's for the action executed.
        let input = crate::PolicyInput {
            observations: &chunk.observation,
            styles: &chunk.style,
            latents: &chunk.latent,
            commands: &chunk.command,
        };
        let mut output = PolicyOutput::default();
        policy.forward(input, &mut Scratch::new(), &mut output).unwrap();
        let mut expected = vec![0.0; n];
        log_prob(&output, &chunk.action, &mut expected).unwrap();
        for (got, want) in chunk.behaviour_log_prob.iter().zip(&expected) {
            assert!((got - want).abs() < 1e-3, "{got} != {want}");
        }
        // Without the mechanism the column stays empty.
        let mut plain = Rollouts::new(&[scenes()], config);
        plain.step(&policy, 3).unwrap();
        assert!(plain.take_chunk(&mut chunk) && chunk.avoided.is_empty());
    }
}
