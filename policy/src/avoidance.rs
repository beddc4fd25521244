//! The collision-avoidance mechanism (seed 000 §3.2.2, design §4).
//!
//! A behaviour-cloned expert policy π_exp runs beside the generator π_gen on
//! the same batch. Where their actions differ by more than a threshold,
//!
//!   ‖(a_gen − a_exp) / σ_a‖₂ > threshold      (σ_a: the expert data's
//!                                              standard deviation per action)
//!
//! the vehicle is taken to be in a state the experts never showed, and it
//! drives instead with the action of the most similar recorded expert
//! states: the inverse-distance-weighted mean of the k nearest neighbours
//! in a [`StateLibrary`] (a k-d tree from `kiddo` over a few standardised
//! observation features). With `keep_steering`, only the acceleration is
//! compared and replaced: the library's yaw rate, from states matched on a
//! few features, has no feedback on where the lane is.

use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::observation::{FEATURES, OBSERVATION_LEN};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use std::num::NonZero;
use std::path::PathBuf;
use std::sync::Arc;

use crate::policy::{Policy, PolicyError, PolicyInput, PolicyOutput, Scratch, deterministic};

/// Observation features a library indexes: a k-d tree's dimension is fixed
/// when it is compiled, and k-d trees lose their edge beyond about ten.
pub const LIBRARY_DIMENSIONS: usize = 8;

/// The default features: what tells a standing queue, a lane drop, a signal
/// and a slow zone apart, the situations PS-GAIL crashes in (EXPERIMENTS.md).
pub const DEFAULT_LIBRARY_FEATURES: [&str; LIBRARY_DIMENSIONS] = [
    "speed",
    "speed_limit_ratio",
    "heading_to_lane",
    "lane_offset",
    "gap",
    "front_dv",
    "lane_end_distance",
    "signal_distance",
];

/// Settings of the mechanism (`[collision_avoidance]` in an experiment).
#[derive(Clone, Debug, PartialEq)]
pub struct AvoidanceConfig {
    /// Largest normalised action difference the generator may have from
    /// the expert policy before the library takes over.
    pub threshold: f64,
    /// Neighbours whose actions are averaged (k).
    pub neighbours: usize,
    /// The library's features, [`LIBRARY_DIMENSIONS`] observation feature names.
    pub features: Vec<String>,
    /// Most expert states in the library; a larger data set is thinned evenly.
    pub library_size: usize,
    /// Watch and replace the acceleration alone, the generator keeping its
    /// steering (the library's yaw rate does not know where the lane is).
    pub keep_steering: bool,
    /// Also act, whatever the two policies say, where the time to collision
    /// with the leader (gap / closing speed) is below this many seconds
    /// (0: off): a trigger on danger rather than on disagreement.
    pub time_to_collision: f64,
}

impl Default for AvoidanceConfig {
    /// The threshold is the lowest that did not make a policy worse on the
    /// validation road (EXPERIMENTS.md, "Collision avoidance"): lower ones
    /// hand the wheel to the library so often that agents leave the road.
    fn default() -> Self {
        Self {
            threshold: 32.0,
            neighbours: 5,
            features: DEFAULT_LIBRARY_FEATURES.iter().map(|f| f.to_string()).collect(),
            library_size: 200_000,
            keep_steering: false,
            time_to_collision: 0.0,
        }
    }
}

/// Longest time-to-collision trigger, s: beyond it every following vehicle is "in danger".
const MAX_TIME_TO_COLLISION_S: f64 = 30.0;
/// Largest k: beyond it the average blurs states that differ.
const MAX_NEIGHBOURS: usize = 64;
/// Largest library (states × 8 features × 4 bytes: 320 MB).
const MAX_LIBRARY_SIZE: usize = 10_000_000;

impl AvoidanceConfig {
    /// The observation columns of the features; the error names the key.
    pub fn validate(&self) -> Result<[usize; LIBRARY_DIMENSIONS], String> {
        if !(self.threshold.is_finite() && self.threshold > 0.0) {
            return Err(format!("collision_avoidance.threshold = {}: must be a positive number", self.threshold));
        }
        if !(1..=MAX_NEIGHBOURS).contains(&self.neighbours) {
            return Err(format!(
                "collision_avoidance.neighbours = {}: must be in 1..={MAX_NEIGHBOURS}",
                self.neighbours
            ));
        }
        if !(self.neighbours..=MAX_LIBRARY_SIZE).contains(&self.library_size) {
            return Err(format!(
                "collision_avoidance.library_size = {}: must be in {}..={MAX_LIBRARY_SIZE} (at least the neighbours)",
                self.library_size, self.neighbours
            ));
        }
        if self.features.len() != LIBRARY_DIMENSIONS {
            return Err(format!(
                "collision_avoidance.features: names {} features, the library needs exactly {LIBRARY_DIMENSIONS} \
                 (default {DEFAULT_LIBRARY_FEATURES:?})",
                self.features.len()
            ));
        }
        let mut columns = [0; LIBRARY_DIMENSIONS];
        for (column, name) in columns.iter_mut().zip(&self.features) {
            *column = FEATURES.iter().position(|f| f.name == name).ok_or_else(|| {
                format!("collision_avoidance.features: {name:?} is not an observation feature (`cusgail data schema`)")
            })?;
        }
        if !(0.0..=MAX_TIME_TO_COLLISION_S).contains(&self.time_to_collision) {
            return Err(format!(
                "collision_avoidance.time_to_collision = {}: must be in 0..={MAX_TIME_TO_COLLISION_S} s (0: off)",
                self.time_to_collision
            ));
        }
        if (1..columns.len()).any(|i| columns[..i].contains(&columns[i])) {
            return Err("collision_avoidance.features: names a feature twice".into());
        }
        Ok(columns)
    }

    /// The settings a learner published with its weights.
    pub fn from_proto(settings: &pb::CollisionAvoidance) -> Self {
        Self {
            threshold: settings.threshold,
            neighbours: settings.neighbours as usize,
            features: settings.features.clone(),
            library_size: settings.library_size as usize,
            keep_steering: settings.keep_steering,
            time_to_collision: settings.time_to_collision,
        }
    }

    /// The settings to publish with the generator's weights, π_exp beside them.
    pub fn to_proto(&self, expert_policy: pb::PolicyWeights) -> pb::CollisionAvoidance {
        pb::CollisionAvoidance {
            expert_version: expert_policy.version,
            expert_policy: Some(Box::new(expert_policy)),
            threshold: self.threshold,
            neighbours: self.neighbours as u32,
            features: self.features.clone(),
            library_size: self.library_size as u64,
            keep_steering: self.keep_steering,
            time_to_collision: self.time_to_collision,
        }
    }
}

/// Expert states and their actions, indexed for k-nearest-neighbour search.
pub struct StateLibrary {
    columns: [usize; LIBRARY_DIMENSIONS],
    mean: [f32; LIBRARY_DIMENSIONS],
    scale: [f32; LIBRARY_DIMENSIONS],
    tree: ImmutableKdTree<f32, LIBRARY_DIMENSIONS>,
    /// (acceleration, yaw rate) of state i.
    actions: Vec<[f32; 2]>,
    /// The expert actions' standard deviation: the unit of action differences.
    action_scale: [f32; 2],
}

impl std::fmt::Debug for StateLibrary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StateLibrary").field("states", &self.actions.len()).field("columns", &self.columns).finish()
    }
}

/// Mean and standard deviation (1 where the values are constant).
fn moments(values: impl Iterator<Item = f32> + Clone) -> (f32, f32) {
    let n = values.clone().count().max(1) as f64;
    let mean = values.clone().map(f64::from).sum::<f64>() / n;
    let variance = values.map(|v| (f64::from(v) - mean).powi(2)).sum::<f64>() / n;
    (mean as f32, if variance > 0.0 { variance.sqrt() as f32 } else { 1.0 })
}

impl StateLibrary {
    /// A library of the expert samples in `chunks` (each observation's
    /// newest frame and its action), thinned evenly to at most
    /// `config.library_size` states.
    pub fn build(chunks: &[pb::TrajectoryChunk], config: &AvoidanceConfig) -> Result<Self, String> {
        let columns = config.validate()?;
        let total: usize = chunks.iter().map(|c| c.samples as usize).sum();
        if total < config.neighbours {
            return Err(format!(
                "collision_avoidance: {total} expert states are fewer than the {} neighbours to average",
                config.neighbours
            ));
        }
        let stride = total.div_ceil(config.library_size);
        let mut states = Vec::with_capacity(total / stride + 1);
        let mut actions = Vec::with_capacity(total / stride + 1);
        let mut index = 0usize;
        for chunk in chunks {
            let samples = chunk.samples as usize;
            if samples == 0 {
                continue;
            }
            let width = chunk.observation.len() / samples;
            if width < OBSERVATION_LEN || chunk.action.len() != 2 * samples {
                return Err(format!(
                    "collision_avoidance: an expert chunk has {} observation values and {} action values \
                     for {samples} samples",
                    chunk.observation.len(),
                    chunk.action.len()
                ));
            }
            for s in 0..samples {
                if index.is_multiple_of(stride) {
                    let newest = &chunk.observation[(s + 1) * width - OBSERVATION_LEN..(s + 1) * width];
                    states.push(columns.map(|c| newest[c]));
                    actions.push([chunk.action[2 * s], chunk.action[2 * s + 1]]);
                }
                index += 1;
            }
        }
        let mut mean = [0.0; LIBRARY_DIMENSIONS];
        let mut scale = [1.0; LIBRARY_DIMENSIONS];
        for j in 0..LIBRARY_DIMENSIONS {
            (mean[j], scale[j]) = moments(states.iter().map(|s| s[j]));
        }
        for state in &mut states {
            for j in 0..LIBRARY_DIMENSIONS {
                state[j] = (state[j] - mean[j]) / scale[j];
            }
        }
        if let Some(bad) = states.iter().flatten().find(|v| !v.is_finite()) {
            return Err(format!("collision_avoidance: an expert state has a non-finite feature ({bad})"));
        }
        let action_scale = [0, 1].map(|k| moments(actions.iter().map(|a| a[k])).1);
        let tree = ImmutableKdTree::new_from_slice(&states)
            .map_err(|e| format!("collision_avoidance: building the state library: {e:?}"))?;
        Ok(Self { columns, mean, scale, tree, actions, action_scale })
    }

    /// A library of the recorded expert samples of the data sets at `paths`
    /// (the training data, never evaluated data).
    pub fn load(paths: &[PathBuf], config: &AvoidanceConfig) -> Result<Self, String> {
        if paths.is_empty() {
            return Err("collision_avoidance: the state library needs the training data (expert MCAP files)".into());
        }
        let mut states = Vec::new();
        for path in paths {
            let data = cusgail_dataset::read(path).map_err(|e| e.to_string())?;
            // The library indexes the newest frame only.
            states.extend(
                cusgail_dataset::expert_samples(&data, &path.display().to_string(), 1).map_err(|e| e.to_string())?,
            );
        }
        Self::build(&states, config)
    }

    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// The inverse-distance-weighted mean action of the `k` library states
    /// nearest to `frame` (one observation frame); an exact match wins outright.
    pub fn expert_action(&self, frame: &[f32], k: NonZero<usize>) -> [f32; 2] {
        let query: [f32; LIBRARY_DIMENSIONS] =
            std::array::from_fn(|j| (frame[self.columns[j]] - self.mean[j]) / self.scale[j]);
        let nearest = self.tree.query(&query).nearest_n::<SquaredEuclidean<f32>>(k).execute();
        let (mut sum, mut weights) = ([0.0f32; 2], 0.0f32);
        for neighbour in &nearest {
            let action = self.actions[neighbour.item as usize];
            if neighbour.distance == 0.0 {
                return action;
            }
            let weight = 1.0 / neighbour.distance.sqrt();
            sum = [sum[0] + weight * action[0], sum[1] + weight * action[1]];
            weights += weight;
        }
        [sum[0] / weights, sum[1] / weights]
    }

    /// ‖(a − b) / σ_a‖₂: how far apart two actions are in units of the
    /// expert data's spread; with `acceleration_only`, |Δa₀| / σ₀.
    pub fn action_distance(&self, a: &[f32], b: &[f32], acceleration_only: bool) -> f32 {
        let d0 = (a[0] - b[0]) / self.action_scale[0];
        let d1 = if acceleration_only { 0.0 } else { (a[1] - b[1]) / self.action_scale[1] };
        (d0 * d0 + d1 * d1).sqrt()
    }
}

/// The column of the observation feature `name` (one the simulation always has).
fn column_of(name: &str) -> usize {
    FEATURES.iter().position(|f| f.name == name).expect("an observation feature")
}

/// π_exp and the library, applied to the generator's actions batch by batch.
pub struct CollisionAvoidance {
    expert: Policy,
    library: Arc<StateLibrary>,
    threshold: f32,
    neighbours: NonZero<usize>,
    keep_steering: bool,
    time_to_collision: f32,
    /// Observation columns of the gap to the leader and its relative speed.
    gap_column: usize,
    front_dv_column: usize,
    scratch: Scratch,
    output: PolicyOutput,
    expert_actions: Vec<f32>,
    log_probs: Vec<f32>,
}

impl std::fmt::Debug for CollisionAvoidance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CollisionAvoidance")
            .field("expert_version", &self.expert.version())
            .field("library", &self.library)
            .field("threshold", &self.threshold)
            .finish()
    }
}

impl CollisionAvoidance {
    /// `expert` is the BC policy; it must read observations as the
    /// generator does (the same frames per sample), which [`Self::apply`]
    /// checks on every batch.
    pub fn new(
        expert: Policy,
        library: impl Into<Arc<StateLibrary>>,
        config: &AvoidanceConfig,
    ) -> Result<Self, String> {
        let library = library.into();
        if config.validate()? != library.columns || library.len() > config.library_size {
            return Err("collision_avoidance: the state library was built with other features or a larger size".into());
        }
        if expert.action_dim() != 2 {
            return Err(format!("collision_avoidance: the expert policy has {} actions, not 2", expert.action_dim()));
        }
        Ok(Self {
            expert,
            library,
            threshold: config.threshold as f32,
            neighbours: NonZero::new(config.neighbours).expect("validated"),
            keep_steering: config.keep_steering,
            time_to_collision: config.time_to_collision as f32,
            gap_column: column_of("gap"),
            front_dv_column: column_of("front_dv"),
            scratch: Scratch::new(),
            output: PolicyOutput::default(),
            expert_actions: Vec::new(),
            log_probs: Vec::new(),
        })
    }

    /// The mechanism a learner published with its weights, over `library`
    /// (built from the same settings, [`AvoidanceConfig::from_proto`]).
    pub fn from_proto(settings: &pb::CollisionAvoidance, library: Arc<StateLibrary>) -> Result<Self, String> {
        Self::new(Self::expert_of(settings)?, library, &AvoidanceConfig::from_proto(settings))
    }

    /// The mechanism of `expert` with `config`, its library loaded from the
    /// expert data sets at `library` ([`StateLibrary::load`]).
    pub fn load(expert: Policy, library: &[PathBuf], config: &AvoidanceConfig) -> Result<Self, String> {
        Self::new(expert, StateLibrary::load(library, config)?, config)
    }

    /// π_exp as a learner published it with its weights.
    pub fn expert_of(settings: &pb::CollisionAvoidance) -> Result<Policy, String> {
        let weights = settings.expert_policy.as_deref().ok_or("collision_avoidance: the expert policy is missing")?;
        Policy::from_weights(weights).map_err(|e| format!("collision_avoidance: the expert policy: {e}"))
    }

    /// States in the library.
    pub fn library_states(&self) -> usize {
        self.library.len()
    }

    /// π_exp's version: one per experiment.
    pub fn expert_version(&self) -> u64 {
        self.expert.version()
    }

    /// π_exp must read observations as the driven policy does.
    pub fn expect_frames(&self, history_frames: usize) -> Result<(), String> {
        let frames = self.expert.architecture().frames as usize;
        if frames != history_frames {
            return Err(format!(
                "collision_avoidance: the expert policy reads {frames} history frames, the driven policy \
                 {history_frames}: train π_exp on expert data with as many history frames ([expert] history_frames)"
            ));
        }
        Ok(())
    }

    /// Compares the generator's mean actions `generated` (B × 2, for the
    /// batch `input`) with π_exp's; where they differ by more than the
    /// threshold, replaces the executed `actions` (B × 2: the means in
    /// evaluation, sampled ones in training, whose exploration noise is no
    /// sign of an unfamiliar state) with the library's and marks the sample
    /// in `triggered` (resized to B). Returns how many it replaced.
    pub fn apply(
        &mut self,
        input: PolicyInput<'_>,
        generated: &[f32],
        actions: &mut [f32],
        triggered: &mut Vec<bool>,
    ) -> Result<usize, PolicyError> {
        let batch = input.styles.len();
        self.expert.forward(input, &mut self.scratch, &mut self.output)?;
        self.expert_actions.resize(2 * batch, 0.0);
        self.log_probs.resize(batch, 0.0);
        deterministic(&self.output, &mut self.expert_actions, &mut self.log_probs)?;
        triggered.clear();
        triggered.resize(batch, false);
        let width = input.observations.len() / batch.max(1);
        let mut replaced = 0;
        for b in 0..batch {
            let (generated, expert) = (&generated[2 * b..2 * b + 2], &self.expert_actions[2 * b..2 * b + 2]);
            let newest = &input.observations[(b + 1) * width - OBSERVATION_LEN..(b + 1) * width];
            // Closing on the leader (its speed minus ours < 0) faster than the gap allows.
            let (gap, front_dv) = (newest[self.gap_column], newest[self.front_dv_column]);
            let in_danger = self.time_to_collision > 0.0 && front_dv < 0.0 && gap < -front_dv * self.time_to_collision;
            if in_danger || self.library.action_distance(generated, expert, self.keep_steering) > self.threshold {
                let [acceleration, yaw_rate] = self.library.expert_action(newest, self.neighbours);
                actions[2 * b] = acceleration;
                if !self.keep_steering {
                    actions[2 * b + 1] = yaw_rate;
                }
                triggered[b] = true;
                replaced += 1;
            }
        }
        Ok(replaced)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn column(name: &str) -> usize {
        FEATURES.iter().position(|f| f.name == name).unwrap()
    }

    /// Expert states at speeds 0..n m/s, each braking as hard as it is fast / 10.
    fn chunk(n: usize) -> pb::TrajectoryChunk {
        let mut chunk = pb::TrajectoryChunk { samples: n as u32, ..Default::default() };
        for i in 0..n {
            let mut frame = vec![0.0f32; OBSERVATION_LEN];
            frame[column("speed")] = i as f32;
            frame[column("gap")] = 50.0;
            chunk.observation.extend(frame);
            chunk.action.extend([-(i as f32) / 10.0, 0.0]);
        }
        chunk
    }

    /// π_exp (a random policy) and a mechanism of `config` with that same
    /// policy as its expert, over the library of [`chunk`]`(100)`.
    fn expert_and_mechanism(config: AvoidanceConfig) -> (Policy, CollisionAvoidance) {
        let library = StateLibrary::build(&[chunk(100)], &AvoidanceConfig::default()).unwrap();
        let mechanism = CollisionAvoidance::new(crate::testing::random_policy(2, 0.3, 1), library, &config).unwrap();
        (crate::testing::random_policy(2, 0.3, 1), mechanism)
    }

    #[test]
    fn the_nearest_states_give_the_action_weighted_by_closeness() {
        let library = StateLibrary::build(&[chunk(100)], &AvoidanceConfig::default()).unwrap();
        assert_eq!(library.len(), 100);
        let mut frame = vec![0.0f32; OBSERVATION_LEN];
        frame[column("speed")] = 42.0;
        frame[column("gap")] = 50.0;
        // An exact match takes that state's action.
        assert_eq!(library.expert_action(&frame, NonZero::new(5).unwrap()), [-4.2, 0.0]);
        // Between 42 and 43, nearer 42: the mean of the two leans to 42's action.
        frame[column("speed")] = 42.25;
        let [a, _] = library.expert_action(&frame, NonZero::new(2).unwrap());
        assert!(a < -4.2 && a > -4.25, "{a}");
        // Thinned to a tenth, evenly.
        let config = AvoidanceConfig { library_size: 10, ..Default::default() };
        assert_eq!(StateLibrary::build(&[chunk(100)], &config).unwrap().len(), 10);
    }

    #[test]
    fn only_actions_that_stray_from_the_expert_policy_are_replaced() {
        let (expert, mut mechanism) = expert_and_mechanism(AvoidanceConfig { threshold: 2.0, ..Default::default() });
        // Two samples closing fast on a leader 3 m ahead at 30 m/s, two frames each.
        let mut frame = vec![0.0f32; OBSERVATION_LEN];
        frame[column("speed")] = 30.0;
        frame[column("gap")] = 3.0;
        let observations: Vec<f32> = std::iter::repeat_n(frame.clone(), 4).flatten().collect();
        let input = PolicyInput { observations: &observations, styles: &[1, 2], latents: &[], commands: &[0, 0] };
        let mut output = PolicyOutput::default();
        expert.forward(input, &mut Scratch::new(), &mut output).unwrap();
        // The first drives as π_exp would; the second accelerates hard into the leader.
        let mut actions = output.mean.clone();
        actions[2] += 8.0;
        let mut triggered = Vec::new();
        let generated = actions.clone();
        assert_eq!(mechanism.apply(input, &generated, &mut actions, &mut triggered).unwrap(), 1);
        assert_eq!(triggered, [false, true]);
        assert_eq!(actions[..2], output.mean[..2]);
        // The library states nearest 30 m/s (28..32) brake at about −3 m/s².
        assert!(actions[2] < -2.5 && actions[2] > -3.5, "{actions:?}");
        // A generator that agrees with π_exp everywhere is never overridden.
        let mut agreeing = output.mean.clone();
        assert_eq!(mechanism.apply(input, &output.mean, &mut agreeing, &mut triggered).unwrap(), 0);
    }

    #[test]
    fn keeping_the_steering_watches_and_replaces_the_acceleration_alone() {
        let (expert, mut mechanism) =
            expert_and_mechanism(AvoidanceConfig { threshold: 2.0, keep_steering: true, ..Default::default() });
        let mut frame = vec![0.0f32; OBSERVATION_LEN];
        frame[column("speed")] = 30.0;
        frame[column("gap")] = 3.0;
        let observations: Vec<f32> = std::iter::repeat_n(frame, 4).flatten().collect();
        let input = PolicyInput { observations: &observations, styles: &[1, 2], latents: &[], commands: &[0, 0] };
        let mut output = PolicyOutput::default();
        expert.forward(input, &mut Scratch::new(), &mut output).unwrap();
        // The first steers far from π_exp (not watched); the second accelerates into the leader.
        let mut actions = output.mean.clone();
        actions[1] += 5.0;
        actions[2] += 8.0;
        let (generated, mut triggered) = (actions.clone(), Vec::new());
        assert_eq!(mechanism.apply(input, &generated, &mut actions, &mut triggered).unwrap(), 1);
        assert_eq!(triggered, [false, true]);
        assert_eq!(actions[..2], generated[..2]);
        assert!(actions[2] < -2.5 && actions[2] > -3.5, "the library brakes: {actions:?}");
        assert_eq!(actions[3], generated[3], "the generator keeps steering");
    }

    #[test]
    fn a_time_to_collision_trigger_acts_in_danger_even_where_the_policies_agree() {
        let (expert, mut mechanism) =
            expert_and_mechanism(AvoidanceConfig { time_to_collision: 2.0, ..Default::default() });
        // Both 3 m behind a leader: the first closes at 5 m/s (0.6 s to
        // collision), the second at 1 m/s (3 s), and a third falls back.
        let frame = |front_dv: f32| {
            let mut frame = vec![0.0f32; OBSERVATION_LEN];
            frame[column("speed")] = 30.0;
            frame[column("gap")] = 3.0;
            frame[column("front_dv")] = front_dv;
            std::iter::repeat_n(frame, 2).flatten().collect::<Vec<f32>>()
        };
        let observations: Vec<f32> = [frame(-5.0), frame(-1.0), frame(2.0)].concat();
        let input = PolicyInput { observations: &observations, styles: &[1, 1, 1], latents: &[], commands: &[0, 0, 0] };
        let mut output = PolicyOutput::default();
        expert.forward(input, &mut Scratch::new(), &mut output).unwrap();
        let (mut actions, mut triggered) = (output.mean.clone(), Vec::new());
        assert_eq!(mechanism.apply(input, &output.mean, &mut actions, &mut triggered).unwrap(), 1);
        assert_eq!(triggered, [true, false, false], "the generator agrees with π_exp: only danger acts");
        assert!(actions[0] < -2.5, "the library's experts at 30 m/s brake: {actions:?}");
        let e = AvoidanceConfig { time_to_collision: -1.0, ..Default::default() }.validate().unwrap_err();
        assert!(e.contains("collision_avoidance.time_to_collision"), "{e}");
    }

    #[test]
    fn bad_settings_are_refused_naming_the_key() {
        let refuse = |config: AvoidanceConfig, key: &str| {
            let e = config.validate().unwrap_err();
            assert!(e.contains(key), "{e}");
        };
        refuse(AvoidanceConfig { threshold: 0.0, ..Default::default() }, "collision_avoidance.threshold");
        refuse(AvoidanceConfig { neighbours: 0, ..Default::default() }, "collision_avoidance.neighbours");
        refuse(AvoidanceConfig { library_size: 2, ..Default::default() }, "collision_avoidance.library_size");
        let mut features = AvoidanceConfig::default().features;
        features[3] = "shoe_size".into();
        refuse(AvoidanceConfig { features: features.clone(), ..Default::default() }, "shoe_size");
        features[3] = "speed".into();
        refuse(AvoidanceConfig { features, ..Default::default() }, "twice");
        refuse(AvoidanceConfig { features: vec!["speed".into()], ..Default::default() }, "exactly 8");
        let e = StateLibrary::build(&[chunk(3)], &AvoidanceConfig::default()).unwrap_err();
        assert!(e.contains("fewer than the 5 neighbours"), "{e}");
    }
}
