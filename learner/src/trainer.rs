//! Everything the learner trains and must keep: the networks on their
//! devices with their optimisers, the observation normaliser, the minibatch
//! shuffler and the counters. Algorithms drive it through the epoch methods;
//! it exports weights for the actors and saves and restores checkpoints
//! ([`crate::checkpoint`]) that resume bit-identically on CPU.

use std::path::{Path, PathBuf};

use cusgail_proto::cusgail::v1::{ObservationFeature, ObservationSchema, PolicyWeights};
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::bc::{BcConfig, BcStats, ExpertBatch, bc_epoch};
use crate::checkpoint::{self, CheckpointError};
use crate::discriminator::{
    DiscriminatorConfig, DiscriminatorKind, DiscriminatorStats, PairBatch, discriminator_check, discriminator_epoch,
};
use crate::export::policy_weights;
use crate::nets::{ActorCritic, Discriminator, GaussianPolicy, NetworkConfig, ObservationShape, Posterior};
use crate::normalizer::{Normalizer, NormalizerTensors, RewardScale};
use crate::overlap::{UpdateSchedule, run_beside};
use crate::parallel::Replicated;
use crate::posterior::{LatentBatch, PosteriorStats, posterior_epoch};
use crate::ppo::{PpoConfig, PpoStats, RolloutBatch, ppo_epoch};
use crate::shuffle::Shuffler;

/// The training hyper-parameters of every network.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainerConfig {
    pub network: NetworkConfig,
    pub ppo: PpoConfig,
    pub discriminator: DiscriminatorConfig,
    pub bc: BcConfig,
    pub discriminator_kind: Option<DiscriminatorKind>,
    pub seed: u64,
}

impl TrainerConfig {
    pub fn validate(&self) -> Result<(), String> {
        self.network.validate()?;
        self.ppo.validate()?;
        self.discriminator.validate()?;
        self.bc.validate()
    }
}

/// Progress that checkpoints carry and resume from.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    pub iteration: u64,
    pub policy_version: u64,
    pub env_steps: u64,
    pub curriculum_stage: usize,
    /// CIL: samples the policy has been trained on, per branch (empty for
    /// one branch).
    #[serde(default)]
    pub branch_samples: Vec<u64>,
    /// Iterations π_exp (the BC net) has trained for the collision-avoidance
    /// mechanism, before the generator's first.
    #[serde(default)]
    pub expert_policy_iterations: u64,
}

pub struct Trainer {
    pub config: TrainerConfig,
    /// The observation layout trained on (replay's stream header), and its shape.
    schema: ObservationSchema,
    pub shape: ObservationShape,
    pub counters: Counters,
    normalizer: Normalizer,
    normalizer_tensors: NormalizerTensors,
    actor_critic: Replicated<ActorCritic>,
    discriminator: Replicated<Discriminator>,
    bc: Replicated<GaussianPolicy>,
    posterior: Option<Replicated<Posterior>>,
    shuffler: Shuffler,
    /// Reward normalisation's moments (unused unless `[reward] normalize`).
    pub reward_scale: RewardScale,
}

/// What a checkpoint's `state.json` holds beside the tensors.
#[derive(Serialize, Deserialize)]
struct SavedState {
    config: TrainerConfig,
    schema: SavedSchema,
    counters: Counters,
    normalizer: Normalizer,
    shuffler: u64,
    adam_steps: Vec<(String, u64)>,
    #[serde(default)]
    reward_scale: RewardScale,
}

/// `ObservationSchema` in `state.json`.
#[derive(Serialize, Deserialize)]
struct SavedSchema {
    /// (name, unit, group) per feature.
    features: Vec<(String, String, String)>,
    history_frames: u32,
    hash: u64,
}

impl From<&ObservationSchema> for SavedSchema {
    fn from(s: &ObservationSchema) -> Self {
        Self {
            features: s.features.iter().map(|f| (f.name.clone(), f.unit.clone(), f.group.clone())).collect(),
            history_frames: s.history_frames,
            hash: s.hash,
        }
    }
}

impl From<SavedSchema> for ObservationSchema {
    fn from(s: SavedSchema) -> Self {
        Self {
            features: s
                .features
                .into_iter()
                .map(|(name, unit, group)| ObservationFeature { name, unit, group })
                .collect(),
            history_frames: s.history_frames,
            hash: s.hash,
        }
    }
}

/// What one [`Trainer::adversarial_update`] did: each network's last epoch.
#[derive(Debug, Default)]
pub struct AdversarialUpdate {
    pub ppo: PpoStats,
    pub ppo_epochs: usize,
    pub discriminator: DiscriminatorStats,
    /// No discriminator epoch ran: it already told the pairs apart better
    /// than `discriminator.max_accuracy`.
    pub discriminator_skipped: bool,
    /// InfoGAIL's posterior, where the update had latent pairs.
    pub posterior: Option<PosteriorStats>,
}

/// PPO's epochs over one batch, stopped for good once an epoch's mean
/// approximate KL passes `ppo.target_kl` (when above 0).
#[derive(Default)]
struct PpoEpochs {
    stats: PpoStats,
    done: usize,
    stopped: bool,
}

impl PpoEpochs {
    /// Epochs until `done` reaches `until` (or the KL stops them).
    fn run(
        &mut self,
        until: usize,
        actor_critic: &mut Replicated<ActorCritic>,
        batch: &RolloutBatch,
        config: &PpoConfig,
        shuffler: &mut Shuffler,
    ) {
        while self.done < until && !self.stopped {
            self.stats = ppo_epoch(actor_critic, batch, config, shuffler);
            self.done += 1;
            self.stopped = config.target_kl > 0.0 && self.stats.approx_kl > config.target_kl;
        }
    }
}

impl Trainer {
    /// Builds every network for observations laid out as `schema`, on
    /// `devices` (the first is the master), initialised from `config.seed`.
    pub fn new(config: TrainerConfig, schema: ObservationSchema, devices: &[Device]) -> Self {
        let shape =
            ObservationShape { frames: schema.history_frames.max(1) as i64, frame_len: schema.features.len() as i64 };
        tch::manual_seed(config.seed as i64);
        let network = &config.network;
        let actor_critic = Replicated::new(devices, config.ppo.adam, |root| ActorCritic::new(root, shape, network));
        let classes = config.discriminator_kind.unwrap_or(DiscriminatorKind::Binary).classes();
        let discriminator = Replicated::new(devices, config.discriminator.adam, |root| {
            Discriminator::new(&(root / "discriminator"), shape, network, classes)
        });
        let bc_network = config.bc.network(network);
        let bc = Replicated::new(devices, config.bc.adam, |root| {
            GaussianPolicy::new(&(root / "policy"), shape, &bc_network)
        });
        let posterior = (network.latent_codes > 0).then(|| {
            Replicated::new(devices, config.discriminator.adam, |root| {
                Posterior::new(&(root / "posterior"), shape, network)
            })
        });
        let normalizer = Normalizer::new(shape.len() as usize);
        let normalizer_tensors = normalizer.tensors(devices[0]);
        Self {
            shuffler: Shuffler::new(config.seed ^ 0x5eed),
            config,
            schema,
            shape,
            counters: Counters::default(),
            normalizer,
            normalizer_tensors,
            actor_critic,
            discriminator,
            bc,
            posterior,
            reward_scale: RewardScale::default(),
        }
    }

    pub fn device(&self) -> Device {
        self.actor_critic.devices()[0]
    }

    pub fn actor_critic(&self) -> &ActorCritic {
        self.actor_critic.model()
    }

    pub fn discriminator(&self) -> &Discriminator {
        self.discriminator.model()
    }

    pub fn bc_policy(&self) -> &GaussianPolicy {
        self.bc.model()
    }

    pub fn normalizer(&self) -> &Normalizer {
        &self.normalizer
    }

    /// Folds raw observations (row-major, [`ObservationShape::len`] per row)
    /// into the normaliser.
    pub fn update_normalizer(&mut self, observations: &[f32]) {
        self.normalizer.update(observations);
        self.normalizer_tensors = self.normalizer.tensors(self.device());
    }

    /// Raw observations → normalised [N, L] on the master device.
    pub fn normalize(&self, observations: &[f32]) -> Tensor {
        let rows = (observations.len() / self.shape.len() as usize) as i64;
        self.normalize_tensor(&Tensor::from_slice(observations).view([rows, self.shape.len()]))
    }

    /// Raw observations [N, L] → normalised, on the master device.
    pub fn normalize_tensor(&self, observations: &Tensor) -> Tensor {
        self.normalizer_tensors.apply(&observations.to_device(self.device()))
    }

    /// How [`Self::adversarial_update`] shares this thread's intra-op threads.
    pub fn update_schedule(&self) -> UpdateSchedule {
        UpdateSchedule::for_config(&self.config, self.shape, self.device(), tch::get_num_threads())
    }

    /// The networks' update of one adversarial iteration: `ppo.epochs` PPO
    /// epochs on the generator (fewer once an epoch passes `target_kl`),
    /// `discriminator.epochs` on the pairs (none when, before them, it tells
    /// them apart better than `max_accuracy`) and as many of InfoGAIL's
    /// posterior on `latent`, in `schedule`'s order. The discriminator and
    /// posterior draw from a stream forked off the shuffler, so either
    /// schedule draws the same numbers.
    pub fn adversarial_update(
        &mut self,
        generator: &RolloutBatch,
        pairs: PairBatch,
        latent: Option<LatentBatch>,
        schedule: UpdateSchedule,
    ) -> AdversarialUpdate {
        let Self { actor_critic, discriminator, posterior, shuffler, config, .. } = self;
        let config = &*config;
        let mut discriminator_shuffler = shuffler.fork();
        let adversary = move || {
            let d = &config.discriminator;
            let (mut stats, mut skipped) = (DiscriminatorStats::default(), false);
            if d.max_accuracy < 1.0 {
                stats = discriminator_check(discriminator.model(), &pairs, d);
                skipped = stats.accuracy > d.max_accuracy;
            }
            if !skipped {
                for _ in 0..d.epochs {
                    stats = discriminator_epoch(discriminator, &pairs, d, &mut discriminator_shuffler);
                }
            }
            let posterior = latent.zip(posterior.as_mut()).and_then(|(latent, posterior)| {
                (0..d.epochs)
                    .map(|_| posterior_epoch(posterior, &latent, d.minibatch, &mut discriminator_shuffler))
                    .last()
            });
            (stats, skipped, posterior)
        };
        let mut ppo = PpoEpochs::default();
        let ppo_config = &config.ppo;
        let (discriminator, discriminator_skipped, posterior) = match schedule {
            UpdateSchedule::Sequential => {
                ppo.run(ppo_config.epochs, actor_critic, generator, ppo_config, shuffler);
                adversary()
            }
            UpdateSchedule::Overlapped { ppo_epochs } => {
                let (adversary, ()) = run_beside(tch::get_num_threads(), adversary, || {
                    ppo.run(ppo_epochs, actor_critic, generator, ppo_config, shuffler)
                });
                ppo.run(ppo_config.epochs, actor_critic, generator, ppo_config, shuffler);
                adversary
            }
        };
        AdversarialUpdate { ppo: ppo.stats, ppo_epochs: ppo.done, discriminator, discriminator_skipped, posterior }
    }

    pub fn ppo_epoch(&mut self, batch: &RolloutBatch) -> PpoStats {
        ppo_epoch(&mut self.actor_critic, batch, &self.config.ppo, &mut self.shuffler)
    }

    /// InfoGAIL's posterior, when the policy has latent codes.
    pub fn posterior(&self) -> Option<&Posterior> {
        self.posterior.as_ref().map(Replicated::model)
    }

    pub fn discriminator_epoch(&mut self, batch: &PairBatch) -> DiscriminatorStats {
        discriminator_epoch(&mut self.discriminator, batch, &self.config.discriminator, &mut self.shuffler)
    }

    /// BC on the BC policy.
    pub fn bc_epoch(&mut self, batch: &ExpertBatch) -> BcStats {
        bc_epoch(&mut self.bc, |policy| policy, batch, &self.config.bc, &mut self.shuffler)
    }

    /// BC on the generator: adversarial training then starts from the BC
    /// solution instead of a random policy.
    pub fn warm_start_epoch(&mut self, batch: &ExpertBatch) -> BcStats {
        bc_epoch(&mut self.actor_critic, |ac| &ac.policy, batch, &self.config.bc, &mut self.shuffler)
    }

    pub fn schema(&self) -> &ObservationSchema {
        &self.schema
    }

    /// The generator's weights for the actors.
    pub fn policy_weights(&self, version: u64) -> PolicyWeights {
        self.weights_of(self.actor_critic.variables(), &self.config.network, version)
    }

    /// The BC policy's weights (the BC baseline, or π_exp).
    pub fn bc_weights(&self, version: u64) -> PolicyWeights {
        self.weights_of(self.bc.variables(), &self.config.bc.network(&self.config.network), version)
    }

    fn weights_of(
        &self,
        variables: &std::collections::BTreeMap<String, Tensor>,
        network: &NetworkConfig,
        version: u64,
    ) -> PolicyWeights {
        let prefix = ActorCritic::POLICY_PREFIX;
        let mut weights =
            policy_weights(version, variables, prefix, &self.normalizer, self.shape, network, &self.schema);
        weights.branch_samples = self.counters.branch_samples.clone();
        weights
    }

    /// Counts samples of the CIL `commands` that a policy update trains on
    /// (nothing for a policy of one branch).
    pub fn count_branch_samples(&mut self, commands: &[u32]) {
        let branches = self.config.network.branches() as usize;
        if branches == 1 {
            return;
        }
        self.counters.branch_samples.resize(branches, 0);
        for &command in commands {
            if let Some(count) = self.counters.branch_samples.get_mut(command as usize) {
                *count += 1;
            }
        }
    }

    /// Writes a checkpoint under `dir` (atomically) and returns its path.
    pub fn save(&self, dir: &Path) -> Result<PathBuf, CheckpointError> {
        let mut tensors = self.actor_critic.state("actor_critic.");
        tensors.extend(self.discriminator.state("discriminator."));
        tensors.extend(self.bc.state("bc."));
        let mut adam_steps = vec![
            ("actor_critic".to_string(), self.actor_critic.optimiser().steps()),
            ("discriminator".to_string(), self.discriminator.optimiser().steps()),
            ("bc".to_string(), self.bc.optimiser().steps()),
        ];
        if let Some(posterior) = &self.posterior {
            tensors.extend(posterior.state("posterior."));
            adam_steps.push(("posterior".to_string(), posterior.optimiser().steps()));
        }
        let state = SavedState {
            config: self.config.clone(),
            schema: SavedSchema::from(&self.schema),
            counters: self.counters.clone(),
            normalizer: self.normalizer.clone(),
            shuffler: self.shuffler.state,
            adam_steps,
            reward_scale: self.reward_scale.clone(),
        };
        checkpoint::write(
            dir,
            self.counters.iteration,
            &tensors,
            &serde_json::to_vec_pretty(&state).expect("serialisable"),
        )
    }

    /// Restores the newest good checkpoint under `dir` onto `devices`;
    /// `None` when there is none.
    pub fn resume(dir: &Path, devices: &[Device]) -> Result<Option<(Self, PathBuf)>, CheckpointError> {
        let Some(found) = checkpoint::read_latest(dir)? else { return Ok(None) };
        let state: SavedState = serde_json::from_slice(&found.state)
            .map_err(|e| CheckpointError::Corrupt { path: found.path.clone(), reason: format!("state.json: {e}") })?;
        let mut trainer = Self::new(state.config, state.schema.into(), devices);
        let steps = |name: &str| state.adam_steps.iter().find(|(n, _)| n == name).map_or(0, |(_, s)| *s);
        let corrupt = |reason: String| CheckpointError::Corrupt { path: found.path.clone(), reason };
        trainer.actor_critic.load_state("actor_critic.", steps("actor_critic"), &found.tensors).map_err(corrupt)?;
        trainer.discriminator.load_state("discriminator.", steps("discriminator"), &found.tensors).map_err(corrupt)?;
        trainer.bc.load_state("bc.", steps("bc"), &found.tensors).map_err(corrupt)?;
        if let Some(posterior) = &mut trainer.posterior {
            posterior.load_state("posterior.", steps("posterior"), &found.tensors).map_err(corrupt)?;
        }
        trainer.counters = state.counters;
        trainer.normalizer = state.normalizer;
        trainer.normalizer_tensors = trainer.normalizer.tensors(trainer.device());
        trainer.shuffler = Shuffler::new(state.shuffler);
        trainer.reward_scale = state.reward_scale;
        Ok(Some((trainer, found.path)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::discriminator::DiscriminatorKind;
    use tch::Kind;

    const SHAPE: ObservationShape = ObservationShape { frames: 2, frame_len: 4 };

    fn schema() -> ObservationSchema {
        crate::export::numbered_schema(SHAPE)
    }

    fn small_config() -> TrainerConfig {
        let mut config = TrainerConfig {
            network: NetworkConfig {
                hidden: vec![32, 32],
                value_hidden: vec![32],
                discriminator_hidden: vec![32],
                gru_hidden: 8,
                cil: true,
                style_conditioning: true,
                ..Default::default()
            },
            discriminator_kind: Some(DiscriminatorKind::DriverClasses),
            seed: 9,
            ..Default::default()
        };
        config.ppo.minibatch = 16;
        config.discriminator.minibatch = 16;
        config.bc.minibatch = 16;
        config
    }

    /// A deterministic synthetic expert: the action is a smooth function of
    /// the observation (what BC should learn), observations are normal.
    struct Synthetic {
        observation: Vec<f32>,
        action: Vec<f32>,
        n: i64,
    }

    fn synthetic(n: i64, seed: i64) -> Synthetic {
        tch::manual_seed(seed);
        let obs = Tensor::randn([n, SHAPE.len()], tch::kind::FLOAT_CPU);
        let accel = (obs.select(1, 0) - obs.select(1, 5) * 0.5).tanh() * 2.0;
        let yaw = obs.select(1, 2).tanh() * 0.3;
        let action = Tensor::stack(&[accel, yaw], 1);
        Synthetic {
            observation: Vec::try_from(&obs.flatten(0, -1)).unwrap(),
            action: Vec::try_from(&action.flatten(0, -1)).unwrap(),
            n,
        }
    }

    fn ids(values: &[i64]) -> Tensor {
        Tensor::from_slice(values)
    }

    fn expert_batch(trainer: &Trainer, data: &Synthetic) -> ExpertBatch {
        let n = data.n as usize;
        ExpertBatch {
            observation: trainer.normalize(&data.observation),
            action: Tensor::from_slice(&data.action).view([data.n, 2]),
            style: ids(&(0..n).map(|i| 1 + (i % 3) as i64).collect::<Vec<_>>()),
            latent: Tensor::zeros([data.n], (Kind::Int64, Device::Cpu)),
            command: ids(&(0..n).map(|i| (i % 5) as i64).collect::<Vec<_>>()),
        }
    }

    /// Generated pairs from a uniformly random policy over the action box.
    fn random_pairs(trainer: &Trainer, data: &Synthetic, expert: &ExpertBatch) -> PairBatch {
        let low = Tensor::from_slice(&trainer.config.network.action_low);
        let high = Tensor::from_slice(&trainer.config.network.action_high);
        let random = Tensor::rand([data.n, 2], tch::kind::FLOAT_CPU) * (&high - &low) + &low;
        PairBatch {
            expert_observation: expert.observation.shallow_clone(),
            expert_action: expert.action.shallow_clone(),
            expert_style: expert.style.shallow_clone(),
            generated_observation: expert.observation.flip([0]),
            generated_action: random,
        }
    }

    fn rollout(expert: &ExpertBatch) -> RolloutBatch {
        let n = expert.observation.size()[0];
        RolloutBatch {
            observation: expert.observation.shallow_clone(),
            action: &expert.action + 0.1,
            old_log_prob: Tensor::full([n], -1.0, tch::kind::FLOAT_CPU),
            advantage: Tensor::randn([n], tch::kind::FLOAT_CPU),
            returns: Tensor::randn([n], tch::kind::FLOAT_CPU),
            policy_mask: Tensor::ones([n], tch::kind::FLOAT_CPU),
            style: expert.style.shallow_clone(),
            latent: expert.latent.shallow_clone(),
            command: expert.command.shallow_clone(),
        }
    }

    #[test]
    fn bc_reduces_action_error_by_a_large_factor() {
        let data = synthetic(1024, 1);
        let mut config = small_config();
        config.network.gru_hidden = 0;
        config.bc.minibatch = 64;
        let mut trainer = Trainer::new(config, schema(), &[Device::Cpu]);
        trainer.update_normalizer(&data.observation);
        let batch = expert_batch(&trainer, &data);
        let start = crate::bc::action_rmse(trainer.bc_policy(), &batch);
        let mut last = trainer.bc_epoch(&batch);
        for _ in 0..60 {
            last = trainer.bc_epoch(&batch);
        }
        assert!(last.action_rmse * 5.0 < start, "action RMSE {start:.4} → {:.4}", last.action_rmse);
    }

    #[test]
    fn the_bc_net_takes_its_own_hidden_layers_into_its_weights() {
        let mut config = small_config();
        config.bc.hidden = vec![8, 4];
        let trainer = Trainer::new(config.clone(), schema(), &[Device::Cpu]);
        let bc = trainer.bc_weights(1);
        assert_eq!(bc.architecture.as_ref().unwrap().hidden, [8, 4]);
        assert_ne!(trainer.policy_weights(1).architecture.unwrap().hidden, [8, 4]);
        cusgail_policy::Policy::from_weights(&bc).expect("the actors' forward pass reads it");
        config.bc.hidden = vec![0];
        assert!(config.validate().unwrap_err().contains("bc.hidden"));
    }

    #[test]
    fn discriminator_separates_expert_from_a_random_policy() {
        let data = synthetic(512, 2);
        let mut config = small_config();
        config.discriminator_kind = Some(DiscriminatorKind::Binary);
        config.discriminator.adam.learning_rate = 3e-3;
        config.network.discriminator_hidden = vec![64, 64];
        let mut trainer = Trainer::new(config, schema(), &[Device::Cpu]);
        trainer.update_normalizer(&data.observation);
        let expert = expert_batch(&trainer, &data);
        let pairs = random_pairs(&trainer, &data, &expert);
        let settings = trainer.config.discriminator.clone();
        let before = crate::discriminator::discriminator_check(trainer.discriminator(), &pairs, &settings);
        let accuracy: Vec<f64> = (0..30).map(|_| trainer.discriminator_epoch(&pairs).accuracy).collect();
        let (first, last) = (accuracy[0], accuracy[accuracy.len() - 1]);
        assert!(first < 0.75 && last > 0.9, "accuracy by epoch: {accuracy:.3?}");
        assert!(accuracy[10..].iter().sum::<f64>() / 20.0 > accuracy[..10].iter().sum::<f64>() / 10.0);
        // The update schedule's test sees the same: chance before, ahead after
        // (so `max_accuracy = 0.9` would now skip its steps), and changes nothing.
        let after = crate::discriminator::discriminator_check(trainer.discriminator(), &pairs, &settings);
        assert!(before.accuracy < 0.75 && after.accuracy > 0.9, "{before:?} → {after:?}");
        let again = crate::discriminator::discriminator_check(trainer.discriminator(), &pairs, &settings);
        assert_eq!((again.loss, again.minibatches, again.pairs), (after.loss, 0, 512));
    }

    /// Mean ‖∇ logit D‖ at the midpoints of the expert and generated inputs.
    fn discriminator_slope(trainer: &Trainer, pairs: &PairBatch) -> f64 {
        let d = trainer.discriminator();
        let expert = d.input(&pairs.expert_observation, &pairs.expert_action);
        let generated = d.input(&pairs.generated_observation, &pairs.generated_action);
        let middle = ((expert + generated) / 2.0).set_requires_grad(true);
        let gradient = Tensor::run_backward(&[d.logits(&middle).sum(Kind::Float)], &[&middle], false, false).remove(0);
        gradient.square().sum_dim_intlist(1, false, Kind::Float).sqrt().mean(Kind::Float).double_value(&[])
    }

    #[test]
    fn the_gradient_penalty_holds_the_discriminators_slope_near_one() {
        let data = synthetic(512, 2);
        let slope_after_training = |gradient_penalty: f64| {
            let mut config = small_config();
            config.discriminator_kind = Some(DiscriminatorKind::Binary);
            config.discriminator.adam.learning_rate = 3e-3;
            config.discriminator.gradient_penalty = gradient_penalty;
            let mut trainer = Trainer::new(config, schema(), &[Device::Cpu]);
            trainer.update_normalizer(&data.observation);
            let expert = expert_batch(&trainer, &data);
            let pairs = random_pairs(&trainer, &data, &expert);
            let stats: Vec<_> = (0..30).map(|_| trainer.discriminator_epoch(&pairs)).collect();
            let last = stats.last().unwrap();
            (discriminator_slope(&trainer, &pairs), last.gradient_penalty, last.accuracy)
        };
        let (free, free_penalty, _) = slope_after_training(0.0);
        let (held, penalty, accuracy) = slope_after_training(10.0);
        assert_eq!(free_penalty, 0.0);
        assert!(penalty > 0.0 && penalty.is_finite(), "the penalty is reported: {penalty}");
        assert!(free > held + 0.5 && (held - 1.0).abs() < 0.25, "slope {free:.2} without, {held:.2} with the penalty");
        // Slower than without (above 0.9 by now), but it learns.
        assert!(accuracy > 0.6, "it still tells the pairs apart: {accuracy:.3}");
    }

    fn train(trainer: &mut Trainer, data: &Synthetic, iterations: usize) {
        for _ in 0..iterations {
            trainer.update_normalizer(&data.observation[..(SHAPE.len() as usize * 64)]);
            let expert = expert_batch(trainer, data);
            tch::manual_seed(trainer.counters.iteration as i64);
            let pairs = random_pairs(trainer, data, &expert);
            let overlapped = UpdateSchedule::Overlapped { ppo_epochs: 2 };
            trainer.adversarial_update(&rollout(&expert), pairs, None, overlapped);
            trainer.bc_epoch(&expert);
            let mut rewards: Vec<f32> = (0..8).map(|i| (i * (trainer.counters.iteration + 1)) as f32).collect();
            trainer.reward_scale.apply(&mut rewards);
            trainer.counters.iteration += 1;
        }
    }

    /// One adversarial update of a fresh trainer in `schedule`, and every
    /// variable after it.
    fn one_update(
        config: TrainerConfig,
        data: &Synthetic,
        batches: &(RolloutBatch, PairBatch),
        schedule: UpdateSchedule,
    ) -> (AdversarialUpdate, Vec<(String, Vec<f32>)>) {
        let mut trainer = Trainer::new(config, schema(), &[Device::Cpu]);
        trainer.update_normalizer(&data.observation);
        let update = trainer.adversarial_update(&batches.0, batches.1.shallow_clone(), None, schedule);
        (update, all_variables(&trainer))
    }

    fn update_batches(config: &TrainerConfig, data: &Synthetic) -> (RolloutBatch, PairBatch) {
        let mut trainer = Trainer::new(config.clone(), schema(), &[Device::Cpu]);
        trainer.update_normalizer(&data.observation);
        let expert = expert_batch(&trainer, data);
        (rollout(&expert), random_pairs(&trainer, data, &expert))
    }

    #[test]
    fn the_overlapped_update_is_the_sequential_one_up_to_float_summation() {
        let data = synthetic(256, 4);
        let mut config = small_config();
        config.discriminator.gradient_penalty = 10.0;
        let batches = update_batches(&config, &data);
        tch::set_num_threads(2);
        let overlapped = UpdateSchedule::Overlapped { ppo_epochs: 2 };
        let (sequential, a) = one_update(config.clone(), &data, &batches, UpdateSchedule::Sequential);
        let (update, b) = one_update(config.clone(), &data, &batches, overlapped);
        let (_, again) = one_update(config, &data, &batches, overlapped);
        assert_eq!((sequential.ppo_epochs, update.ppo_epochs), (4, 4));
        assert!(!update.discriminator_skipped && update.discriminator.gradient_penalty > 0.0);
        for (((name, x), (_, y)), (_, z)) in a.iter().zip(&b).zip(&again) {
            assert!(y == z, "{name}: the overlapped update is not reproducible");
            let largest = x.iter().zip(y).map(|(x, y)| (x - y).abs() / (x.abs() + 1e-3)).fold(0.0, f32::max);
            assert!(largest < 1e-3, "{name}: relative difference {largest} between the schedules");
        }
        let (d, e) = (sequential.discriminator, update.discriminator);
        assert!((d.loss - e.loss).abs() < 1e-4 * d.loss.abs().max(1.0), "{} against {}", d.loss, e.loss);
    }

    #[test]
    fn the_update_stops_ppo_past_its_kl_and_skips_a_discriminator_already_ahead() {
        let data = synthetic(128, 5);
        let mut config = small_config();
        config.ppo.target_kl = 1e-12;
        config.discriminator.max_accuracy = 0.0;
        let batches = update_batches(&config, &data);
        for schedule in [UpdateSchedule::Sequential, UpdateSchedule::Overlapped { ppo_epochs: 2 }] {
            let (update, _) = one_update(config.clone(), &data, &batches, schedule);
            assert_eq!(update.ppo_epochs, 1, "{schedule:?}");
            assert!(update.discriminator_skipped && update.discriminator.accuracy > 0.0, "{schedule:?}");
        }
    }

    fn all_variables(trainer: &Trainer) -> Vec<(String, Vec<f32>)> {
        let mut out = Vec::new();
        for (prefix, store) in [
            ("ac", trainer.actor_critic.state("")),
            ("d", trainer.discriminator.state("")),
            ("bc", trainer.bc.state("")),
        ] {
            for (name, t) in store {
                out.push((format!("{prefix}.{name}"), Vec::try_from(&t.flatten(0, -1)).unwrap()));
            }
        }
        out
    }

    #[test]
    fn the_weights_say_how_many_samples_each_branch_trained_on() {
        let mut trainer = Trainer::new(small_config(), schema(), &[Device::Cpu]);
        assert!(trainer.policy_weights(1).branch_samples.is_empty());
        trainer.count_branch_samples(&[0, 4, 4, 7]);
        trainer.count_branch_samples(&[4]);
        let weights = trainer.policy_weights(1);
        assert_eq!(weights.branch_samples, [1, 0, 0, 0, 3, 0, 0, 1]);
        // One branch: nothing to count.
        let mut config = small_config();
        config.network.cil = false;
        let mut single = Trainer::new(config, schema(), &[Device::Cpu]);
        single.count_branch_samples(&[0, 1]);
        assert!(single.policy_weights(1).branch_samples.is_empty());
    }

    #[test]
    fn resume_continues_bit_identically() {
        let data = synthetic(64, 3);
        // The gradient penalty draws its interpolation weights too.
        let config = || {
            let mut config = small_config();
            config.discriminator.gradient_penalty = 10.0;
            config
        };
        let mut straight = Trainer::new(config(), schema(), &[Device::Cpu]);
        train(&mut straight, &data, 4);

        let dir = tempfile::tempdir().unwrap();
        let mut first_half = Trainer::new(config(), schema(), &[Device::Cpu]);
        train(&mut first_half, &data, 2);
        let saved = first_half.save(dir.path()).unwrap();
        drop(first_half);
        let (mut resumed, path) = Trainer::resume(dir.path(), &[Device::Cpu]).unwrap().unwrap();
        assert_eq!(path, saved);
        assert_eq!(resumed.counters.iteration, 2);
        train(&mut resumed, &data, 2);

        assert_eq!(resumed.counters, straight.counters);
        assert_eq!(resumed.normalizer, straight.normalizer);
        assert_eq!(resumed.reward_scale, straight.reward_scale);
        let (a, b) = (all_variables(&straight), all_variables(&resumed));
        assert_eq!(a.len(), b.len());
        for ((name, x), (_, y)) in a.iter().zip(&b) {
            assert!(x == y, "{name} differs after resume");
        }
    }

    #[test]
    fn a_cut_short_checkpoint_is_skipped_for_the_previous_good_one() {
        let dir = tempfile::tempdir().unwrap();
        let mut trainer = Trainer::new(small_config(), schema(), &[Device::Cpu]);
        trainer.counters.iteration = 1;
        let good = trainer.save(dir.path()).unwrap();
        trainer.counters.iteration = 2;
        let newer = trainer.save(dir.path()).unwrap();
        let tensors = newer.join("tensors.ot");
        let bytes = std::fs::read(&tensors).unwrap();
        std::fs::write(&tensors, &bytes[..bytes.len() / 2]).unwrap();
        let (resumed, path) = Trainer::resume(dir.path(), &[Device::Cpu]).unwrap().unwrap();
        assert_eq!(path, good);
        assert_eq!(resumed.counters.iteration, 1);
        assert!(Trainer::resume(&dir.path().join("none"), &[Device::Cpu]).unwrap().is_none());
    }
}
