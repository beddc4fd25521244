//! The training loop of one experiment, on its own thread. It reads like
//! seed 001's Algorithm 1, one iteration at a time:
//!
//! 1. pull a batch of rollouts (the actors' samples under the current
//!    policy) and as many expert samples from replay;
//! 2. fold the rollouts into the observation normaliser;
//! 3. reward each generated pair with the discriminator (−log(1 − D), or
//!    DC's class-aware reward), value it with the critic, GAE per agent;
//! 4. PPO epochs on the generator and discriminator epochs (balance
//!    penalty) on expert vs generated pairs (on a CPU side by side:
//!    [`crate::overlap`]);
//! 5. publish the new weights (version + 1, with the curriculum's agent
//!    count), log the diagnostics, checkpoint now and then;
//! 6. every `evaluation.every_iterations`, validate the policy on the
//!    validation data (held out from training and test; in local mode a
//!    third road) and keep the best one (seed 001 picks "the best model" of
//!    its run the same way).
//!
//! BC (and the optional warm start of the generator) replaces 1–4 by
//! maximum-likelihood epochs on expert batches. Between iterations the loop
//! obeys the control service: pause, resume, stop (after a checkpoint),
//! checkpoint now.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use cusgail_policy::avoidance::StateLibrary;
use cusgail_proto::cusgail::v1::{
    CollisionAvoidance as CollisionAvoidanceSettings, ExperimentState, MetricsUpdate, PolicyWeights, Scalar,
    StreamHeader, TrajectoryChunk,
};
use prost::Message;
use tch::{Kind, Tensor};

use crate::bc::{BcStats, ExpertBatch};
use crate::discriminator::{PairBatch, generator_reward};
use crate::experiment::{Algorithm, CollisionAvoidanceConfig, ExperimentConfig};
use crate::handle::{ExperimentHandle, WeightsHub, unix_now};
use crate::losses::{Discount, augmented_reward};
use crate::nets::PolicyInput;
use crate::posterior::{LatentBatch, mutual_information_bonus};
use crate::ppo::{RolloutBatch, advantages_by_agent};
use crate::replay::{PendingBatch, ReplayConnection};
use crate::tensorboard::EventWriter;
use crate::trainer::Trainer;
use crate::validation::Validation;

/// Runs `experiment` to its end (iterations, duration or stop), then marks
/// it stopped, or failed with the error.
pub fn run(experiment: Arc<ExperimentHandle>, replay: ReplayConnection, hub: WeightsHub) {
    let result = Loop::start(&experiment, replay, hub).and_then(|mut l| l.run());
    let mut status = experiment.status.lock().unwrap();
    match result {
        Ok(()) => status.state = ExperimentState::Stopped as i32,
        Err(error) => {
            tracing::error!(experiment = %experiment.id, "training failed: {error:#}");
            status.state = ExperimentState::Failed as i32;
            status.error = format!("{error:#}");
        }
    }
}

/// How long one sampling call waits for a full batch: short, so that stop
/// and pause are obeyed promptly while actors are slow or gone.
const SAMPLE_WAIT: Duration = Duration::from_secs(2);
/// How long to wait before asking an unavailable replay again.
const REPLAY_RETRY: Duration = Duration::from_secs(1);

struct Loop<'a> {
    experiment: &'a ExperimentHandle,
    config: &'a ExperimentConfig,
    replay: ReplayConnection,
    hub: WeightsHub,
    layout: StreamHeader,
    trainer: Trainer,
    events: EventWriter,
    validation: Option<Validation>,
    /// Where RAIL's penalties read their events; None without penalties.
    indicators: Option<Indicators>,
    /// The collision-avoidance mechanism published with every version, once
    /// π_exp is trained; None without one. (Its state library, for the
    /// learner's evaluations, is the experiment handle's.)
    avoidance: Option<CollisionAvoidanceSettings>,
    started: Instant,
    /// Environment steps already counted when this run started (a resume).
    env_steps_at_start: u64,
    /// When the previous iteration was reported, and the steps counted
    /// then: the per-iteration rate counts everything in between.
    last_report: (Instant, u64),
    /// The next expert batch (of this many samples), fetched from replay
    /// while the current one trains.
    expert_ahead: Option<(u32, PendingBatch)>,
}

/// Refuses a rollout batch whose optional column (of `len` values) does
/// not cover every sample: replay gives a column only if all its samples
/// had it, so some actor sent none.
fn require_per_sample(rollout: &TrajectoryChunk, len: usize, what: &str) -> anyhow::Result<()> {
    if len != rollout.samples as usize {
        bail!(
            "{what}, but some actor sent none (actor {} is in this batch)",
            rollout.actor_id.first().copied().unwrap_or(0)
        );
    }
    Ok(())
}

/// The version of the weights file at `path`; 0 when none was published.
/// It is written atomically, so a file that does not read is another
/// program's (reported, and numbering goes on from the checkpoint).
fn published_version(path: &std::path::Path) -> u64 {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return 0,
        Err(error) => {
            tracing::warn!(path = %path.display(), "cannot read the published weights: {error}");
            return 0;
        }
    };
    PolicyWeights::decode(&*bytes).map(|weights| weights.version).unwrap_or_else(|error| {
        tracing::warn!(path = %path.display(), "the published weights do not decode: {error}");
        0
    })
}

/// π_exp's weights in the experiment's directory, exported once.
const EXPERT_POLICY_FILE: &str = "expert-policy.pb";

/// Columns of the terminal indicator features within a frame.
struct Indicators {
    collision: usize,
    off_road: usize,
}

impl<'a> Loop<'a> {
    fn start(experiment: &'a ExperimentHandle, replay: ReplayConnection, hub: WeightsHub) -> anyhow::Result<Self> {
        let config = &experiment.config;
        let layout = wait_for_layout(experiment, &replay)?;
        let schema = layout.schema.clone().context("replay's layout has no observation schema")?;
        let devices = crate::parallel::parse_devices(&config.devices).map_err(anyhow::Error::msg)?;
        let checkpoints = experiment.out_dir.join("checkpoints");
        let trainer = match Trainer::resume(&checkpoints, &devices)? {
            Some((mut trainer, path)) => {
                tracing::info!(path = %path.display(), iteration = trainer.counters.iteration, "resumed");
                anyhow::ensure!(
                    trainer.schema() == &schema,
                    "{} was trained on another observation layout than replay holds",
                    path.display()
                );
                // The actors and replay know versions published after that
                // checkpoint (a kill -9 between checkpoints): they name other
                // weights than this trainer's, so numbering goes on above them.
                let published = published_version(&experiment.weights_path());
                if published > trainer.counters.policy_version {
                    tracing::info!(
                        checkpoint = trainer.counters.policy_version,
                        published,
                        "policy versions continue above the newest published one"
                    );
                    trainer.counters.policy_version = published;
                }
                trainer
            }
            None => Trainer::new(config.trainer(), schema, &devices),
        };
        let events = EventWriter::create(&experiment.out_dir.join("tensorboard"))
            .with_context(|| format!("creating TensorBoard events under {}", experiment.out_dir.display()))?;
        let column = |name: &str| {
            let features = &trainer.schema().features;
            features.iter().position(|f| f.name == name).with_context(|| format!("the schema has no {name:?} feature"))
        };
        let penalties = &config.reward;
        let indicators = if penalties.collision_penalty > 0.0 || penalties.off_road_penalty > 0.0 {
            Some(Indicators { collision: column("collision")?, off_road: column("off_road")? })
        } else {
            None
        };
        let mut this = Self {
            experiment,
            config,
            replay,
            hub,
            layout,
            trainer,
            events,
            validation: None,
            indicators,
            avoidance: None,
            started: Instant::now(),
            env_steps_at_start: 0,
            last_report: (Instant::now(), 0),
            expert_ahead: None,
        };
        this.env_steps_at_start = this.trainer.counters.env_steps;
        this.last_report.1 = this.trainer.counters.env_steps;
        if this.trainer.normalizer().count() == 0.0 {
            // Start the normaliser from the experts, so the first rollouts are
            // already seen on a sensible scale.
            let expert = this.sample("expert", config.rollout.batch)?;
            this.trainer.update_normalizer(&expert.observation);
        }
        experiment.set_state(ExperimentState::Running);
        if let Some(settings) = &config.collision_avoidance {
            if !this.train_expert_policy(settings.expert_iterations)? {
                return Ok(this); // stopped: run() checkpoints, a resume goes on training π_exp
            }
            this.avoidance = Some(this.prepare_avoidance(settings)?);
            // The generator's budget (`max_duration_s`, the steps per second) starts now.
            this.started = Instant::now();
            this.last_report.0 = this.started;
        }
        // After the mechanism's state library is built: validation drives with it.
        this.validation = Validation::load(experiment)?;
        this.note_best();
        this.publish()?;
        Ok(this)
    }

    /// Trains π_exp, the BC policy of the collision-avoidance mechanism, up
    /// to `iterations` BC iterations on expert batches; false when a stop
    /// came first.
    fn train_expert_policy(&mut self, iterations: u64) -> anyhow::Result<bool> {
        let started = Instant::now();
        while self.trainer.counters.expert_policy_iterations < iterations {
            if self.experiment.stop_requested() {
                return Ok(false);
            }
            let (_, stats) = self.fit_expert_batch(false)?;
            self.trainer.counters.expert_policy_iterations += 1;
            let done = self.trainer.counters.expert_policy_iterations;
            if done.is_multiple_of(50) || done == iterations {
                tracing::info!(
                    iteration = done,
                    of = iterations,
                    action_rmse = stats.action_rmse,
                    negative_log_likelihood = stats.negative_log_likelihood,
                    "collision avoidance: training π_exp (BC)"
                );
            }
        }
        tracing::info!(seconds = started.elapsed().as_secs_f64(), "collision avoidance: π_exp trained");
        Ok(true)
    }

    /// π_exp frozen (exported once, with the normaliser of its training, to
    /// `expert-policy.pb`; a resume reads it back) in the settings to
    /// publish, and the state library the learner's evaluations use
    /// (`library_size` states drawn from replay's recorded expert samples,
    /// kept on the experiment handle).
    fn prepare_avoidance(&mut self, settings: &CollisionAvoidanceConfig) -> anyhow::Result<CollisionAvoidanceSettings> {
        let path = self.experiment.out_dir.join(EXPERT_POLICY_FILE);
        let expert = match std::fs::read(&path) {
            Ok(bytes) => PolicyWeights::decode(bytes.as_slice())
                .with_context(|| format!("{}: not an encoded PolicyWeights message", path.display()))?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let mut expert = self.trainer.bc_weights(self.trainer.counters.expert_policy_iterations);
                expert.experiment = self.experiment.id.clone();
                cusgail_dataset::atomic::write_file(&path, &expert.encode_to_vec())?;
                expert
            }
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        let mechanism = settings.mechanism();
        self.drop_expert_ahead();
        let mut states = Vec::new();
        let mut drawn = 0;
        while drawn < mechanism.library_size {
            let samples = (mechanism.library_size - drawn).min(self.config.rollout.batch as usize) as u32;
            // DSD's samples (if any) stay out, as the actors' data files do.
            let chunk = self.sample_share("expert", samples, self.config.dsd.as_ref().map(|_| 0.0))?;
            drawn += chunk.samples as usize;
            states.push(chunk);
        }
        let library = Arc::new(StateLibrary::build(&states, &mechanism).map_err(anyhow::Error::msg)?);
        tracing::info!(states = library.len(), expert_version = expert.version, "collision avoidance: ready");
        let _ = self.experiment.avoidance_library.set(library);
        Ok(mechanism.to_proto(expert))
    }

    fn run(&mut self) -> anyhow::Result<()> {
        loop {
            if !self.obey_commands()? {
                break;
            }
            let iteration = self.trainer.counters.iteration;
            let elapsed = self.started.elapsed().as_secs_f64();
            if (self.config.iterations > 0 && iteration >= self.config.iterations)
                || (self.config.max_duration_s > 0.0 && elapsed >= self.config.max_duration_s)
            {
                break;
            }
            let started = Instant::now();
            let mut scalars = if self.config.algorithm == Algorithm::Bc {
                self.bc_iteration(false)?
            } else if iteration < self.config.bc_warm_start_iterations {
                self.bc_iteration(true)?
            } else {
                match self.adversarial_iteration()? {
                    Some(scalars) => scalars,
                    None => continue, // no full batch yet: check the commands again
                }
            };
            self.trainer.counters.iteration += 1;
            let publishing = Instant::now();
            let weights = self.publish()?;
            scalars.push(("perf/publish_s".into(), publishing.elapsed().as_secs_f64()));
            if self.validation_due() {
                let validating = Instant::now();
                scalars.extend(self.validate(&weights)?);
                scalars.push(("perf/validation_s".into(), validating.elapsed().as_secs_f64()));
            }
            self.report(scalars, started.elapsed().as_secs_f64());
            let every = self.config.checkpoint_every_iterations;
            if every > 0
                && self.trainer.counters.iteration.is_multiple_of(every)
                && let Err(error) = self.checkpoint()
            {
                // The previous checkpoint is intact; the next period tries again.
                self.note_write_failure("checkpoint", &error);
            }
        }
        self.checkpoint()?;
        if let Err(error) = self.events.flush() {
            self.note_write_failure("TensorBoard events", &error.into());
        }
        Ok(())
    }

    /// Handles pause, stop and checkpoint requests; false when the loop must end.
    fn obey_commands(&mut self) -> anyhow::Result<bool> {
        let experiment = self.experiment;
        let mut commands = experiment.commands.lock().unwrap();
        loop {
            for reply in std::mem::take(&mut commands.checkpoints) {
                drop(commands);
                let answer =
                    self.checkpoint().map(|p| (p, self.trainer.counters.iteration)).map_err(|e| format!("{e:#}"));
                let _ = reply.send(answer);
                commands = experiment.commands.lock().unwrap();
            }
            if commands.stop {
                return Ok(false);
            }
            if !commands.paused {
                experiment.set_state(ExperimentState::Running);
                return Ok(true);
            }
            experiment.set_state(ExperimentState::Paused);
            commands = experiment.changed.wait(commands).unwrap();
        }
    }

    fn sample(&self, table: &str, samples: u32) -> anyhow::Result<TrajectoryChunk> {
        let share = if table == "expert" { self.expert_share() } else { None };
        self.sample_share(table, samples, share)
    }

    /// The expert batch's share of DSD samples, as `[dsd] weight` says.
    fn expert_share(&self) -> Option<f64> {
        self.config.dsd.as_ref().map(|d| d.weight)
    }

    /// A batch of `samples`, `share` of them synthesized by DSD when given,
    /// waiting for replay as long as it takes (or until stop).
    fn sample_share(&self, table: &str, samples: u32, share: Option<f64>) -> anyhow::Result<TrajectoryChunk> {
        loop {
            match self.try_sample(table, samples, share)? {
                Some(batch) => return Ok(batch.samples),
                None if self.experiment.stop_requested() => bail!("stopped while waiting for {table} samples"),
                None => {}
            }
        }
    }

    /// A batch (`share` of it synthesized by DSD, when given), or None when
    /// replay had none within [`SAMPLE_WAIT`].
    fn try_sample(
        &self,
        table: &str,
        samples: u32,
        share: Option<f64>,
    ) -> anyhow::Result<Option<crate::replay::Batch>> {
        let timeout = SAMPLE_WAIT;
        let version = self.trainer.counters.policy_version;
        match self.replay.sample_ahead(&self.layout, table, samples, share, timeout, version).wait() {
            Ok(batch) => Ok(Some(batch)),
            Err(status) if status.code() == tonic::Code::DeadlineExceeded => {
                tracing::info!(table, samples, "waiting for samples from replay");
                Ok(None)
            }
            // Replay restarting (a crash, a redeploy): the channel reconnects
            // by itself once it serves again; meanwhile stop is obeyed.
            Err(status) if status.code() == tonic::Code::Unavailable => {
                tracing::warn!(table, "replay is unavailable ({}); retrying", status.message());
                std::thread::sleep(REPLAY_RETRY);
                Ok(None)
            }
            Err(status) => Err(anyhow::anyhow!("sampling {samples} from replay's {table} table: {status}")),
        }
    }

    /// The next expert batch of `samples`: the one fetched ahead while the
    /// last batch trained, where it is that size and came, else one fetched
    /// now; then the one after it is fetched ahead.
    fn next_expert_batch(&mut self, samples: u32) -> anyhow::Result<TrajectoryChunk> {
        let ahead = match self.expert_ahead.take() {
            // Waited for whatever its size, so that it never races the next.
            Some((asked, pending)) => match pending.wait() {
                Ok(batch) if asked == samples => Some(batch.samples),
                Ok(_) => None,
                Err(status) => {
                    tracing::info!(%status, "the expert batch fetched ahead did not come; fetching it again");
                    None
                }
            },
            None => None,
        };
        let expert = match ahead {
            Some(expert) => expert,
            None => self.sample("expert", samples)?,
        };
        let (share, version) = (self.expert_share(), self.trainer.counters.policy_version);
        let pending = self.replay.sample_ahead(&self.layout, "expert", samples, share, SAMPLE_WAIT, version);
        self.expert_ahead = Some((samples, pending));
        Ok(expert)
    }

    /// Waits out the expert batch fetched ahead, if any, and drops it:
    /// replay draws every expert batch from one stream of random numbers,
    /// so a batch asked for anything else must not race it.
    fn drop_expert_ahead(&mut self) {
        if let Some((_, pending)) = self.expert_ahead.take() {
            let _ = pending.wait();
        }
    }

    fn expert_batch(&self, samples: &TrajectoryChunk) -> ExpertBatch {
        let n = samples.samples as i64;
        let device = self.trainer.device();
        ExpertBatch {
            observation: self.trainer.normalize(&samples.observation),
            action: Tensor::from_slice(&samples.action).view([n, 2]).to_device(device),
            style: ids(&samples.style, device),
            latent: Tensor::zeros([n], (Kind::Int64, device)),
            command: ids(&samples.command, device),
        }
    }

    /// `bc_epochs` maximum-likelihood epochs over one expert batch, on the
    /// BC net (BC, π_exp) or, for the warm start, on the generator.
    fn fit_expert_batch(&mut self, warm_start: bool) -> anyhow::Result<(TrajectoryChunk, BcStats)> {
        let expert = self.next_expert_batch(self.config.rollout.batch)?;
        let batch = self.expert_batch(&expert);
        let mut stats = Default::default();
        for _ in 0..self.config.bc_epochs {
            stats = if warm_start { self.trainer.warm_start_epoch(&batch) } else { self.trainer.bc_epoch(&batch) };
        }
        Ok((expert, stats))
    }

    fn bc_iteration(&mut self, warm_start: bool) -> anyhow::Result<Vec<(String, f64)>> {
        let (expert, stats) = self.fit_expert_batch(warm_start)?;
        self.trainer.counters.env_steps += u64::from(expert.samples);
        self.trainer.count_branch_samples(&expert.command);
        Ok(vec![
            ("bc/negative_log_likelihood".into(), stats.negative_log_likelihood),
            ("bc/action_rmse".into(), stats.action_rmse),
            ("dsd/synthesized_share".into(), synthesized_share(&expert)),
        ])
    }

    fn adversarial_iteration(&mut self) -> anyhow::Result<Option<Vec<(String, f64)>>> {
        let sampling = Instant::now();
        let Some(batch) = self.try_sample("rollout", self.config.rollout.batch, None)? else { return Ok(None) };
        // Replay measured the batch's lag against the version asked with.
        let (mut rollout, lag) = (batch.samples, batch.policy_lag_mean);
        if let Some(lockstep) = crate::lockstep::announcement(self.config, self.trainer.counters.iteration) {
            rollout = crate::lockstep::in_actor_order(rollout, self.trainer.counters.policy_version, &lockstep)?;
        }
        let expert = self.next_expert_batch(rollout.samples)?;
        let (sample_s, updating) = (sampling.elapsed().as_secs_f64(), Instant::now());
        self.trainer.update_normalizer(&rollout.observation);
        let n = rollout.samples as i64;
        let device = self.trainer.device();
        let observation = self.trainer.normalize(&rollout.observation);
        let action = Tensor::from_slice(&rollout.action).view([n, 2]).to_device(device);
        let (style, command) = (ids(&rollout.style, device), ids(&rollout.command, device));
        // Set for InfoGAIL alone (the experiment refuses it elsewhere).
        let infogail = self.config.infogail.clone();
        let latent = if infogail.is_some() {
            require_per_sample(
                &rollout,
                rollout.latent.len(),
                "InfoGAIL needs the latent code each rollout sample was driven with",
            )?;
            ids(&rollout.latent, device)
        } else {
            Tensor::zeros([n], (Kind::Int64, device))
        };

        // Rewards from the discriminator, values from the critic, then GAE.
        // DC weighs each sample by its distance from its style's centre,
        // which the actors measure over the agent's recent moment.
        let driver_classes = self.config.parts().driver_classes;
        if driver_classes {
            let what = "DC needs each rollout sample's distance from its style's centre \
                        (measured on classified expert scenes)";
            require_per_sample(&rollout, rollout.style_distance.len(), what)?;
        }
        if driver_classes && let Some(i) = expert.style.iter().position(|s| !(1..=3).contains(s)) {
            bail!(
                "DC's discriminator needs every expert sample's driver style, but expert sample {i} has style {}: \
                 classify the training data (`cusgail data classify FILE`) and restart replay",
                expert.style[i]
            );
        }
        let distance = if driver_classes {
            Tensor::from_slice(&rollout.style_distance).to_device(device)
        } else {
            Tensor::zeros([n], (Kind::Float, device))
        };
        let reward = generator_reward(
            self.trainer.discriminator(),
            &observation,
            &action,
            &style,
            &distance,
            &self.config.discriminator,
        );
        // InfoGAIL: the generator is paid λ_I·log Q(c | s, a) for driving so
        // that its code can be told from its driving.
        let latent_pairs = infogail.as_ref().map(|_| LatentBatch {
            observation: observation.shallow_clone(),
            action: action.shallow_clone(),
            latent: latent.shallow_clone(),
        });
        let (reward, bonus_mean) = match (&infogail, &latent_pairs, self.trainer.posterior()) {
            (Some(config), Some(pairs), Some(posterior)) => {
                let bonus = mutual_information_bonus(posterior, pairs, config.mutual_information_weight);
                let mean = bonus.mean(Kind::Float).double_value(&[]);
                (reward + bonus, Some(mean))
            }
            _ => (reward, None),
        };
        let value = tch::no_grad(|| {
            let input = PolicyInput { observation: &observation, style: &style, latent: &latent, command: &command };
            self.trainer.actor_critic().value.forward(&input)
        });
        let (mut rewards, values) = (to_vec(&reward), to_vec(&value));
        let reward_scale = self.config.reward.normalize.then(|| self.trainer.reward_scale.apply(&mut rewards));
        if let Some(indicators) = &self.indicators {
            let flag = |column: usize| self.newest_frame_column(&rollout.observation, column);
            let (collided, off_road) = (flag(indicators.collision), flag(indicators.off_road));
            let (c, o) = (self.config.reward.collision_penalty, self.config.reward.off_road_penalty);
            rewards = augmented_reward(&rewards, &collided, &off_road, c, o);
        }
        let discount = Discount { gamma: self.config.ppo.gamma, lambda: self.config.ppo.gae_lambda };
        let (advantages, returns) = advantages_by_agent(&rollout, &rewards, &values, discount);
        // Replay sends `avoided` only when the mechanism acted on some sample.
        let policy_mask: Vec<f32> = if rollout.avoided.is_empty() {
            vec![1.0; n as usize]
        } else {
            if rollout.avoided.len() != n as usize {
                bail!("replay sent {} collision-avoidance flags for {n} rollout samples", rollout.avoided.len());
            }
            rollout.avoided.iter().map(|&avoided| if avoided { 0.0 } else { 1.0 }).collect()
        };
        let avoided_share = 1.0 - policy_mask.iter().map(|&m| m as f64).sum::<f64>() / n.max(1) as f64;
        let generator = RolloutBatch {
            observation: observation.shallow_clone(),
            action: action.shallow_clone(),
            old_log_prob: Tensor::from_slice(&rollout.behaviour_log_prob).to_device(device),
            advantage: Tensor::from_slice(&advantages).to_device(device),
            returns: Tensor::from_slice(&returns).to_device(device),
            policy_mask: Tensor::from_slice(&policy_mask).to_device(device),
            style,
            latent,
            command,
        };
        let expert_batch = self.expert_batch(&expert);
        let pairs = PairBatch {
            expert_observation: expert_batch.observation,
            expert_action: expert_batch.action,
            expert_style: expert_batch.style,
            generated_observation: observation,
            generated_action: action,
        };
        let schedule = self.trainer.update_schedule();
        let update = self.trainer.adversarial_update(&generator, pairs, latent_pairs, schedule);
        let (ppo, discriminator, skipped) = (&update.ppo, &update.discriminator, update.discriminator_skipped);
        self.trainer.counters.env_steps += rollout.samples as u64;
        self.trainer.count_branch_samples(&rollout.command);

        let agents: std::collections::HashSet<(u32, u64, u32)> = (0..rollout.samples as usize)
            .map(|i| (rollout.actor_id[i], rollout.episode_id[i], rollout.agent_id[i]))
            .collect();
        let terminal = rollout.done.iter().filter(|&&d| d).count() as f64;
        let reward_mean = rewards.iter().map(|&r| r as f64).sum::<f64>() / n.max(1) as f64;
        let reward_std =
            (rewards.iter().map(|&r| (r as f64 - reward_mean).powi(2)).sum::<f64>() / n.max(1) as f64).sqrt();
        let mut scalars = vec![
            // Waiting for and receiving the batches, and the update after it.
            ("perf/sample_s".to_string(), sample_s),
            ("perf/update_s".to_string(), updating.elapsed().as_secs_f64()),
            ("avoidance/trigger_rate".to_string(), avoided_share),
            ("dsd/synthesized_share".to_string(), synthesized_share(&expert)),
        ];
        if let Some(divisor) = reward_scale {
            scalars.push(("rollout/reward_scale".into(), divisor as f64));
        }
        if let (Some(bonus_mean), Some(posterior)) = (bonus_mean, update.posterior) {
            scalars.push(("infogail/posterior_loss".into(), posterior.loss));
            scalars.push(("infogail/posterior_accuracy".into(), posterior.accuracy));
            scalars.push(("infogail/mutual_information_bonus".into(), bonus_mean));
            let codes = self.config.network.latent_codes.max(1) as usize;
            for code in 0..codes {
                let share = rollout.latent.iter().filter(|&&c| c as usize == code).count() as f64 / n.max(1) as f64;
                scalars.push((format!("infogail/share_code_{code}"), share));
            }
        }
        if driver_classes {
            // What DC trains on: each style's share of the expert batch, and
            // how far the generated samples lie from their styles' centres.
            for (k, name) in cusgail_dataset::styles::STYLE_NAMES.iter().enumerate() {
                let share = expert.style.iter().filter(|&&s| s as usize == k + 1).count() as f64;
                scalars.push((format!("dc/expert_share_{name}"), share / expert.samples.max(1) as f64));
            }
            let distances = || rollout.style_distance.iter().map(|&d| d as f64);
            let distance_mean = distances().sum::<f64>() / n.max(1) as f64;
            let distance_variance = distances().map(|d| (d - distance_mean).powi(2)).sum::<f64>() / n.max(1) as f64;
            scalars.push(("dc/style_distance_mean".into(), distance_mean));
            scalars.push(("dc/style_distance_std".into(), distance_variance.sqrt()));
        }
        Ok(Some(
            [
                ("discriminator/d_expert".into(), discriminator.d_expert),
                ("discriminator/d_generated".into(), discriminator.d_generated),
                ("discriminator/accuracy".into(), discriminator.accuracy),
                ("discriminator/balance_penalty".into(), discriminator.penalty),
                ("discriminator/gradient_penalty".into(), discriminator.gradient_penalty),
                ("discriminator/cross_entropy".into(), discriminator.cross_entropy),
                ("discriminator/skipped".into(), f64::from(u8::from(skipped))),
                ("ppo/policy_loss".into(), ppo.policy_loss),
                ("ppo/value_loss".into(), ppo.value_loss),
                ("ppo/entropy".into(), ppo.entropy),
                ("ppo/std_acceleration".into(), ppo.std[0]),
                ("ppo/std_yaw_rate".into(), ppo.std[1]),
                ("ppo/approx_kl".into(), ppo.approx_kl),
                ("ppo/epochs".into(), update.ppo_epochs as f64),
                ("ppo/clip_fraction".into(), ppo.clip_fraction),
                ("ppo/explained_variance".into(), explained_variance(&values, &returns)),
                ("rollout/reward_mean".into(), reward_mean),
                ("rollout/reward_std".into(), reward_std),
                ("rollout/terminal_per_agent_episode".into(), terminal / agents.len().max(1) as f64),
                ("rollout/policy_lag".into(), lag),
            ]
            .into_iter()
            .chain(scalars)
            .collect(),
        ))
    }

    /// Feature `column` of every sample's newest frame in `observations` (raw, row-major).
    fn newest_frame_column(&self, observations: &[f32], column: usize) -> Vec<f32> {
        let frame = self.trainer.schema().features.len();
        let width = frame * self.trainer.schema().history_frames.max(1) as usize;
        observations.chunks_exact(width).map(|row| row[width - frame + column]).collect()
    }

    /// Whether the policy just published is validated: every
    /// `evaluation.every_iterations`, once past the BC warm start.
    fn validation_due(&self) -> bool {
        let (every, iteration) = (self.config.evaluation.every_iterations, self.trainer.counters.iteration);
        let adversarial = self.config.algorithm == Algorithm::Bc || iteration > self.config.bc_warm_start_iterations;
        self.validation.is_some() && adversarial && iteration.is_multiple_of(every)
    }

    fn validate(&mut self, weights: &PolicyWeights) -> anyhow::Result<Vec<(String, f64)>> {
        let validation = self.validation.as_mut().expect("validation_due checked it");
        let validated = validation.validate(weights)?;
        if validated.improved {
            tracing::info!(version = weights.version, loss = validated.loss, "best policy on validation so far");
        }
        self.note_best();
        Ok(validated.scalars)
    }

    /// Copies the best policy on validation into the status.
    fn note_best(&self) {
        if let Some((version, loss)) = self.validation.as_ref().and_then(Validation::best) {
            let mut status = self.experiment.status.lock().unwrap();
            status.best_policy_version = version;
            status.best_validation_loss = loss;
        }
    }

    /// Publishes the trained policy as the next version.
    fn publish(&mut self) -> anyhow::Result<Arc<PolicyWeights>> {
        self.trainer.counters.policy_version += 1;
        let version = self.trainer.counters.policy_version;
        let (stage, agents) = self.config.curriculum.at(self.trainer.counters.iteration);
        self.trainer.counters.curriculum_stage = stage;
        let mut weights = if self.config.algorithm == Algorithm::Bc {
            self.trainer.bc_weights(version)
        } else {
            self.trainer.policy_weights(version)
        };
        weights.controlled_agents = agents;
        weights.experiment = self.experiment.id.clone();
        weights.collision_avoidance = self.avoidance.clone().map(Box::new);
        weights.rollout_samples = self.config.rollout_samples_after(self.trainer.counters.iteration);
        weights.lockstep = crate::lockstep::announcement(self.config, self.trainer.counters.iteration);
        // The actors get the weights from the hub; the file is for people
        // and tools, so a disk that is full does not stop training.
        if let Err(error) =
            cusgail_dataset::atomic::write_file(&self.experiment.weights_path(), &weights.encode_to_vec())
        {
            self.note_write_failure("weights file", &error.into());
        }
        let weights = Arc::new(weights);
        self.hub.send_replace(Some(weights.clone()));
        let mut status = self.experiment.status.lock().unwrap();
        status.policy_version = version;
        status.controlled_agents = agents;
        // From the first publication on, also after a resume, the status
        // names the iteration the weights come from.
        status.iteration = self.trainer.counters.iteration;
        status.env_steps = self.trainer.counters.env_steps;
        Ok(weights)
    }

    fn report(&mut self, mut scalars: Vec<(String, f64)>, iteration_s: f64) {
        let counters = self.trainer.counters.clone();
        let elapsed = self.started.elapsed().as_secs_f64();
        // This run's rate: a resumed experiment's earlier steps do not count.
        let steps_per_s = (counters.env_steps - self.env_steps_at_start) as f64 / elapsed.max(1e-9);
        scalars.push(("perf/env_steps_per_s".into(), steps_per_s));
        // This iteration's own rate: its steps over the time since the
        // previous report (sampling, update, publishing, validation, and the
        // previous iteration's checkpoint).
        let (last_at, last_steps) = std::mem::replace(&mut self.last_report, (Instant::now(), counters.env_steps));
        let since = last_at.elapsed().as_secs_f64();
        scalars.push((
            "perf/iteration_env_steps_per_s".into(),
            (counters.env_steps - last_steps) as f64 / since.max(1e-9),
        ));
        scalars.push(("perf/iteration_s".into(), iteration_s));
        let status = self.experiment.status();
        scalars.push(("curriculum/controlled_agents".into(), status.controlled_agents as f64));
        scalars.push(("io/write_failures".into(), status.write_failures as f64));
        // CIL: what each branch has been trained on so far.
        for (branch, &samples) in counters.branch_samples.iter().enumerate() {
            let name = cusgail_sim::road::Command::name_of(branch as u32);
            scalars.push((format!("cil/samples_{name}"), samples as f64));
        }
        let step = counters.iteration as i64;
        let pairs: Vec<(&str, f64)> = scalars.iter().map(|(t, v)| (t.as_str(), *v)).collect();
        // Like the weights file, the event file is for people: a full disk
        // does not stop training (the metrics stream carries on).
        if let Err(error) = self.events.scalars(step, &pairs) {
            self.note_write_failure("TensorBoard events", &error.into());
        }
        // Iteration and env steps went into the status with the weights (publish).
        self.experiment.status.lock().unwrap().env_steps_per_second = steps_per_s;
        let line: Vec<String> = scalars.iter().map(|(t, v)| format!("{t}={v:.4}")).collect();
        tracing::info!(
            experiment = %self.experiment.id,
            iteration = counters.iteration,
            env_steps = counters.env_steps,
            "{}",
            line.join(" ")
        );
        let _ = self.experiment.metrics.send(MetricsUpdate {
            id: self.experiment.id.clone(),
            iteration: counters.iteration,
            wall_time_unix_s: unix_now(),
            scalars: scalars.into_iter().map(|(tag, value)| Scalar { tag, value }).collect(),
        });
    }

    /// Logs a file that could not be written and counts it in the status
    /// (`write_failures`, `last_write_error`) and the metrics.
    fn note_write_failure(&self, what: &str, error: &anyhow::Error) {
        tracing::error!(experiment = %self.experiment.id, "{what} not written: {error:#}");
        let mut status = self.experiment.status.lock().unwrap();
        status.write_failures += 1;
        status.last_write_error = format!("{what}: {error:#}");
    }

    fn checkpoint(&mut self) -> anyhow::Result<PathBuf> {
        let path = self.trainer.save(&self.experiment.out_dir.join("checkpoints"))?;
        tracing::info!(path = %path.display(), "checkpoint written");
        Ok(path)
    }
}

/// Waits until replay holds data (its layout is known), or stop.
fn wait_for_layout(experiment: &ExperimentHandle, replay: &ReplayConnection) -> anyhow::Result<StreamHeader> {
    loop {
        if let Some(layout) = replay.layout()? {
            return Ok(layout);
        }
        if experiment.stop_requested() {
            bail!("stopped before replay held any data");
        }
        tracing::info!("waiting for replay to hold expert data");
        std::thread::sleep(Duration::from_secs(1));
    }
}

/// Share of an expert batch that DSD synthesized (`[dsd] weight` at work).
fn synthesized_share(expert: &TrajectoryChunk) -> f64 {
    expert.synthesized.iter().filter(|&&s| s).count() as f64 / expert.samples.max(1) as f64
}

/// Labels (style, command, latent code) as the int64 tensor the networks index with.
pub(crate) fn ids(values: &[u32], device: tch::Device) -> Tensor {
    Tensor::from_slice(&values.iter().map(|&v| v as i64).collect::<Vec<_>>()).to_device(device)
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    Vec::try_from(&t.to_device(tch::Device::Cpu).to_kind(Kind::Float).flatten(0, -1)).expect("f32 tensor")
}

/// 1 − Var(R − V) / Var(R): how much of the returns the critic explains.
fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let n = returns.len().max(1) as f64;
    let mean = |x: &mut dyn Iterator<Item = f64>| x.sum::<f64>() / n;
    let r_mean = mean(&mut returns.iter().map(|&r| r as f64));
    let r_var = mean(&mut returns.iter().map(|&r| (r as f64 - r_mean).powi(2)));
    let diff: Vec<f64> = returns.iter().zip(values).map(|(&r, &v)| (r - v) as f64).collect();
    let d_mean = diff.iter().sum::<f64>() / n;
    let d_var = diff.iter().map(|d| (d - d_mean).powi(2)).sum::<f64>() / n;
    if r_var > 0.0 { 1.0 - d_var / r_var } else { 0.0 }
}
