//! The distributional realism score of a policy on expert scenes
//! (`cusgail_sim::realism` defines the score): for each episode of an
//! evaluation, K rollouts with actions drawn from the policy's Gaussians
//! from the same start, scored against the logged vehicles the agents
//! replace. Beside it, on the same episodes, the numbers that make it
//! readable: its ceiling, the log scored as its own K rollouts (the most
//! any policy can score on these histograms, short of the smoothing);
//! the experts, each logged vehicle scored against K logged vehicles of
//! the row's other episodes (how alike experts are to each other); and a
//! floor, constant velocity (every agent's actions 0: it keeps its speed
//! and its heading to the lane); and the classic microsimulator's score,
//! each agent driven by its own expert driver model (IDM and MOBIL with its
//! style's parameters: the family the generated experts come from, though
//! not each expert's own varied parameters or rare behaviours, so on
//! generated data it scores near the ceiling; on real data it is the
//! baseline a learned policy has to beat).

use crate::avoidance::CollisionAvoidance;
use crate::env::{AgentEnd, Batch, Env, EnvConfig, EpisodeStart, ExpertScenes};
use crate::evaluate::{EvaluateError, episode_stream};
use crate::policy::{Policy, PolicyOutput, Scratch, sample_actions};
use cusgail_sim::realism::{Score, Track, VehicleState, score, track};
use cusgail_sim::rng::Rng;
use cusgail_sim::traffic::{DT, DepartureReason};

/// The realism scores of one agent count.
#[derive(Clone, Debug, PartialEq)]
pub struct RealismRow {
    pub policy: Option<Score>,
    pub ceiling: Option<Score>,
    pub experts: Option<Score>,
    pub constant_velocity: Option<Score>,
    pub idm_mobil: Option<Score>,
}

/// What drives the agents of a rollout.
enum Driver<'p> {
    /// Actions drawn from the policy (and corrected by its mechanism, if any).
    Policy(&'p Policy, Option<&'p mut CollisionAvoidance>),
    /// Actions (0, 0).
    ConstantVelocity,
    /// Each agent's own IDM and MOBIL driver.
    IdmMobil,
}

/// The scores of `agents` agents over `episodes` episodes of the stream
/// `seed` (the episodes [`crate::evaluate::evaluate`] drives), with
/// `rollouts` stochastic rollouts each.
#[allow(clippy::too_many_arguments)]
pub fn realism_row(
    policy: &Policy,
    mut avoidance: Option<&mut CollisionAvoidance>,
    scenes: &ExpertScenes,
    env_config: EnvConfig,
    seed: u64,
    agents: usize,
    episodes: usize,
    rollouts: usize,
) -> Result<RealismRow, EvaluateError> {
    let env_config = EnvConfig { record: false, ..env_config };
    let mut logged = Vec::new();
    let mut episode_of = Vec::new();
    let mut simulated = Vec::new();
    let mut constant = Vec::new();
    let mut idm_mobil = Vec::new();
    for episode in 0..episodes {
        let (_, mut rng) = episode_stream(seed, agents, episode);
        let start = scenes.pick(agents, env_config.horizon_steps, &mut rng);
        let log = logged_tracks(scenes, &start, env_config.horizon_steps);
        let mut by_agent: Vec<Vec<Track>> = vec![Vec::with_capacity(rollouts); log.len()];
        for k in 0..rollouts {
            let mut noise = Rng::new(seed).fork((((agents as u64) << 32) | episode as u64) ^ ((k as u64 + 1) << 48));
            let driver = Driver::Policy(policy, avoidance.as_deref_mut());
            for (agent, t) in
                rollout(driver, scenes, env_config, seed, agents, episode, &mut noise)?.into_iter().enumerate()
            {
                by_agent[agent].push(t);
            }
        }
        // Deterministic drivers: one rollout stands for all K.
        for (driver, tracks) in [(Driver::ConstantVelocity, &mut constant), (Driver::IdmMobil, &mut idm_mobil)] {
            let once = rollout(driver, scenes, env_config, seed, agents, episode, &mut Rng::new(0))?;
            tracks.extend(once.into_iter().map(|t| vec![t; rollouts.max(1)]));
        }
        simulated.extend(by_agent);
        episode_of.extend(std::iter::repeat_n(episode, log.len()));
        logged.extend(log);
    }
    let held_out = held_out(&logged, &episode_of, rollouts);
    let itself: Vec<Vec<Track>> = logged.iter().map(|t| vec![t.clone(); rollouts.max(1)]).collect();
    Ok(RealismRow {
        policy: score(&logged, &simulated),
        ceiling: score(&logged, &itself),
        experts: score(&logged, &held_out),
        constant_velocity: score(&logged, &constant),
        idm_mobil: score(&logged, &idm_mobil),
    })
}

/// For each logged track, up to `k` logged tracks of other episodes:
/// those that follow it in the list, round it.
fn held_out(logged: &[Track], episode_of: &[usize], k: usize) -> Vec<Vec<Track>> {
    let n = logged.len();
    (0..n)
        .map(|i| {
            (1..n)
                .map(|step| (i + step) % n)
                .filter(|&j| episode_of[j] != episode_of[i])
                .take(k)
                .map(|j| logged[j].clone())
                .collect()
        })
        .collect()
}

/// The logged tracks of `start`'s agents over the horizon, in its order.
fn logged_tracks(scenes: &ExpertScenes, start: &EpisodeStart, horizon_steps: usize) -> Vec<Track> {
    let last = (start.frame + horizon_steps).min(scenes.frame_count() - 1);
    // Each frame's ids and vehicles, split once for all the agents.
    let frames: Vec<(Vec<u32>, Vec<VehicleState>)> =
        (start.frame..=last).map(|f| scenes.states(f).into_iter().unzip()).collect();
    let road = &scenes.scenario().road;
    start
        .agents
        .iter()
        .map(|&id| {
            let expert = scenes.expert_window(id, start.frame, horizon_steps);
            let steps =
                frames.iter().map_while(|(ids, states)| Some((states.as_slice(), ids.iter().position(|&v| v == id)?)));
            track(road, steps, DT, expert.collided, expert.off_road)
        })
        .collect()
}

/// One rollout of episode `episode` driven by `driver`; the agents'
/// tracks, in the start's order.
fn rollout(
    mut driver: Driver<'_>,
    scenes: &ExpertScenes,
    env_config: EnvConfig,
    seed: u64,
    agents: usize,
    episode: usize,
    noise_rng: &mut Rng,
) -> Result<Vec<Track>, EvaluateError> {
    let (env_seed, mut rng) = episode_stream(seed, agents, episode);
    let mut env = Env::new(scenes, env_config, env_seed);
    env.reset(agents, &mut rng);
    if matches!(driver, Driver::IdmMobil) {
        env.let_drivers_drive_agents();
    }
    let ids: Vec<u32> = env.agents().iter().map(|a| a.id).collect();
    // Every step's vehicles, and each agent's index among them while it drives.
    let mut steps: Vec<Vec<VehicleState>> = Vec::new();
    let mut at: Vec<Vec<(usize, usize)>> = vec![Vec::new(); ids.len()];
    let mut note = |env: &Env<'_>, steps: &mut Vec<Vec<VehicleState>>| {
        let states = env.states();
        for (a, agent) in env.agents().iter().enumerate() {
            if agent.end.is_none()
                && let Some(me) = states.iter().position(|(id, _)| *id == agent.id)
            {
                at[a].push((steps.len(), me));
            }
        }
        steps.push(states.into_iter().map(|(_, s)| s).collect());
    };
    note(&env, &mut steps);
    let (mut batch, mut scratch, mut output) = (Batch::default(), Scratch::new(), PolicyOutput::default());
    let (mut actions, mut log_probs, mut noise, mut triggered, mut results) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    while !env.finished() {
        batch.clear();
        env.observe(&mut batch);
        actions.clear();
        actions.resize(2 * batch.len(), 0.0);
        if let Driver::Policy(policy, avoidance) = &mut driver {
            policy.forward(batch.input(), &mut scratch, &mut output)?;
            log_probs.resize(batch.len(), 0.0);
            noise.clear();
            noise.extend((0..actions.len()).map(|_| noise_rng.normal() as f32));
            sample_actions(&output, &noise, &mut actions, &mut log_probs)?;
            if let Some(avoidance) = avoidance.as_deref_mut() {
                avoidance.apply(batch.input(), &output.mean, &mut actions, &mut triggered)?;
            }
        }
        results.clear();
        env.step(&actions, &mut results);
        note(&env, &mut steps);
    }
    let road = &scenes.scenario().road;
    Ok(env
        .agents()
        .iter()
        .zip(&at)
        .map(|(agent, at)| {
            let ended = |reason| agent.end == Some(AgentEnd::Departed(reason));
            let states = at.iter().map(|&(step, me)| (steps[step].as_slice(), me));
            track(road, states, DT, ended(DepartureReason::Collision), ended(DepartureReason::OffRoad))
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{random_policy, scenes};

    fn env_config() -> EnvConfig {
        EnvConfig { history_frames: 2, horizon_steps: 60, latent_codes: 0, record: false, style_distance: false }
    }

    #[test]
    fn the_scores_are_likelihoods_and_repeat_for_a_seed() {
        let scenes = scenes();
        let policy = random_policy(2, 0.3, 1);
        let row = realism_row(&policy, None, scenes, env_config(), 7, 3, 3, 4).unwrap();
        for score in [&row.policy, &row.ceiling, &row.experts, &row.constant_velocity, &row.idm_mobil] {
            let score = score.as_ref().expect("scored");
            assert!(score.meta > 0.0 && score.meta <= 1.0, "{score:?}");
            assert_eq!(score.vehicles, 9);
        }
        let again = realism_row(&policy, None, scenes, env_config(), 7, 3, 3, 4).unwrap();
        assert_eq!(format!("{again:?}"), format!("{row:?}"), "a seed gives the same scores");
        // The log as its own rollouts scores best; experts resemble experts
        // more than a random policy resembles them.
        let meta = |s: &Option<Score>| s.as_ref().unwrap().meta;
        assert!(meta(&row.ceiling) > meta(&row.experts) && meta(&row.experts) > meta(&row.policy), "{row:?}");
        // The experts' own model family in their place beats standing still.
        assert!(meta(&row.idm_mobil) > meta(&row.constant_velocity), "{row:?}");
    }

    #[test]
    fn held_out_tracks_come_from_other_episodes() {
        let track = |speed: f64| Track { series: std::array::from_fn(|_| vec![speed]), ..Default::default() };
        let logged = [track(1.0), track(2.0), track(3.0), track(4.0)];
        let held = held_out(&logged, &[0, 0, 1, 1], 5);
        let speeds = |ts: &Vec<Track>| ts.iter().map(|t| t.series[0][0]).collect::<Vec<_>>();
        assert_eq!(speeds(&held[0]), [3.0, 4.0]);
        assert_eq!(speeds(&held[3]), [1.0, 2.0]);
    }
}
