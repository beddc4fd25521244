//! Experiment configuration: one TOML file says which algorithm to train,
//! for how long, with which curriculum and hyper-parameters. Every key has a
//! default (the tables in `experiments/*.toml` list them); unknown keys and
//! bad values are refused with the key's name.

use cusgail_policy::avoidance::AvoidanceConfig;
use serde::{Deserialize, Serialize};

use crate::bc::BcConfig;
use crate::discriminator::{DiscriminatorConfig, DiscriminatorKind};
use crate::nets::NetworkConfig;
use crate::posterior::InfoGailConfig;
use crate::ppo::PpoConfig;
use crate::trainer::TrainerConfig;

/// The algorithms the training loop runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algorithm {
    /// Behaviour cloning on the expert table alone.
    Bc,
    /// GAIL: PPO generator, binary discriminator, one controlled agent.
    Gail,
    /// Parameter-shared GAIL with a curriculum over the number of agents.
    PsGail,
    /// PS-GAIL with Cus-GAIL's parts, each switched in `[cus_gail]`.
    CusGail,
    /// Parameter-shared GAIL whose agents each drive with a latent code
    /// drawn per episode; a posterior Q(c | s, a) learns to tell the code
    /// from the driving and pays the generator for being told apart.
    #[serde(rename = "infogail")]
    InfoGail,
}

impl Algorithm {
    pub fn name(self) -> &'static str {
        match self {
            Self::Bc => "BC",
            Self::Gail => "GAIL",
            Self::PsGail => "PS-GAIL",
            Self::CusGail => "Cus-GAIL",
            Self::InfoGail => "InfoGAIL",
        }
    }
}

/// PS-GAIL's curriculum: agents per simulation, stage by stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Curriculum {
    /// Controlled agents per simulation in each stage.
    pub agents: Vec<u32>,
    /// Iterations spent in each stage before the next (the last stage lasts).
    pub iterations_per_stage: u64,
}

impl Default for Curriculum {
    fn default() -> Self {
        Self { agents: vec![1, 5, 10, 20, 50, 100], iterations_per_stage: 50 }
    }
}

impl Curriculum {
    /// (stage, agents) at `iteration`.
    pub fn at(&self, iteration: u64) -> (usize, u32) {
        let stage = ((iteration / self.iterations_per_stage.max(1)) as usize).min(self.agents.len() - 1);
        (stage, self.agents[stage])
    }
}

/// `[rollout]`: what one iteration consumes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RolloutConfig {
    /// Samples per iteration (rollout samples, and as many expert pairs).
    pub batch: u32,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        Self { batch: 4096 }
    }
}

/// `[evaluation]`: the test segment, how the table is made, and the
/// validation that picks the best policy of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvaluationConfig {
    /// Expert data of the test segment (MCAP); empty: no evaluation.
    pub data: String,
    pub agent_counts: Vec<u32>,
    pub episodes: u32,
    /// Seed of the evaluated episodes (their starts and traffic), apart from
    /// the training seed, so that runs with other seeds meet the same episodes.
    pub seed: u64,
    /// Expert data (MCAP) on which the policy is validated, held out from
    /// training and test (local mode uses a third road, `arterial`); empty:
    /// no validation.
    pub validation_data: String,
    /// Validate every this many iterations once adversarial training has
    /// begun, keeping the policy with the lowest validation loss as
    /// `weights-best.pb` (0: never).
    pub every_iterations: u64,
    /// Stochastic rollouts per episode of the realism score in the
    /// evaluation (`Control/Evaluate`; 0: not measured). Validation never
    /// measures it.
    pub realism_rollouts: u32,
}

impl Default for EvaluationConfig {
    fn default() -> Self {
        Self {
            data: String::new(),
            agent_counts: vec![1, 5, 10, 20, 50, 100],
            episodes: 10,
            seed: 1,
            validation_data: String::new(),
            every_iterations: 0,
            realism_rollouts: cusgail_policy::evaluate::DEFAULT_REALISM_ROLLOUTS as u32,
        }
    }
}

/// `[cus_gail]`: which of Cus-GAIL's parts are on (the seed's ablation,
/// Table 5: +DC, +DC+CIL). Only for `algorithm = "cus-gail"`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CusGailConfig {
    /// DC: the driver classifier's styles condition the policy and value,
    /// the discriminator tells fake from each style, and the reward weighs
    /// a sample by its distance from its style's centre. Needs classified
    /// expert data (`cusgail data classify`).
    pub driver_classes: bool,
    /// CIL: one policy branch per prior-knowledge command; a sample trains
    /// only its command's branch.
    pub cil: bool,
}

impl Default for CusGailConfig {
    fn default() -> Self {
        Self { driver_classes: true, cil: true }
    }
}

/// `[dsd]`: how much of each expert batch comes from the samples DSD
/// synthesized (`cusgail data synthesize`, seed 000 §3.1.3); the switch of
/// the "+DSD" ablation. Without `[dsd]`, recorded and synthesized samples
/// in replay's expert table are drawn alike.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DsdConfig {
    /// Share of every expert batch drawn from synthesized samples, in
    /// [0, 1]; 0 draws recorded samples only. Replay refuses a share above
    /// 0 when its expert table holds no synthesized samples.
    pub weight: f64,
}

/// `[lockstep]`: actors, replay and the learner take turns, so that a seed
/// gives the same weights, metrics and evaluations on every run on the same
/// machine (with the same thread counts). Each version's weights tell the
/// actors (ids 0 .. `actors`−1) how many rollout samples the next iteration
/// trains on; each produces exactly its share with that version, sends it
/// and waits for the next; the learner trains on them in actor order. The
/// cost is throughput: no actor steps while the learner trains.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LockstepConfig {
    /// Actors taking part (ids 0 .. actors−1), 1..=1024.
    pub actors: u32,
}

/// `[collision_avoidance]`: Cus-GAIL's collision-avoidance mechanism (seed
/// 000 §3.2.2) in the actors' rollouts, the validation and the evaluations.
/// Before the generator's first iteration (and outside `iterations` and
/// `max_duration_s`), the learner trains π_exp, a BC policy, for `expert_iterations` iterations on
/// the expert table, freezes it and publishes it with every version; where
/// the generator's action strays from π_exp's by more than `threshold`, the
/// vehicle takes the action of the nearest expert states. The state library
/// is the actors' training data (`--data`; the learner's validation draws
/// `library_size` states from replay's expert table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollisionAvoidanceConfig {
    /// BC iterations (one expert batch of `rollout.batch` each, `bc_epochs`
    /// epochs over it, `[bc]`'s optimiser) that train π_exp.
    pub expert_iterations: u64,
    /// Largest normalised action difference before the library takes over.
    pub threshold: f64,
    /// Nearest library states whose actions are averaged (k).
    pub neighbours: usize,
    /// The library's 8 observation features.
    pub features: Vec<String>,
    /// Most expert states in the library.
    pub library_size: usize,
    /// Compare and replace the acceleration alone, the generator keeping
    /// its steering (false: both actions, as the seed reads).
    pub keep_steering: bool,
    /// Also act where the time to collision with the leader is below this,
    /// s, whatever the policies say (0: off; the seed has no such trigger).
    pub time_to_collision: f64,
}

impl Default for CollisionAvoidanceConfig {
    fn default() -> Self {
        let mechanism = AvoidanceConfig::default();
        Self {
            expert_iterations: 300,
            threshold: mechanism.threshold,
            neighbours: mechanism.neighbours,
            features: mechanism.features,
            library_size: mechanism.library_size,
            keep_steering: mechanism.keep_steering,
            time_to_collision: mechanism.time_to_collision,
        }
    }
}

impl CollisionAvoidanceConfig {
    /// The settings the actors drive with.
    pub fn mechanism(&self) -> AvoidanceConfig {
        AvoidanceConfig {
            threshold: self.threshold,
            neighbours: self.neighbours,
            features: self.features.clone(),
            library_size: self.library_size,
            keep_steering: self.keep_steering,
            time_to_collision: self.time_to_collision,
        }
    }

    fn validate(&self) -> Result<(), String> {
        if !(1..=100_000).contains(&self.expert_iterations) {
            return Err(format!(
                "collision_avoidance.expert_iterations = {}: must be in 1..=100000 (π_exp is trained first)",
                self.expert_iterations
            ));
        }
        self.mechanism().validate().map(|_| ())
    }
}

/// `[reward]`: what the generator is paid beside the discriminator's
/// reward: reward normalisation, then RAIL's augmentation
/// (`losses::augmented_reward`); off, 0 and 0 is pure GAIL.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Subtracted on the step that ends in a collision.
    pub collision_penalty: f32,
    /// Subtracted on the step that leaves the drivable area.
    pub off_road_penalty: f32,
    /// Divide the imitation reward by its running standard deviation over
    /// the run (`normalizer::RewardScale`), before the penalties, so its
    /// scale stays put while the discriminator sharpens.
    pub normalize: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExperimentConfig {
    pub name: String,
    pub algorithm: Algorithm,
    pub seed: u64,
    /// Training stops after this many iterations (0: until stopped).
    pub iterations: u64,
    /// Or after this much wall-clock time, s (0: no limit).
    pub max_duration_s: f64,
    /// BC iterations on the expert table before adversarial training starts
    /// (the generator starts from the BC solution; 0: from scratch).
    pub bc_warm_start_iterations: u64,
    /// Epochs over each iteration's batch for BC.
    pub bc_epochs: usize,
    /// Devices to train on: `cpu`, `cuda:0,cuda:1`, `cpu,cpu`.
    pub devices: String,
    /// Write a checkpoint every this many iterations (0: only on stop).
    pub checkpoint_every_iterations: u64,
    pub curriculum: Curriculum,
    pub rollout: RolloutConfig,
    pub evaluation: EvaluationConfig,
    pub reward: RewardConfig,
    /// Cus-GAIL's switches; refused for other algorithms.
    pub cus_gail: Option<CusGailConfig>,
    /// InfoGAIL's mutual-information weight; refused for other algorithms.
    pub infogail: Option<InfoGailConfig>,
    pub dsd: Option<DsdConfig>,
    pub collision_avoidance: Option<CollisionAvoidanceConfig>,
    pub lockstep: Option<LockstepConfig>,
    pub network: NetworkConfig,
    pub ppo: PpoConfig,
    pub discriminator: DiscriminatorConfig,
    pub bc: BcConfig,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        Self {
            name: "experiment".into(),
            algorithm: Algorithm::PsGail,
            seed: 1,
            iterations: 200,
            max_duration_s: 0.0,
            bc_warm_start_iterations: 0,
            bc_epochs: 1,
            devices: "cpu".into(),
            checkpoint_every_iterations: 25,
            curriculum: Curriculum::default(),
            rollout: RolloutConfig::default(),
            evaluation: EvaluationConfig::default(),
            reward: RewardConfig::default(),
            cus_gail: None,
            infogail: None,
            dsd: None,
            collision_avoidance: None,
            lockstep: None,
            network: NetworkConfig::default(),
            ppo: PpoConfig::default(),
            discriminator: DiscriminatorConfig::default(),
            bc: BcConfig::default(),
        }
    }
}

impl ExperimentConfig {
    /// Rollout samples the iteration after `done` iterations trains on: a
    /// batch where it is adversarial; none where it is BC (the warm start
    /// included) or past the last one.
    pub fn rollout_samples_after(&self, done: u64) -> u32 {
        let adversarial = self.algorithm != Algorithm::Bc
            && done >= self.bc_warm_start_iterations
            && (self.iterations == 0 || done < self.iterations);
        if adversarial { self.rollout.batch } else { 0 }
    }

    /// Parses and validates; `origin` names the text in errors (a path).
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, String> {
        Self::from_toml_on(text, origin, None)
    }

    /// [`Self::from_toml`] trained on `devices` instead of the file's own
    /// `devices` (a learner's `serve --devices`), which is then not checked.
    pub fn from_toml_on(text: &str, origin: &str, devices: Option<&str>) -> Result<Self, String> {
        let table: toml::Table = toml::from_str(text).map_err(|e| format!("experiment {origin}: {e}"))?;
        let network = table.get("network").and_then(toml::Value::as_table);
        for (key, switch) in [("style_conditioning", "driver_classes"), ("cil", "cil")] {
            if network.is_some_and(|n| n.contains_key(key)) {
                return Err(format!(
                    "experiment {origin}: network.{key} is set by Cus-GAIL's switch `[cus_gail] {switch}`; remove it"
                ));
            }
        }
        let mut config: Self = toml::from_str(text).map_err(|e| format!("experiment {origin}: {e}"))?;
        if let Some(devices) = devices {
            config.devices = devices.to_string();
        }
        config.validate().map_err(|e| format!("experiment {origin}: {e}"))?;
        config.apply_algorithm();
        Ok(config)
    }

    /// What each algorithm implies for the networks and the curriculum.
    fn apply_algorithm(&mut self) {
        match self.algorithm {
            Algorithm::Bc => {}
            Algorithm::Gail => self.curriculum.agents = vec![1],
            Algorithm::PsGail => {}
            Algorithm::InfoGail => {
                self.infogail.get_or_insert_with(InfoGailConfig::default);
            }
            Algorithm::CusGail => {
                let parts = self.cus_gail.get_or_insert_with(CusGailConfig::default);
                self.network.style_conditioning = parts.driver_classes;
                self.network.cil = parts.cil;
            }
        }
    }

    /// Cus-GAIL's switches in effect (all off for other algorithms).
    pub fn parts(&self) -> CusGailConfig {
        match self.algorithm {
            Algorithm::CusGail => self.cus_gail.clone().unwrap_or_default(),
            _ => CusGailConfig { driver_classes: false, cil: false },
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.name.is_empty()
            || self.name.len() > 64
            || !self.name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        {
            return Err(format!("name = {:?}: use 1 to 64 letters, digits, '-', '_' or '.'", self.name));
        }
        // Before the devices are looked for: lock-step refuses CUDA by name.
        if let Some(lockstep) = &self.lockstep {
            self.validate_lockstep(lockstep)?;
        }
        crate::parallel::parse_devices(&self.devices).map_err(|e| format!("devices: {e}"))?;
        if let Some(dsd) = &self.dsd
            && !(0.0..=1.0).contains(&dsd.weight)
        {
            return Err(format!("dsd.weight must be in [0, 1] (got {})", dsd.weight));
        }
        if self.curriculum.agents.is_empty() || self.curriculum.agents.iter().any(|&a| !(1..=100).contains(&a)) {
            return Err(format!("curriculum.agents = {:?}: give 1 or more counts in 1..=100", self.curriculum.agents));
        }
        if self.rollout.batch == 0 || self.rollout.batch > 1 << 20 {
            return Err(format!("rollout.batch = {}: must be in 1..=1048576", self.rollout.batch));
        }
        if self.bc_epochs == 0 {
            return Err("bc_epochs must be >= 1".into());
        }
        if self.evaluation.agent_counts.iter().any(|&a| !(1..=100).contains(&a)) || self.evaluation.episodes == 0 {
            return Err("evaluation.agent_counts must be in 1..=100 and evaluation.episodes >= 1".into());
        }
        if self.evaluation.realism_rollouts > 64 {
            return Err(format!(
                "evaluation.realism_rollouts = {}: must be in 0..=64",
                self.evaluation.realism_rollouts
            ));
        }
        for (key, penalty) in
            [("collision_penalty", self.reward.collision_penalty), ("off_road_penalty", self.reward.off_road_penalty)]
        {
            if !(0.0..=1e6).contains(&penalty) {
                return Err(format!("reward.{key} = {penalty}: must be in 0..=1e6 (0: no augmentation)"));
            }
        }
        if self.algorithm == Algorithm::Bc && self.reward != RewardConfig::default() {
            return Err("reward: BC learns from the expert's actions and is paid no reward; remove [reward]".into());
        }
        if self.cus_gail.is_some() && self.algorithm != Algorithm::CusGail {
            return Err(format!(
                "cus_gail: Cus-GAIL's switches apply only to algorithm = \"cus-gail\" (this is {:?})",
                self.algorithm.name()
            ));
        }
        if self.infogail.is_some() && self.algorithm != Algorithm::InfoGail {
            return Err(format!(
                "infogail: the mutual-information weight applies only to algorithm = \"infogail\" (this is {:?})",
                self.algorithm.name()
            ));
        }
        match (self.algorithm, self.network.latent_codes) {
            (Algorithm::InfoGail, codes) if codes < 2 => {
                return Err(format!("network.latent_codes = {codes}: InfoGAIL needs at least 2 latent codes"));
            }
            (Algorithm::InfoGail, _) => self.infogail.clone().unwrap_or_default().validate()?,
            (_, 0) => {}
            (_, codes) => {
                return Err(format!(
                    "network.latent_codes = {codes}: latent codes belong to algorithm = \"infogail\"; \
                     with {:?} no posterior would learn them",
                    self.algorithm.name()
                ));
            }
        }
        if let Some(avoidance) = &self.collision_avoidance {
            if self.algorithm == Algorithm::Bc {
                return Err("collision_avoidance: BC has no generator for the mechanism to watch".into());
            }
            avoidance.validate()?;
        }
        if self.max_duration_s.is_nan() || self.max_duration_s < 0.0 {
            return Err(format!("max_duration_s = {}: must be >= 0", self.max_duration_s));
        }
        self.trainer().validate()
    }

    /// What a run must be for its seed to decide it.
    fn validate_lockstep(&self, lockstep: &LockstepConfig) -> Result<(), String> {
        if !(1..=1024).contains(&lockstep.actors) {
            return Err(format!("lockstep.actors = {}: must be in 1..=1024", lockstep.actors));
        }
        if self.rollout.batch < lockstep.actors {
            return Err(format!(
                "lockstep.actors = {}: more actors than rollout.batch = {} samples to share",
                lockstep.actors, self.rollout.batch
            ));
        }
        if self.iterations == 0 {
            return Err(
                "[lockstep] needs iterations > 0: a run that ends when stopped ends at another place each time".into(),
            );
        }
        if self.max_duration_s > 0.0 {
            return Err(format!(
                "[lockstep] needs max_duration_s = 0 (it is {}): a wall-clock limit ends each run at another iteration",
                self.max_duration_s
            ));
        }
        if self.devices.split(',').any(|device| device.trim() != "cpu") {
            return Err(format!(
                "[lockstep] with devices = {:?}: only CPU training repeats bit for bit (CUDA kernels need not)",
                self.devices
            ));
        }
        Ok(())
    }

    pub fn trainer(&self) -> TrainerConfig {
        TrainerConfig {
            network: self.network.clone(),
            ppo: self.ppo.clone(),
            discriminator: self.discriminator.clone(),
            bc: self.bc.clone(),
            discriminator_kind: Some(if self.parts().driver_classes {
                DiscriminatorKind::DriverClasses
            } else {
                DiscriminatorKind::Binary
            }),
            seed: self.seed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_until_stopped_asks_for_rollouts_after_its_warm_start_for_ever() {
        let config = ExperimentConfig { iterations: 0, bc_warm_start_iterations: 3, ..Default::default() };
        let batch = config.rollout.batch;
        assert_eq!(
            (config.rollout_samples_after(2), config.rollout_samples_after(3), config.rollout_samples_after(1 << 40)),
            (0, batch, batch)
        );
        let bc = ExperimentConfig { algorithm: Algorithm::Bc, ..config };
        assert_eq!(bc.rollout_samples_after(5), 0);
    }

    #[test]
    fn defaults_parse_and_algorithms_imply_their_networks() {
        let config = ExperimentConfig::from_toml("", "empty").unwrap();
        assert_eq!(config, ExperimentConfig::default());
        let cus = ExperimentConfig::from_toml("algorithm = \"cus-gail\"", "t").unwrap();
        assert!(cus.network.cil && cus.network.style_conditioning);
        assert_eq!(cus.trainer().discriminator_kind, Some(DiscriminatorKind::DriverClasses));
        // The ablation: +DC alone, and neither (PS-GAIL's networks).
        let dc = ExperimentConfig::from_toml("algorithm = \"cus-gail\"\n[cus_gail]\ncil = false", "t").unwrap();
        assert!(!dc.network.cil && dc.network.style_conditioning);
        assert_eq!(dc.trainer().discriminator_kind, Some(DiscriminatorKind::DriverClasses));
        let text = "algorithm = \"cus-gail\"\n[cus_gail]\ncil = false\ndriver_classes = false";
        let none = ExperimentConfig::from_toml(text, "t").unwrap();
        assert!(!none.network.cil && !none.network.style_conditioning);
        assert_eq!(none.trainer().discriminator_kind, Some(DiscriminatorKind::Binary));
        let ps = ExperimentConfig::from_toml("", "t").unwrap();
        assert!(!ps.network.cil && !ps.network.style_conditioning && !ps.parts().driver_classes);
        let gail = ExperimentConfig::from_toml("algorithm = \"gail\"", "t").unwrap();
        assert_eq!(gail.curriculum.agents, [1]);
    }

    #[test]
    fn errors_name_the_key() {
        let cases = [
            ("algorithm = \"dqn\"", "algorithm"),
            ("[ppo]\nclip = 3.0", "ppo.clip"),
            ("[curriculum]\nagents = [0]", "curriculum.agents"),
            ("[rollout]\nbatchsize = 3", "batchsize"),
            ("devices = \"tpu:0\"", "devices"),
            ("[discriminator]\nbalance_penalty = -1.0", "discriminator.balance_penalty"),
            ("[network]\ninitial_std = [3.0, 0.05]", "network.initial_std"),
            ("[reward]\ncollision_penalty = -1.0", "reward.collision_penalty"),
            ("algorithm = \"ps-gail\"\n[cus_gail]\ncil = true", "cus_gail"),
            ("[network]\ncil = true", "cil"),
            ("[network]\nlatent_codes = 2", "network.latent_codes"),
            ("algorithm = \"infogail\"", "network.latent_codes"),
            ("algorithm = \"ps-gail\"\n[infogail]\nmutual_information_weight = 1.0", "infogail"),
            (
                "algorithm = \"infogail\"\n[network]\nlatent_codes = 3\n[infogail]\nmutual_information_weight = -1.0",
                "infogail.mutual_information_weight",
            ),
            ("[dsd]\nweight = 1.5", "dsd.weight"),
            ("[dsd]\nshare = 0.5", "share"),
            ("[discriminator]\nmax_accuracy = 0.2", "discriminator.max_accuracy"),
            ("[network]\nmin_std = [0.001, 0.01]", "network.min_std"),
            ("[bc]\nhidden = [0]", "bc.hidden"),
            ("[collision_avoidance]\nthreshold = 0.0", "collision_avoidance.threshold"),
            ("[collision_avoidance]\nneighbours = 0", "collision_avoidance.neighbours"),
            ("[collision_avoidance]\nlibrary_size = 1", "collision_avoidance.library_size"),
            ("[collision_avoidance]\nfeatures = [\"speed\"]", "collision_avoidance.features"),
            ("[collision_avoidance]\nexpert_iterations = 0", "collision_avoidance.expert_iterations"),
            ("[lockstep]\nactors = 0", "lockstep.actors"),
            ("[rollout]\nbatch = 2\n[lockstep]\nactors = 3", "rollout.batch"),
            ("iterations = 0\n[lockstep]\nactors = 2", "iterations > 0"),
            ("max_duration_s = 60.0\n[lockstep]\nactors = 2", "max_duration_s = 0"),
            ("devices = \"cuda:0\"\n[lockstep]\nactors = 2", "only CPU"),
            ("[lockstep]\nactors = 2\nthreads = 1", "threads"),
            ("[collision_avoidance]\nradius = 3.0", "radius"),
            ("[collision_avoidance]\ntime_to_collision = 99.0", "collision_avoidance.time_to_collision"),
            ("algorithm = \"bc\"\n[collision_avoidance]", "collision_avoidance"),
            ("algorithm = \"bc\"\n[reward]\nnormalize = true", "reward"),
            ("[discriminator]\ngradient_penalty = -1.0", "discriminator.gradient_penalty"),
        ];
        for (text, key) in cases {
            let error = ExperimentConfig::from_toml(text, "bad.toml").unwrap_err();
            assert!(error.contains(key) && error.contains("bad.toml"), "{text:?} → {error}");
        }
    }

    #[test]
    fn shipped_experiments_parse() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments");
        let mut algorithms = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let text = std::fs::read_to_string(&path).unwrap();
            let config = ExperimentConfig::from_toml(&text, &path.display().to_string()).unwrap();
            algorithms.push(config.algorithm);
        }
        for wanted in [Algorithm::Bc, Algorithm::Gail, Algorithm::PsGail, Algorithm::CusGail, Algorithm::InfoGail] {
            assert!(algorithms.contains(&wanted), "experiments/ has no {wanted:?} config");
        }
    }

    #[test]
    fn the_clusters_experiment_is_the_default_one_with_the_clusters_data() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let load =
            |path: &str| ExperimentConfig::from_toml(&std::fs::read_to_string(root.join(path)).unwrap(), path).unwrap();
        let (default, cluster) = (load("experiments/ps-gail.toml"), load("deploy/ps-gail.toml"));
        assert_eq!(cluster.evaluation.data, "/data/offramp-expert.mcap");
        assert_eq!(cluster.evaluation.validation_data, "/data/arterial-validation.mcap");
        let mut same = cluster.clone();
        same.evaluation.data = default.evaluation.data.clone();
        same.evaluation.validation_data = default.evaluation.validation_data.clone();
        assert_eq!(same, default, "deploy/ps-gail.toml drifted from experiments/ps-gail.toml");
    }

    #[test]
    fn the_ablations_differ_from_cus_gail_by_their_switch_only() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let load =
            |path: &str| ExperimentConfig::from_toml(&std::fs::read_to_string(root.join(path)).unwrap(), path).unwrap();
        let (full, mut ablation) = (load("experiments/cus-gail.toml"), load("experiments/cus-gail-dc.toml"));
        assert_eq!(ablation.cus_gail.as_ref().map(|c| (c.driver_classes, c.cil)), Some((true, false)));
        ablation.name = full.name.clone();
        // [cus_gail] cil also sets the network's branches.
        ablation.cus_gail.as_mut().unwrap().cil = true;
        ablation.network.cil = true;
        assert_eq!(ablation, full, "experiments/cus-gail-dc.toml drifted from experiments/cus-gail.toml");
        let (dc, mut dsd) = (load("experiments/cus-gail-dc.toml"), load("experiments/cus-gail-dc-dsd.toml"));
        assert_eq!(dsd.dsd.take().map(|d| d.weight), Some(0.1));
        dsd.name = dc.name.clone();
        assert_eq!(dsd, dc, "experiments/cus-gail-dc-dsd.toml drifted from experiments/cus-gail-dc.toml");
    }

    #[test]
    fn curriculum_advances_and_stays_at_the_last_stage() {
        let c = Curriculum { agents: vec![1, 5, 10], iterations_per_stage: 10 };
        assert_eq!(c.at(0), (0, 1));
        assert_eq!(c.at(10), (1, 5));
        assert_eq!(c.at(999), (2, 10));
    }

    proptest::proptest! {
        /// Every shipped experiment, mangled (a byte replaced, a span cut, a
        /// few bytes inserted): parsed and validated, or refused, never a
        /// panic (the fuzz target of experiment files; tests/fuzz.rs has the
        /// others).
        #[test]
        fn mangled_experiment_files_parse_or_are_refused(
            which in 0usize..9,
            at in proptest::prelude::any::<usize>(),
            byte in proptest::prelude::any::<u8>(),
            cut in (proptest::prelude::any::<usize>(), 0usize..16),
            insert in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..8),
        ) {
            let mut files: Vec<_> = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../experiments"))
                .unwrap()
                .map(|e| e.unwrap().path())
                .collect();
            files.sort();
            let mut bytes = std::fs::read(&files[which % files.len()]).unwrap();
            let n = bytes.len();
            bytes[at % n] = byte;
            let from = cut.0 % n;
            bytes.drain(from..(from + cut.1).min(n));
            let place = at.wrapping_mul(31) % (bytes.len() + 1);
            bytes.splice(place..place, insert);
            let _ = ExperimentConfig::from_toml(&String::from_utf8_lossy(&bytes), "fuzzed.toml");
        }
    }
}
