//! Evaluation: a policy driving N vehicles of expert scenes, measured with
//! the simulation's metrics (design §5) against each agent's own expert from
//! the same start, for each agent count, plus the oracle row of the expert
//! data itself; printed in the shape of seed 000's Tables 3–6.
//!
//! Actions are the policy's means (deterministic), and every (agent count,
//! episode) draws from its own seeded stream, so a seed gives the same table
//! and the oracle is measured on exactly the episodes the policy drove.
//! What this module must not do: define a metric (they live in
//! `cusgail_sim::metrics`, once).

use crate::avoidance::CollisionAvoidance;
use crate::env::{
    AgentEnd, Batch, Env, EnvConfig, ExpertScenes, ExpertWindow, PolicyMismatch, StepResult, check_policy, check_styles,
};
use crate::policy::{Policy, PolicyError, PolicyOutput, Scratch, deterministic};
use crate::realism::realism_row;
use cusgail_dataset::{DatasetError, SceneRecorder, VehicleBox};
use cusgail_proto::cusgail::v1::{self as pb, EvaluationRow};
use cusgail_sim::metrics::{
    AgentOutcome, AgentRun, FrameSample, RMSE_HORIZONS_S, is_hard_brake, macro_metrics, micro_metrics,
};
use cusgail_sim::rng::Rng;
use cusgail_sim::traffic::{DT, DepartureReason};
use std::collections::{BTreeMap, HashMap};

/// Agent counts of the papers' tables.
pub const DEFAULT_AGENT_COUNTS: [usize; 6] = [1, 5, 10, 20, 50, 100];
/// Simulated time between two episodes in a recording, s.
const RECORDING_GAP_S: f64 = 2.0;

/// What to evaluate.
#[derive(Clone, Debug)]
pub struct EvalConfig {
    pub agent_counts: Vec<usize>,
    /// Episodes per agent count.
    pub episodes: usize,
    pub seed: u64,
    pub horizon_steps: usize,
    /// Stochastic rollouts per episode for the realism score (0: not measured).
    pub realism_rollouts: usize,
}

/// Rollouts per episode of the realism score unless configured.
pub const DEFAULT_REALISM_ROLLOUTS: usize = 16;

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            agent_counts: DEFAULT_AGENT_COUNTS.to_vec(),
            episodes: 10,
            seed: 1,
            horizon_steps: crate::env::DEFAULT_HORIZON_STEPS,
            realism_rollouts: DEFAULT_REALISM_ROLLOUTS,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    #[error(transparent)]
    Mismatch(#[from] PolicyMismatch),
    #[error("policy inference: {0}")]
    Policy(#[from] PolicyError),
    #[error("recording the rollouts: {0}")]
    Recording(#[from] DatasetError),
    #[error(
        "CIL branch {command} ({name}) had no training samples, yet the evaluated road needs it: \
         train on data whose roads give that command (e.g. local mode's default training roads)"
    )]
    UntrainedBranch { command: u32, name: String },
}

/// The stream of episode `episode` with `agents` agents: the env's seed, then
/// the generator that picks its start.
pub(crate) fn episode_stream(seed: u64, agents: usize, episode: usize) -> (u64, Rng) {
    let mut rng = Rng::new(seed).fork(((agents as u64) << 32) | episode as u64);
    (rng.next_u64(), rng)
}

/// One agent's episode beside its expert's.
struct Run {
    xy: Vec<[f64; 2]>,
    controls: Vec<[f64; 2]>,
    frames: Vec<FrameSample>,
    collided: bool,
    off_road: bool,
    expert: ExpertWindow,
    /// The latent code it drove with (InfoGAIL), if the policy has codes.
    latent: Option<u32>,
}

/// Runs `config.episodes` episodes per agent count with `policy`'s mean
/// actions and returns one row per count, in order. With `recorder`, every
/// rollout is recorded back to back (policy-driven vehicles in yellow);
/// with `avoidance`, the collision-avoidance mechanism corrects the
/// actions and each row reports how often it did.
pub fn evaluate(
    policy: &Policy,
    scenes: &ExpertScenes,
    config: &EvalConfig,
    mut recorder: Option<&mut SceneRecorder>,
    mut avoidance: Option<&mut CollisionAvoidance>,
) -> Result<Vec<EvaluationRow>, EvaluateError> {
    let architecture = policy.architecture();
    check_policy(policy, architecture.frames as usize)?;
    check_styles(policy, scenes)?;
    let env_config = EnvConfig {
        history_frames: architecture.frames as usize,
        horizon_steps: config.horizon_steps,
        latent_codes: architecture.latent_codes,
        record: true,
        style_distance: false,
    };
    let (mut batch, mut scratch, mut output) = (Batch::default(), Scratch::new(), PolicyOutput::default());
    let (mut actions, mut log_probs, mut results) = (Vec::new(), Vec::new(), Vec::<StepResult>::new());
    let mut triggered = Vec::new();
    let mut clock = 0.0;
    let mut rows = Vec::with_capacity(config.agent_counts.len());
    for &agents in &config.agent_counts {
        let mut runs = Vec::new();
        let mut driven = Vec::with_capacity(config.episodes);
        let (mut agent_steps, mut avoided_steps) = (0usize, 0usize);
        // Per CIL command: agent-steps, then collisions and departures from
        // the road under it (an agent's failure goes to its last command).
        let mut by_command: BTreeMap<u32, pb::CommandOutcomes> = BTreeMap::new();
        let mut last_command: HashMap<u32, u32> = HashMap::new();
        for episode in 0..config.episodes {
            last_command.clear();
            let (seed, mut rng) = episode_stream(config.seed, agents, episode);
            let mut env = Env::new(scenes, env_config, seed);
            env.reset(agents, &mut rng);
            let mut record = |env: &Env<'_>| match recorder.as_deref_mut() {
                Some(recorder) => record_frame(recorder, env, clock + env.steps() as f64 * DT),
                None => Ok(()),
            };
            record(&env)?;
            while !env.finished() {
                batch.clear();
                env.observe(&mut batch);
                if let Some(command) = policy.untrained_branch(&batch.commands) {
                    let name = cusgail_sim::road::Command::name_of(command);
                    return Err(EvaluateError::UntrainedBranch { command, name });
                }
                policy.forward(batch.input(), &mut scratch, &mut output)?;
                actions.resize(2 * batch.len(), 0.0);
                log_probs.resize(batch.len(), 0.0);
                deterministic(&output, &mut actions, &mut log_probs)?;
                if let Some(avoidance) = avoidance.as_deref_mut() {
                    avoided_steps += avoidance.apply(batch.input(), &output.mean, &mut actions, &mut triggered)?;
                }
                agent_steps += batch.len();
                for (&id, &command) in batch.agent_ids.iter().zip(&batch.commands) {
                    last_command.insert(id, command);
                    by_command.entry(command).or_default().agent_steps += 1;
                }
                results.clear();
                env.step(&actions, &mut results);
                record(&env)?;
            }
            clock += env.steps() as f64 * DT + RECORDING_GAP_S;
            driven.push(env.agents().len());
            for agent in env.agents() {
                let departed = |reason| agent.end == Some(AgentEnd::Departed(reason));
                if let Some(outcomes) = last_command.get(&agent.id).and_then(|c| by_command.get_mut(c)) {
                    outcomes.collisions += departed(DepartureReason::Collision) as u32;
                    outcomes.off_road += departed(DepartureReason::OffRoad) as u32;
                }
                runs.push(Run {
                    xy: agent.record.xy.clone(),
                    controls: agent.record.controls.clone(),
                    frames: agent.record.frames.clone(),
                    collided: departed(DepartureReason::Collision),
                    off_road: departed(DepartureReason::OffRoad),
                    expert: scenes.expert_window(agent.id, env.start_frame(), config.horizon_steps),
                    latent: (architecture.latent_codes > 0).then_some(agent.latent),
                });
            }
        }
        let mut row = row(agents as u32, &runs, &driven, architecture.latent_codes);
        row.avoidance_trigger_rate = avoidance.is_some().then(|| avoided_steps as f64 / agent_steps.max(1) as f64);
        if config.realism_rollouts > 0 {
            let realism = realism_row(
                policy,
                avoidance.as_deref_mut(),
                scenes,
                env_config,
                config.seed,
                agents,
                config.episodes,
                config.realism_rollouts,
            )?;
            row.realism = realism.policy.as_ref().map(|s| s.meta);
            row.realism_kinematic = realism.policy.as_ref().map(|s| s.kinematic);
            row.realism_interactive = realism.policy.as_ref().map(|s| s.interactive);
            row.realism_map = realism.policy.as_ref().map(|s| s.map);
            row.realism_ceiling = realism.ceiling.map(|s| s.meta);
            row.realism_experts = realism.experts.map(|s| s.meta);
            row.realism_constant_velocity = realism.constant_velocity.map(|s| s.meta);
            row.realism_idm_mobil = realism.idm_mobil.map(|s| s.meta);
        }
        row.by_command = (by_command.into_iter())
            .map(|(command, outcomes)| pb::CommandOutcomes {
                command: cusgail_sim::road::Command::name_of(command),
                ..outcomes
            })
            .collect();
        rows.push(row);
    }
    Ok(rows)
}

/// The expert data's own row on the episodes [`evaluate`] runs with
/// `config`: each agent replaced by its expert (so RMSE, MCE and Fréchet
/// are 0), macro metrics from the expert frames. Its `agents` is 0.
pub fn oracle_row(scenes: &ExpertScenes, config: &EvalConfig) -> EvaluationRow {
    let mut runs = Vec::new();
    let mut driven = Vec::new();
    for &agents in &config.agent_counts {
        for episode in 0..config.episodes {
            let (_, mut rng) = episode_stream(config.seed, agents, episode);
            let start = scenes.pick(agents, config.horizon_steps, &mut rng);
            driven.push(start.agents.len());
            for id in start.agents {
                let expert = scenes.expert_window(id, start.frame, config.horizon_steps);
                runs.push(Run {
                    xy: expert.xy.clone(),
                    controls: expert.controls.clone(),
                    frames: expert.frames.clone(),
                    collided: expert.collided,
                    off_road: expert.off_road,
                    expert,
                    latent: None,
                });
            }
        }
    }
    row(0, &runs, &driven, 0)
}

fn record_frame(recorder: &mut SceneRecorder, env: &Env<'_>, time: f64) -> Result<(), DatasetError> {
    let sim = env.simulation();
    let road = sim.road();
    let boxes = sim.vehicles().iter().map(|v| {
        let m = &v.motion;
        let (x, y) = road.reference.to_world(m.s, m.d);
        VehicleBox {
            x,
            y,
            heading: road.reference.pose_at(m.s).heading + m.heading,
            length: v.length,
            width: v.width,
            style: v.style,
            wrong_way: v.wrong_way,
            controlled: v.controlled,
        }
    });
    recorder.frame(road, time, boxes)
}

/// The row of `runs`, whose episodes drove `driven` agents each.
fn row(agents: u32, runs: &[Run], driven: &[usize], latent_codes: u32) -> EvaluationRow {
    let agent_runs: Vec<AgentRun<'_>> = runs
        .iter()
        .map(|r| AgentRun {
            agent_xy: &r.xy,
            expert_xy: &r.expert.xy,
            agent_controls: &r.controls,
            expert_controls: &r.expert.controls,
        })
        .collect();
    let micro = micro_metrics(&agent_runs, DT);
    let outcomes: Vec<AgentOutcome> = runs
        .iter()
        .map(|r| AgentOutcome {
            collided: r.collided,
            off_road: r.off_road,
            steps: r.controls.len(),
            hard_brake_steps: r.controls.iter().filter(|c| is_hard_brake(c[0])).count(),
        })
        .collect();
    let frames: Vec<FrameSample> = runs.iter().flat_map(|r| r.frames.iter().copied()).collect();
    let macros = macro_metrics(&outcomes, &frames);
    let value = |v: Option<f64>| v.unwrap_or(f64::NAN);
    let mut agents_per_latent_code = vec![0; latent_codes as usize];
    for code in runs.iter().filter_map(|r| r.latent) {
        agents_per_latent_code[code as usize] += 1;
    }
    EvaluationRow {
        agents,
        rmse_at_horizon: micro.rmse_at_horizon_s.iter().map(|&(_, rmse)| value(rmse)).collect(),
        rmse_episode: value(micro.rmse_episode),
        mce: value(micro.mce),
        frechet: value(micro.frechet),
        travelled_distance: value(micro.travelled_distance_agent),
        tsr: macros.tsr,
        cr: macros.cr,
        off_road_rate: macros.off_road_rate,
        hard_brake_rate: macros.hard_brake_rate,
        th: value(macros.th),
        afs: value(macros.afs),
        agents_per_latent_code,
        avoidance_trigger_rate: None,
        by_command: Vec::new(),
        rmse_episode_normalised: value(micro.rmse_episode_normalised),
        agents_driven_min: driven.iter().copied().min().unwrap_or(0) as u32,
        agents_driven_mean: driven.iter().sum::<usize>() as f64 / driven.len().max(1) as f64,
        ..Default::default()
    }
}

/// Whether `row` drove fewer agents in some episode than its count asks.
pub fn capped(row: &EvaluationRow) -> bool {
    row.agents > 0 && row.agents_driven_min < row.agents
}

/// The rows (and the oracle) as two tables, microscopic then macroscopic,
/// in the shape of seed 000's Tables 3–6; a missing value prints as `-`.
pub fn table(rows: &[EvaluationRow], oracle: Option<&EvaluationRow>) -> String {
    let cell = |v: f64| if v.is_finite() { format!("{v:>8.3}") } else { format!("{:>8}", "-") };
    // A count some scene could not fill is starred; the section below says what was driven.
    let label = |r: &EvaluationRow, is_oracle: bool| match (is_oracle, capped(r)) {
        (true, _) => "oracle".to_string(),
        (false, true) => format!("{}*", r.agents),
        (false, false) => r.agents.to_string(),
    };
    let all: Vec<(&EvaluationRow, bool)> = rows.iter().map(|r| (r, false)).chain(oracle.map(|r| (r, true))).collect();
    let mut out = String::from("Microscopic (per agent against its expert; RMSE in m)\n");
    out += &format!("{:>7}", "agents");
    for h in RMSE_HORIZONS_S {
        out += &format!("{:>8}", format!("@{h}s"));
    }
    out += &format!("{:>8}{:>8}{:>8}{:>8}{:>8}\n", "episode", "nRMSE", "MCE", "Fréchet", "travel");
    for &(r, is_oracle) in &all {
        out += &format!("{:>7}", label(r, is_oracle));
        for h in 0..RMSE_HORIZONS_S.len() {
            out += &cell(r.rmse_at_horizon.get(h).copied().unwrap_or(f64::NAN));
        }
        out += &[r.rmse_episode, r.rmse_episode_normalised, r.mce, r.frechet, r.travelled_distance].map(cell).concat();
        out += "\n";
    }
    out += "\nMacroscopic (rates of controlled agents; TH in s, AFS in m/s)\n";
    out += &format!("{:>7}{:>8}{:>8}{:>8}{:>8}{:>8}{:>8}\n", "agents", "TSR", "CR", "offroad", "hardbrk", "TH", "AFS");
    for &(r, is_oracle) in &all {
        out += &format!("{:>7}", label(r, is_oracle));
        out += &[r.tsr, r.cr, r.off_road_rate, r.hard_brake_rate, r.th, r.afs].map(cell).concat();
        out += "\n";
    }
    if rows.iter().any(capped) {
        out += "\n* Fewer agents than asked: the scenes held too few vehicles (agents driven per episode)\n";
        for r in rows.iter().filter(|r| capped(r)) {
            out += &format!("{:>7}  least {}, mean {:.1}\n", r.agents, r.agents_driven_min, r.agents_driven_mean);
        }
    }
    if rows.iter().any(|r| r.realism.is_some()) {
        out += "\nRealism (likelihood of the logged vehicles under the policy's rollouts; ceiling: the log as \
                its own rollouts; experts: against other episodes' experts; constv: the constant-velocity floor; idm: \
                IDM+MOBIL drivers in the agents' place)\n";
        out += &format!(
            "{:>7}{:>8}{:>8}{:>8}{:>8}{:>8}{:>8}{:>8}{:>8}\n",
            "agents", "score", "kinem", "inter", "map", "ceiling", "experts", "constv", "idm"
        );
        for r in rows {
            let values = [
                r.realism,
                r.realism_kinematic,
                r.realism_interactive,
                r.realism_map,
                r.realism_ceiling,
                r.realism_experts,
                r.realism_constant_velocity,
                r.realism_idm_mobil,
            ];
            out += &format!("{:>7}", label(r, false));
            out += &values.map(|v| cell(v.unwrap_or(f64::NAN))).concat();
            out += "\n";
        }
    }
    if rows.iter().any(|r| r.avoidance_trigger_rate.is_some()) {
        out += "\nCollision avoidance (share of agent-steps driven by the state library)\n";
        for r in rows {
            out += &format!("{:>7}{}\n", r.agents, cell(r.avoidance_trigger_rate.unwrap_or(f64::NAN)));
        }
    }
    if rows.iter().any(|r| !r.agents_per_latent_code.is_empty()) {
        out += "\nLatent codes (InfoGAIL: agents that drove with each code)\n";
        for r in rows {
            let counts: Vec<String> =
                r.agents_per_latent_code.iter().enumerate().map(|(code, n)| format!("{code}: {n}")).collect();
            out += &format!("{:>7}  {}\n", r.agents, counts.join(", "));
        }
    }
    out
}

/// Position RMSE at 10 s that weighs as much, in the validation loss, as
/// every agent failing (colliding or leaving the road).
pub const VALIDATION_RMSE_SCALE_M: f64 = 100.0;

/// The validation loss of an evaluation table (lower is better): the mean
/// over agent counts of
///
/// L = CR + off-road rate + RMSE@10 s / [`VALIDATION_RMSE_SCALE_M`]
///
/// so 10 m less position error at 10 s is worth 10 % fewer failing agents
/// (the RMSE already holds failed agents where they ended). A count whose
/// RMSE at 10 s is missing falls back to its episode RMSE; NaN when no row
/// has either.
pub fn validation_loss(rows: &[EvaluationRow]) -> f64 {
    let per_count: Vec<f64> = rows
        .iter()
        .filter_map(|row| {
            let rmse = row.rmse_at_horizon.last().copied().filter(|r| r.is_finite()).or(Some(row.rmse_episode))?;
            rmse.is_finite().then(|| row.cr + row.off_road_rate + rmse / VALIDATION_RMSE_SCALE_M)
        })
        .collect();
    if per_count.is_empty() { f64::NAN } else { per_count.iter().sum::<f64>() / per_count.len() as f64 }
}

/// The rows and the oracle as JSON (`{"rmse_horizons_s": [...], "rows":
/// [...], "oracle": {...}, "validation_loss": ...}`, each row's
/// `rmse_at_horizon` in the order of `rmse_horizons_s`), missing values as
/// `null`.
pub fn json(rows: &[EvaluationRow], oracle: Option<&EvaluationRow>) -> serde_json::Value {
    let number = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
    let object = |r: &EvaluationRow| {
        serde_json::json!({
            "agents": r.agents,
            "rmse_at_horizon": r.rmse_at_horizon.iter().map(|&v| number(v)).collect::<Vec<_>>(),
            "rmse_episode": number(r.rmse_episode),
            "rmse_episode_normalised": number(r.rmse_episode_normalised),
            "agents_driven_min": r.agents_driven_min,
            "agents_driven_mean": number(r.agents_driven_mean),
            "realism": r.realism.map(number),
            "realism_kinematic": r.realism_kinematic.map(number),
            "realism_interactive": r.realism_interactive.map(number),
            "realism_map": r.realism_map.map(number),
            "realism_ceiling": r.realism_ceiling.map(number),
            "realism_experts": r.realism_experts.map(number),
            "realism_constant_velocity": r.realism_constant_velocity.map(number),
            "realism_idm_mobil": r.realism_idm_mobil.map(number),
            "mce": number(r.mce),
            "frechet": number(r.frechet),
            "travelled_distance": number(r.travelled_distance),
            "tsr": number(r.tsr),
            "cr": number(r.cr),
            "off_road_rate": number(r.off_road_rate),
            "hard_brake_rate": number(r.hard_brake_rate),
            "th": number(r.th),
            "afs": number(r.afs),
            "agents_per_latent_code": r.agents_per_latent_code,
            "avoidance_trigger_rate": r.avoidance_trigger_rate.map(number),
            "by_command": r.by_command.iter().map(|c| serde_json::json!({
                "command": c.command,
                "agent_steps": c.agent_steps,
                "collisions": c.collisions,
                "off_road": c.off_road,
            })).collect::<Vec<_>>(),
        })
    };
    serde_json::json!({
        "rmse_horizons_s": RMSE_HORIZONS_S,
        "rows": rows.iter().map(object).collect::<Vec<_>>(),
        "oracle": oracle.map(object),
        "validation_loss": number(validation_loss(rows)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{random_policy, scenes};

    fn config(agent_counts: Vec<usize>, episodes: usize) -> EvalConfig {
        EvalConfig { agent_counts, episodes, seed: 7, horizon_steps: 100, realism_rollouts: 0 }
    }

    #[test]
    fn a_count_the_scenes_cannot_fill_is_reported_with_what_was_driven() {
        let scenes = scenes();
        let policy = random_policy(2, 0.3, 1);
        let config = config(vec![3, 400], 2);
        let rows = evaluate(&policy, scenes, &config, None, None).unwrap();
        assert_eq!((rows[0].agents_driven_min, rows[0].agents_driven_mean), (3, 3.0));
        assert!(!capped(&rows[0]));
        let full = &rows[1];
        assert!(capped(full) && full.agents_driven_min > 3 && full.agents_driven_min < 400, "{full:?}");
        assert!(full.agents_driven_mean >= f64::from(full.agents_driven_min) && full.agents_driven_mean < 400.0);
        let text = table(&rows, None);
        assert!(text.contains("\n   400*") && !text.contains("3*"), "{text}");
        assert!(text.contains(&format!("    400  least {}, mean", full.agents_driven_min)), "{text}");
        let report = json(&rows, None);
        assert_eq!(report["rows"][1]["agents_driven_min"], full.agents_driven_min);
    }

    #[test]
    fn realism_is_scored_beside_its_ceiling_and_floor_when_asked() {
        let scenes = scenes();
        let policy = random_policy(2, 0.3, 1);
        let rows = evaluate(&policy, scenes, &config(vec![2], 2), None, None).unwrap();
        assert_eq!(rows[0].realism, None, "not asked");
        let config = EvalConfig { realism_rollouts: 3, ..config(vec![2], 2) };
        let rows = evaluate(&policy, scenes, &config, None, None).unwrap();
        let r = &rows[0];
        for value in [
            r.realism,
            r.realism_kinematic,
            r.realism_interactive,
            r.realism_map,
            r.realism_ceiling,
            r.realism_constant_velocity,
            r.realism_idm_mobil,
        ] {
            assert!(value.is_some_and(|v| v > 0.0 && v <= 1.0), "{r:?}");
        }
        let text = table(&rows, None);
        assert!(text.contains("Realism (likelihood"), "{text}");
        assert!(json(&rows, None)["rows"][0]["realism_ceiling"].as_f64().is_some());
    }

    #[test]
    fn one_row_per_agent_count_with_rates_in_range_and_a_recording() {
        let scenes = scenes();
        let policy = random_policy(2, 0.3, 1);
        let config = config(vec![1, 3], 2);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("eval.mcap");
        let mut recorder = SceneRecorder::create(&path, &scenes.scenario().road, 0.0).unwrap();
        let rows = evaluate(&policy, scenes, &config, Some(&mut recorder), None).unwrap();
        recorder.finish().unwrap();
        assert_eq!(rows.iter().map(|r| r.agents).collect::<Vec<_>>(), vec![1, 3]);
        for r in &rows {
            for rate in [r.tsr, r.cr, r.off_road_rate, r.hard_brake_rate] {
                assert!((0.0..=1.0).contains(&rate), "{r:?}");
            }
            assert_eq!(r.rmse_at_horizon.len(), RMSE_HORIZONS_S.len());
            assert!(r.rmse_at_horizon[0].is_finite() && r.rmse_episode.is_finite() && r.mce.is_finite(), "{r:?}");
            // Every failure is put to a command, and every agent-step.
            let episodes_agents = (config.episodes * r.agents as usize) as f64;
            let collisions: u32 = r.by_command.iter().map(|c| c.collisions).sum();
            let off_road: u32 = r.by_command.iter().map(|c| c.off_road).sum();
            assert!((collisions as f64 - r.cr * episodes_agents).abs() < 1e-9, "{r:?}");
            assert!((off_road as f64 - r.off_road_rate * episodes_agents).abs() < 1e-9, "{r:?}");
            assert!(!r.by_command.is_empty() && r.by_command.iter().all(|c| c.agent_steps > 0), "{r:?}");
        }
        // Compared as text: a missing value is NaN, which equals nothing.
        let again = evaluate(&policy, scenes, &config, None, None).unwrap();
        assert_eq!(format!("{again:?}"), format!("{rows:?}"), "a seed gives the same table");
        let oracle = oracle_row(scenes, &config);
        assert_eq!((oracle.agents, oracle.rmse_episode, oracle.mce, oracle.frechet), (0, 0.0, 0.0, 0.0));
        assert_eq!((oracle.rmse_episode_normalised, oracle.agents_driven_min), (0.0, 1));
        assert!(oracle.afs > 5.0 && oracle.th.is_finite(), "{oracle:?}");
        let text = table(&rows, Some(&oracle));
        assert_eq!(text.lines().filter(|l| l.trim_start().starts_with("oracle")).count(), 2, "{text}");
        let report = json(&rows, Some(&oracle));
        assert_eq!(report["rows"].as_array().unwrap().len(), 2);
        assert_eq!(report["oracle"]["mce"], 0.0);
        assert_eq!(report["rows"][0]["by_command"].as_array().unwrap().len(), rows[0].by_command.len());
        // The recording holds the road and one frame per step of every episode.
        let bytes = std::fs::read(&path).unwrap();
        let topics: Vec<String> =
            mcap::MessageStream::new(&bytes).unwrap().map(|m| m.unwrap().channel.topic.clone()).collect();
        assert!(topics.iter().all(|t| t == cusgail_dataset::topics::SCENE));
        assert!(topics.len() > 1 + 2 * 2 * 10, "{} scene messages", topics.len());
    }

    #[test]
    fn a_branch_that_never_trained_is_refused_by_name() {
        let mut weights = crate::testing::random_weights(2, 0.3, 1);
        let diverge = cusgail_sim::road::Command::DivergeZone as usize;
        weights.branch_samples[diverge] = 0;
        let policy = Policy::from_weights(&weights).unwrap();
        // Enough episodes that some agent passes the off-ramp's diverge zone.
        let error = evaluate(&policy, scenes(), &config(vec![10], 3), None, None).unwrap_err();
        assert!(
            matches!(&error, EvaluateError::UntrainedBranch { command: 5, name } if name == "diverge_zone"),
            "{error}"
        );
        assert!(error.to_string().contains("diverge_zone"));
        // Weights that do not count their branches cannot say a branch trained.
        weights.branch_samples.clear();
        let policy = Policy::from_weights(&weights).unwrap();
        assert!(matches!(
            evaluate(&policy, scenes(), &config(vec![1], 1), None, None),
            Err(EvaluateError::UntrainedBranch { .. })
        ));
        weights.branch_samples = vec![1; 3];
        assert!(matches!(Policy::from_weights(&weights), Err(PolicyError::BranchSamples { got: 3, branches: 8 })));
    }

    fn row_of(cr: f64, off_road_rate: f64, rmse_10s: f64, rmse_episode: f64) -> EvaluationRow {
        EvaluationRow { cr, off_road_rate, rmse_at_horizon: vec![1.0, rmse_10s], rmse_episode, ..Default::default() }
    }

    #[test]
    fn validation_loss_weighs_failures_against_rmse() {
        // (0.1 + 0.0 + 20 / 100) and (0.0 + 0.2 + 40 / 100), averaged
        let loss = validation_loss(&[row_of(0.1, 0.0, 20.0, 5.0), row_of(0.0, 0.2, 40.0, 9.0)]);
        assert!((loss - (0.3 + 0.6) / 2.0).abs() < 1e-12, "{loss}");
        // no agent reached 10 s: the episode RMSE stands in
        let loss = validation_loss(&[row_of(0.5, 0.5, f64::NAN, 30.0)]);
        assert!((loss - 1.3).abs() < 1e-12, "{loss}");
        assert!(validation_loss(&[]).is_nan());
        assert!(validation_loss(&[row_of(0.0, 0.0, f64::NAN, f64::NAN)]).is_nan());
        // and the JSON report carries it
        let report = json(&[row_of(0.1, 0.0, 20.0, 5.0)], None);
        assert!((report["validation_loss"].as_f64().unwrap() - 0.3).abs() < 1e-12, "{report}");
        assert!(json(&[], None)["validation_loss"].is_null());
    }

    #[test]
    fn a_random_policy_crashes_more_than_the_experts() {
        let scenes = scenes();
        let config = config(vec![5], 3);
        let rows = evaluate(&random_policy(2, 20.0, 2), scenes, &config, None, None).unwrap();
        let oracle = oracle_row(scenes, &config);
        let failures = |r: &EvaluationRow| r.cr + r.off_road_rate;
        assert!(failures(&rows[0]) > failures(&oracle) + 0.3, "policy {:?} oracle {oracle:?}", rows[0]);
        assert!(rows[0].tsr < oracle.tsr);
        assert!(rows[0].rmse_episode > 1.0);
    }

    #[test]
    fn collision_avoidance_takes_over_a_wild_policy_and_reports_how_often() {
        use crate::avoidance::{AvoidanceConfig, CollisionAvoidance, StateLibrary};
        let scenes = scenes();
        let config = config(vec![5], 3);
        let wild = random_policy(2, 20.0, 2);
        let without = evaluate(&wild, scenes, &config, None, None).unwrap();
        assert_eq!(without[0].avoidance_trigger_rate, None);
        let data = cusgail_dataset::read(&crate::testing::dataset()).unwrap();
        let expert_states = cusgail_dataset::expert_samples(&data, "fixture", 1).unwrap();
        let settings = AvoidanceConfig { threshold: 2.0, ..Default::default() };
        let library = StateLibrary::build(&expert_states, &settings).unwrap();
        // A calm π_exp: whatever the wild policy does beyond it goes to the library.
        let mut avoidance = CollisionAvoidance::new(random_policy(2, 0.01, 3), library, &settings).unwrap();
        let with = evaluate(&wild, scenes, &config, None, Some(&mut avoidance)).unwrap();
        let rate = with[0].avoidance_trigger_rate.unwrap();
        assert!(rate > 0.5 && rate <= 1.0, "{rate}");
        let failures = |r: &EvaluationRow| r.cr + r.off_road_rate;
        assert!(failures(&with[0]) < failures(&without[0]), "with {:?}\nwithout {:?}", with[0], without[0]);
        assert!(table(&with, None).contains("Collision avoidance"));
        assert!((json(&with, None)["rows"][0]["avoidance_trigger_rate"].as_f64().unwrap() - rate).abs() < 1e-12);
    }
}
