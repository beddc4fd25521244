//! The evaluation table of an experiment's policy on the test segment: the
//! actors' own evaluation (`cusgail_policy::evaluate`: deterministic actions,
//! every metric of design §5 per agent count, one implementation), run here
//! on the published weights, with the oracle row of the expert data itself
//! (agents = 0) and an MCAP recording of the rollouts for Foxglove; and the
//! validation during training that keeps a run's best policy.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use cusgail_dataset::SceneRecorder;
use cusgail_dataset::atomic::write_file;
use cusgail_policy::avoidance::{CollisionAvoidance, StateLibrary};
use cusgail_policy::env::ExpertScenes;
use cusgail_policy::evaluate::{EvalConfig, evaluate as evaluate_policy, json, oracle_row, validation_loss};
use cusgail_policy::policy::Policy;
use cusgail_proto::cusgail::v1::{EvaluateRequest, EvaluateResponse, EvaluationRow, PolicyWeights};
use prost::Message;

use crate::handle::ExperimentHandle;

/// Answers `Control/Evaluate`: evaluates `latest`, or with `request.best`
/// the best policy on validation when there is one.
pub fn evaluate_request(
    experiment: &ExperimentHandle,
    latest: &PolicyWeights,
    request: &EvaluateRequest,
) -> anyhow::Result<EvaluateResponse> {
    let best = if request.best { read_best(&experiment.out_dir)? } else { None };
    let best_on_validation = best.is_some();
    let weights = best.as_ref().unwrap_or(latest);
    let defaults = &experiment.config.evaluation;
    let data = if request.scenario.is_empty() { defaults.data.as_str() } else { request.scenario.as_str() };
    anyhow::ensure!(!data.is_empty(), "no test data: set evaluation.data in the experiment, or name a data set");
    let scenes = ExpertScenes::load(Path::new(data)).with_context(|| format!("loading {data}"))?;
    let policy = Policy::from_weights(weights).context("the published weights do not load")?;
    let counts = if request.agent_counts.is_empty() { &defaults.agent_counts } else { &request.agent_counts };
    let config = EvalConfig {
        agent_counts: counts.iter().map(|&a| a as usize).collect(),
        episodes: if request.episodes == 0 { defaults.episodes } else { request.episodes } as usize,
        seed: experiment.config.evaluation.seed,
        realism_rollouts: request.realism_rollouts.unwrap_or(defaults.realism_rollouts).min(64) as usize,
        ..Default::default()
    };
    let mut avoidance = mechanism(weights, experiment.avoidance_library.get())?;
    let name = evaluation_name(weights.version, data, &defaults.data);
    let recording = experiment.out_dir.join(format!("{name}.mcap"));
    let mut recorder = SceneRecorder::create(&recording, &scenes.scenario().road, 0.0)?;
    let rows = evaluate_policy(&policy, &scenes, &config, Some(&mut recorder), avoidance.as_mut())?;
    recorder.finish()?;
    let oracle = oracle_row(&scenes, &config);
    let table = json(&rows, Some(&oracle));
    write_file(
        &experiment.out_dir.join(format!("{name}.json")),
        &serde_json::to_vec_pretty(&table).expect("serialisable"),
    )?;
    Ok(EvaluateResponse {
        scenario: data.to_string(),
        policy_version: weights.version,
        rows: rows.into_iter().chain(std::iter::once(oracle)).collect(),
        recording: recording.display().to_string(),
        best_on_validation,
    })
}

/// The stem of an evaluation's table and recording: `evaluation-v<N>` on
/// the experiment's test data, `evaluation-v<N>-<data set stem>` on other
/// data, so that evaluating one version on several roads keeps each.
fn evaluation_name(version: u64, data: &str, test_data: &str) -> String {
    if data == test_data {
        return format!("evaluation-v{version}");
    }
    let stem = Path::new(data).file_stem().map_or_else(|| "data".into(), |s| s.to_string_lossy());
    format!("evaluation-v{version}-{stem}")
}

/// The collision-avoidance mechanism `weights` drive with, over `library`;
/// None for weights without one.
fn mechanism(
    weights: &PolicyWeights,
    library: Option<&Arc<StateLibrary>>,
) -> anyhow::Result<Option<CollisionAvoidance>> {
    match (weights.collision_avoidance.as_deref(), library) {
        (None, _) => Ok(None),
        (Some(settings), Some(library)) => {
            CollisionAvoidance::from_proto(settings, library.clone()).map(Some).map_err(anyhow::Error::msg)
        }
        (Some(_), None) => bail!(
            "policy v{} drives with the collision-avoidance mechanism, whose state library is not built yet",
            weights.version
        ),
    }
}

/// The run's best policy on validation, if it has one.
fn read_best(out_dir: &Path) -> anyhow::Result<Option<PolicyWeights>> {
    let path = best_weights_path(out_dir);
    match std::fs::read(&path) {
        Ok(bytes) => PolicyWeights::decode(bytes.as_slice())
            .map(Some)
            .with_context(|| format!("{}: not an encoded PolicyWeights message", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// Where the best policy of a run is kept, beside `weights-latest.pb`.
pub fn best_weights_path(out_dir: &Path) -> PathBuf {
    out_dir.join("weights-best.pb")
}

/// The validation of an experiment's policies during training: the held-out
/// scenes, loaded once, and the best policy so far.
pub struct Validation {
    scenes: ExpertScenes,
    /// The collision-avoidance mechanism's library, when the experiment has one.
    library: Option<Arc<StateLibrary>>,
    config: EvalConfig,
    out_dir: PathBuf,
    best: Option<(u64, f64)>,
}

/// One validation: its loss and the table's headline numbers, as scalars.
pub struct Validated {
    pub loss: f64,
    pub improved: bool,
    pub scalars: Vec<(String, f64)>,
}

impl Validation {
    /// Loads `experiment`'s validation data; None when it has none. A best
    /// policy left by an earlier run of the same experiment (resume) is
    /// picked up with its loss. Policies that carry the collision-avoidance
    /// mechanism drive with it over the experiment's state library.
    pub fn load(experiment: &ExperimentHandle) -> anyhow::Result<Option<Self>> {
        let settings = &experiment.config.evaluation;
        if settings.every_iterations == 0 {
            return Ok(None);
        }
        if settings.validation_data.is_empty() {
            tracing::warn!("evaluation.every_iterations is set but evaluation.validation_data is not: no validation");
            return Ok(None);
        }
        let data = &settings.validation_data;
        let scenes = ExpertScenes::load(Path::new(data)).with_context(|| format!("loading validation data {data}"))?;
        let config = EvalConfig {
            agent_counts: settings.agent_counts.iter().map(|&a| a as usize).collect(),
            episodes: settings.episodes as usize,
            seed: experiment.config.evaluation.seed,
            // The pick of the best policy reads the papers' metrics only.
            realism_rollouts: 0,
            ..Default::default()
        };
        let out_dir = experiment.out_dir.clone();
        let library = experiment.avoidance_library.get().cloned();
        let mut validation = Self { scenes, library, config, out_dir, best: None };
        if let Some(weights) = read_best(&validation.out_dir)? {
            let rows = validation.rows(&weights)?;
            validation.best = Some((weights.version, validation_loss(&rows)));
        }
        Ok(Some(validation))
    }

    /// The table of `weights` on the validation scenes.
    fn rows(&self, weights: &PolicyWeights) -> anyhow::Result<Vec<EvaluationRow>> {
        let policy = Policy::from_weights(weights).context("the published weights do not load")?;
        let mut avoidance = mechanism(weights, self.library.as_ref())?;
        Ok(evaluate_policy(&policy, &self.scenes, &self.config, None, avoidance.as_mut())?)
    }

    /// The best policy so far: (version, validation loss).
    pub fn best(&self) -> Option<(u64, f64)> {
        self.best
    }

    /// Validates `weights`; when it beats the best so far, it becomes
    /// `weights-best.pb` (written atomically).
    pub fn validate(&mut self, weights: &PolicyWeights) -> anyhow::Result<Validated> {
        let rows = self.rows(weights)?;
        let loss = validation_loss(&rows);
        let improved = loss.is_finite() && self.best.is_none_or(|(_, best)| loss < best);
        if improved {
            write_file(&best_weights_path(&self.out_dir), &weights.encode_to_vec())?;
            self.best = Some((weights.version, loss));
        }
        let mean = |field: fn(&EvaluationRow) -> f64| rows.iter().map(field).sum::<f64>() / rows.len().max(1) as f64;
        let scalars = vec![
            ("validation/loss".to_string(), loss),
            ("validation/collision_rate".to_string(), mean(|r| r.cr)),
            ("validation/off_road_rate".to_string(), mean(|r| r.off_road_rate)),
            ("validation/rmse_10s".to_string(), mean(|r| r.rmse_at_horizon.last().copied().unwrap_or(f64::NAN))),
        ];
        let scalars = if self.library.is_some() && weights.collision_avoidance.is_some() {
            let trigger_rate = mean(|r| r.avoidance_trigger_rate.unwrap_or(0.0));
            scalars.into_iter().chain([("validation/avoidance_trigger_rate".to_string(), trigger_rate)]).collect()
        } else {
            scalars
        };
        Ok(Validated { loss, improved, scalars })
    }
}

#[cfg(test)]
mod tests {
    use super::evaluation_name;

    #[test]
    fn an_evaluation_on_other_data_is_named_after_it_and_the_test_datas_keeps_its_name() {
        assert_eq!(evaluation_name(7, "d/offramp-expert.mcap", "d/offramp-expert.mcap"), "evaluation-v7");
        assert_eq!(evaluation_name(7, "d/merge-expert.mcap", "d/offramp-expert.mcap"), "evaluation-v7-merge-expert");
    }
}
