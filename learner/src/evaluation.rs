//! The evaluation table of an experiment's policy on the test segment: the
//! actors' own evaluation (`cusgail_actor::evaluate`: deterministic actions,
//! every metric of design §5 per agent count, one implementation), run here
//! on the published weights, with the oracle row of the expert data itself
//! (agents = 0) and an MCAP recording of the rollouts for Foxglove.

use anyhow::Context;
use cusgail_actor::env::ExpertScenes;
use cusgail_actor::evaluate::{EvalConfig, evaluate as evaluate_policy, json, oracle_row};
use cusgail_actor::policy::Policy;
use cusgail_dataset::SceneRecorder;
use cusgail_proto::cusgail::v1::{EvaluateRequest, EvaluateResponse, PolicyWeights};

use crate::run::{Experiment, write_atomically};

pub fn evaluate(
    experiment: &Experiment,
    weights: &PolicyWeights,
    request: &EvaluateRequest,
) -> anyhow::Result<EvaluateResponse> {
    let defaults = &experiment.config.evaluation;
    let data = if request.scenario.is_empty() { defaults.data.as_str() } else { request.scenario.as_str() };
    anyhow::ensure!(!data.is_empty(), "no test data: set evaluation.data in the experiment, or name a data set");
    let scenes = ExpertScenes::load(std::path::Path::new(data)).with_context(|| format!("loading {data}"))?;
    let policy = Policy::from_weights(weights).context("the published weights do not load")?;
    let counts = if request.agent_counts.is_empty() { &defaults.agent_counts } else { &request.agent_counts };
    let config = EvalConfig {
        agent_counts: counts.iter().map(|&a| a as usize).collect(),
        episodes: if request.episodes == 0 { defaults.episodes } else { request.episodes } as usize,
        seed: experiment.config.seed,
        ..Default::default()
    };
    let recording = experiment.out_dir.join(format!("evaluation-v{}.mcap", weights.version));
    let mut recorder = SceneRecorder::create(&recording, &scenes.scenario().road, 0.0)?;
    let rows = evaluate_policy(&policy, &scenes, &config, Some(&mut recorder))?;
    recorder.finish()?;
    let oracle = oracle_row(&scenes, &config);
    let table = json(&rows, Some(&oracle));
    write_atomically(
        &experiment.out_dir.join(format!("evaluation-v{}.json", weights.version)),
        &serde_json::to_vec_pretty(&table).expect("serialisable"),
    )?;
    Ok(EvaluateResponse {
        scenario: data.to_string(),
        policy_version: weights.version,
        rows: rows.into_iter().chain(std::iter::once(oracle)).collect(),
        recording: recording.display().to_string(),
    })
}
