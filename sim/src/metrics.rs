//! Trajectory metrics: the one definition of every number that evaluation,
//! experiments and tests report (design §5, with MCE as read in §4).
//!
//! All quantities are `f64` in SI units (m, s, m/s, m/s², rad/s). A metric that
//! has nothing to average over is `None`, never a made-up number or a NaN; only
//! the macroscopic rates are 0 when there are no agents.
//!
//! # Microscopic (per controlled agent against its expert)
//!
//! An [`AgentRun`] aligns an agent's episode with the logged expert trajectory of
//! the same vehicle from the episode start (index 0 is the start state). The
//! agent may end early (collision, off-road, the end of the road); its
//! controls then stop, so control metrics and paths use only the first
//! `n = min(len of the four slices)` steps: the *usable span* (so a trailing
//! position without a control is ignored). Runs with an empty usable span are
//! ignored. Position errors are measured over the expert's span instead,
//! `k < m = min(len of the expert's slices)`, with an agent that ended early
//! held where it ended (a crashed car does not drive on):
//! `e_k = ‖p_agent[min(k, last)] − p_expert[k]‖`. Averaging only over the
//! agents still driving would reward a policy for losing its hard cases: its
//! RMSE at 10 s would be that of the few that survived, often those standing
//! in a queue.
//!
//! - **RMSE at horizon h**: `k = round(h / dt)`,
//!   `RMSE_h = sqrt(mean over agents with m > k of e_k²)`, for h = 1, 2, …, 10 s.
//! - **Episode RMSE**: `sqrt(mean of e_k²)` pooled over every agent-step `k < m`.
//! - **Normalised episode RMSE** (dimensionless, our reading of the scale of
//!   seed 000's Tables 3 and 5, which do not say how theirs is normalised):
//!   `sqrt(Σ e_k² / Σ ‖p_expert[k] − p_expert[0]‖²)` over the same agent-steps,
//!   the position error relative to how far the experts moved. 0 is a perfect
//!   replay, and an agent that never leaves its start scores 1.
//! - **MCE** (mean control error): for each channel c ∈ {acceleration, yaw rate},
//!   `RMSE_c = sqrt(mean (u_agent,c − u_expert,c)²)` pooled over agent-steps, and
//!   σ_c the population standard deviation of `u_expert,c` over the same steps;
//!   `MCE = (RMSE_acc / σ_acc + RMSE_yaw / σ_yaw) / 2`. A channel whose σ_c is
//!   below 1e-9 (the expert never varies it) contributes its un-normalised RMSE.
//! - **Fréchet**: the discrete Fréchet distance (Eiter & Mannila, 1994) between
//!   the agent's and the expert's path over the usable span, averaged over agents:
//!   `c(i, j) = max(‖a_i − b_j‖, min(c(i−1, j), c(i−1, j−1), c(i, j−1)))`.
//! - **Travelled distance**: `Σ ‖p[k+1] − p[k]‖` over the usable span, for the
//!   agent and for the expert, each averaged over agents.
//!
//! # Macroscopic (per scenario)
//!
//! Over the controlled agents' [`AgentOutcome`]s: **TSR** (share that neither
//! collided nor left the road), **CR** (share that collided), off-road rate, and
//! hard-brake rate (hard-brake steps / all steps, a hard brake being a
//! deceleration stronger than [`HARD_BRAKE_DECEL`]). With no agents the rates
//! are 0. Over [`FrameSample`]s: **TH**, the mean time headway `gap / speed` of
//! *following* samples (see [`FrameSample::following_headway`]), and **AFS**,
//! the mean speed of all samples.
//!
//! # Distribution distances (simulated against expert samples)
//!
//! For speed, acceleration and following headway: the exact 1-Wasserstein
//! distance `W1 = ∫ |F_a(x) − F_b(x)| dx` between the empirical distributions,
//! and the Jensen–Shannon divergence (nats)
//! `JS = ½ KL(P ‖ M) + ½ KL(Q ‖ M)`, `M = ½ (P + Q)`, of 50-bin histograms over
//! fixed ranges ([`SPEED_RANGE`], [`ACCELERATION_RANGE`], [`HEADWAY_RANGE`]).
//! Non-finite values are skipped there, so NaN or ∞ samples never panic or
//! poison a distance.

/// Horizons (s) at which the position RMSE is reported.
pub const RMSE_HORIZONS_S: [f64; 10] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0];

/// A hard brake is a longitudinal acceleration below `−HARD_BRAKE_DECEL` (m/s²).
pub const HARD_BRAKE_DECEL: f64 = 4.0;

/// Longest time headway (s) at which a vehicle still counts as following.
pub const FOLLOWING_MAX_HEADWAY_S: f64 = 10.0;

/// Slowest speed (m/s) at which a vehicle can count as following.
pub const FOLLOWING_MIN_SPEED: f64 = 1.0;

/// Histogram range of speed for the JS divergence (m/s).
pub const SPEED_RANGE: (f64, f64) = (0.0, 50.0);
/// Histogram range of acceleration for the JS divergence (m/s²).
pub const ACCELERATION_RANGE: (f64, f64) = (-8.0, 8.0);
/// Histogram range of time headway for the JS divergence (s).
pub const HEADWAY_RANGE: (f64, f64) = (0.0, FOLLOWING_MAX_HEADWAY_S);
/// Number of histogram bins for the JS divergence.
pub const DISTRIBUTION_BINS: usize = 50;

/// Below this expert standard deviation a control channel is not normalised.
const MIN_CONTROL_STD: f64 = 1e-9;

/// One controlled agent's episode, aligned in time with its expert from the
/// episode start. Controls are (longitudinal acceleration m/s², yaw rate rad/s)
/// per step. Only the first [`AgentRun::usable_len`] steps are used.
#[derive(Debug, Clone, Copy)]
pub struct AgentRun<'a> {
    pub agent_xy: &'a [[f64; 2]],
    pub expert_xy: &'a [[f64; 2]],
    pub agent_controls: &'a [[f64; 2]],
    pub expert_controls: &'a [[f64; 2]],
}

impl AgentRun<'_> {
    /// The usable span: the shortest of the four slices.
    pub fn usable_len(&self) -> usize {
        self.agent_xy.len().min(self.expert_xy.len()).min(self.agent_controls.len()).min(self.expert_controls.len())
    }

    /// The span of position errors: the expert's (none without an agent position).
    fn reference_len(&self) -> usize {
        if self.agent_xy.is_empty() { 0 } else { self.expert_xy.len().min(self.expert_controls.len()) }
    }

    /// e_k², with an agent that ended before step k held where it ended.
    fn squared_position_error(&self, k: usize) -> f64 {
        let held = k.min(self.agent_xy.len() - 1);
        squared_distance(self.agent_xy[held], self.expert_xy[k])
    }
}

/// Microscopic metrics averaged over the runs with a non-empty usable span.
#[derive(Debug, Clone, PartialEq)]
pub struct MicroMetrics {
    /// (horizon s, position RMSE m) for each of [`RMSE_HORIZONS_S`].
    pub rmse_at_horizon_s: Vec<(f64, Option<f64>)>,
    /// Position RMSE over the whole episode, m.
    pub rmse_episode: Option<f64>,
    /// The episode RMSE relative to the experts' displacement (see the module doc).
    pub rmse_episode_normalised: Option<f64>,
    /// Mean control error, dimensionless (see the module doc).
    pub mce: Option<f64>,
    /// Mean discrete Fréchet distance, m.
    pub frechet: Option<f64>,
    /// Mean travelled distance of the agents, m.
    pub travelled_distance_agent: Option<f64>,
    /// Mean travelled distance of their experts over the same spans, m.
    pub travelled_distance_expert: Option<f64>,
    /// Number of runs with a non-empty usable span.
    pub agents: usize,
}

/// Computes the microscopic metrics of `runs` recorded at step `dt` (s).
///
/// # Panics
/// If `dt` is not a positive finite number.
pub fn micro_metrics(runs: &[AgentRun<'_>], dt: f64) -> MicroMetrics {
    assert!(dt.is_finite() && dt > 0.0, "dt must be positive, got {dt}");
    let runs: Vec<&AgentRun<'_>> = runs.iter().filter(|run| run.usable_len() > 0).collect();
    let rmse_at_horizon_s = RMSE_HORIZONS_S
        .iter()
        .map(|&horizon| {
            let k = (horizon / dt).round() as usize;
            let reaching = runs.iter().filter(|run| run.reference_len() > k);
            (horizon, mean(reaching.map(|run| run.squared_position_error(k))).map(f64::sqrt))
        })
        .collect();
    let pooled_squared_errors =
        || runs.iter().flat_map(|run| (0..run.reference_len()).map(|k| run.squared_position_error(k)));
    let pooled_squared_displacements = runs
        .iter()
        .flat_map(|run| (0..run.reference_len()).map(|k| squared_distance(run.expert_xy[k], run.expert_xy[0])));
    let displacement: f64 = pooled_squared_displacements.sum();
    let spans = || {
        runs.iter().map(|run| {
            let n = run.usable_len();
            (&run.agent_xy[..n], &run.expert_xy[..n])
        })
    };
    MicroMetrics {
        rmse_at_horizon_s,
        rmse_episode: mean(pooled_squared_errors()).map(f64::sqrt),
        rmse_episode_normalised: (displacement > 0.0)
            .then(|| (pooled_squared_errors().sum::<f64>() / displacement).sqrt()),
        mce: mean_control_error(&runs),
        frechet: mean(spans().map(|(agent, expert)| discrete_frechet(agent, expert))),
        travelled_distance_agent: mean(spans().map(|(agent, _)| travelled_distance(agent))),
        travelled_distance_expert: mean(spans().map(|(_, expert)| travelled_distance(expert))),
        agents: runs.len(),
    }
}

fn mean_control_error(runs: &[&AgentRun<'_>]) -> Option<f64> {
    let steps =
        || runs.iter().flat_map(|run| (0..run.usable_len()).map(|k| (run.agent_controls[k], run.expert_controls[k])));
    let normalised_rmse = |c: usize| {
        let rmse = mean(steps().map(|(agent, expert)| (agent[c] - expert[c]).powi(2)))?.sqrt();
        let expert_mean = mean(steps().map(|(_, expert)| expert[c]))?;
        let expert_std = mean(steps().map(|(_, expert)| (expert[c] - expert_mean).powi(2)))?.sqrt();
        Some(if expert_std >= MIN_CONTROL_STD { rmse / expert_std } else { rmse })
    };
    Some((normalised_rmse(0)? + normalised_rmse(1)?) / 2.0)
}

/// Discrete Fréchet distance between two paths (m): the shortest leash with
/// which two walkers can traverse `a` and `b` monotonically, O(n·m) time and
/// O(m) memory. NaN if either path is empty.
pub fn discrete_frechet(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::NAN;
    }
    // coupling[j] holds c(i−1, j) before and c(i, j) after step j of row i.
    let mut coupling = vec![f64::INFINITY; b.len()];
    for (i, &p) in a.iter().enumerate() {
        // c(−1, −1) = 0 starts the coupling; every other cell outside the table is ∞.
        let mut up_left = if i == 0 { 0.0 } else { f64::INFINITY };
        let mut left = f64::INFINITY;
        for (j, &q) in b.iter().enumerate() {
            let up = coupling[j];
            let c = distance(p, q).max(up.min(up_left).min(left));
            coupling[j] = c;
            up_left = up;
            left = c;
        }
    }
    coupling[b.len() - 1]
}

/// Travelled distance of a path: the sum of its segment lengths (m).
pub fn travelled_distance(path: &[[f64; 2]]) -> f64 {
    path.windows(2).map(|segment| distance(segment[0], segment[1])).sum()
}

/// How one controlled agent's episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AgentOutcome {
    pub collided: bool,
    pub off_road: bool,
    /// Steps the agent was simulated.
    pub steps: usize,
    /// Steps with [`is_hard_brake`] true.
    pub hard_brake_steps: usize,
}

/// Whether a longitudinal acceleration (m/s²) is a hard brake: a deceleration
/// stronger than [`HARD_BRAKE_DECEL`]. NaN is not.
pub fn is_hard_brake(acceleration: f64) -> bool {
    acceleration < -HARD_BRAKE_DECEL
}

/// One vehicle at one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameSample {
    /// m/s
    pub speed: f64,
    /// Longitudinal acceleration, m/s².
    pub acceleration: f64,
    /// Bumper-to-bumper distance to the leader in the same lane (m), if any.
    pub gap_to_leader: Option<f64>,
}

impl FrameSample {
    /// Time headway `gap / speed` (s) if the vehicle is following: a leader
    /// exists, the gap is not negative, speed > [`FOLLOWING_MIN_SPEED`] and the
    /// headway is at most [`FOLLOWING_MAX_HEADWAY_S`].
    pub fn following_headway(&self) -> Option<f64> {
        let gap = self.gap_to_leader?;
        let headway = gap / self.speed;
        (gap >= 0.0 && self.speed > FOLLOWING_MIN_SPEED && headway <= FOLLOWING_MAX_HEADWAY_S).then_some(headway)
    }
}

/// Macroscopic metrics of one scenario. Rates are shares in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct MacroMetrics {
    /// Task success rate: neither collided nor left the road.
    pub tsr: f64,
    /// Collision rate.
    pub cr: f64,
    pub off_road_rate: f64,
    /// Hard-brake steps over all steps.
    pub hard_brake_rate: f64,
    /// Mean time headway of following samples, s.
    pub th: Option<f64>,
    /// Average flow speed, m/s.
    pub afs: Option<f64>,
    pub agents: usize,
}

/// Computes the macroscopic metrics. With no agents (or no steps) the rates are 0.
pub fn macro_metrics(outcomes: &[AgentOutcome], frames: &[FrameSample]) -> MacroMetrics {
    // count ≤ total, so an empty total gives 0.
    let share = |count: usize, total: usize| count as f64 / total.max(1) as f64;
    let agents = outcomes.len();
    let count = |predicate: fn(&AgentOutcome) -> bool| outcomes.iter().filter(|o| predicate(o)).count();
    let steps: usize = outcomes.iter().map(|o| o.steps).sum();
    let hard_brake_steps: usize = outcomes.iter().map(|o| o.hard_brake_steps).sum();
    MacroMetrics {
        tsr: share(count(|o| !o.collided && !o.off_road), agents),
        cr: share(count(|o| o.collided), agents),
        off_road_rate: share(count(|o| o.off_road), agents),
        hard_brake_rate: share(hard_brake_steps, steps),
        th: mean(frames.iter().filter_map(FrameSample::following_headway)),
        afs: mean(frames.iter().map(|f| f.speed)),
        agents,
    }
}

/// Exact 1-Wasserstein distance between the empirical distributions of `a` and
/// `b` (sizes may differ), `∫ |F_a − F_b| dx`. Non-finite values are skipped;
/// None if either has no finite value.
pub fn wasserstein_1d(a: &[f64], b: &[f64]) -> Option<f64> {
    let (a, b) = (sorted_finite(a), sorted_finite(b));
    if a.is_empty() || b.is_empty() {
        return None;
    }
    // Both CDFs are constant between consecutive pooled sample points.
    let mut points: Vec<f64> = a.iter().chain(&b).copied().collect();
    points.sort_by(f64::total_cmp);
    let cdf = |sorted: &[f64], x: f64| sorted.partition_point(|&v| v <= x) as f64 / sorted.len() as f64;
    let area = points.windows(2).map(|w| (cdf(&a, w[0]) - cdf(&b, w[0])).abs() * (w[1] - w[0]));
    Some(area.sum())
}

/// Jensen–Shannon divergence (nats, in [0, ln 2]) between the histograms of `a`
/// and `b` over `bins` equal bins on [lo, hi]; values outside go to the edge
/// bins, non-finite values are skipped. None if either has no finite value,
/// `bins` is 0 or the range is empty.
pub fn jensen_shannon(a: &[f64], b: &[f64], lo: f64, hi: f64, bins: usize) -> Option<f64> {
    let width = hi - lo;
    if bins == 0 || !width.is_finite() || width <= 0.0 {
        return None;
    }
    let histogram = |values: &[f64]| {
        let mut counts = vec![0.0; bins];
        let finite = values.iter().filter(|v| v.is_finite());
        for &v in finite.clone() {
            let bin = ((v - lo) / width * bins as f64).floor().clamp(0.0, (bins - 1) as f64);
            counts[bin as usize] += 1.0;
        }
        let total = finite.count() as f64;
        (total > 0.0).then(|| counts.into_iter().map(|c| c / total).collect::<Vec<f64>>())
    };
    let (p, q) = (histogram(a)?, histogram(b)?);
    let divergence: f64 = p
        .iter()
        .zip(&q)
        .map(|(&p, &q)| {
            let m = (p + q) / 2.0;
            let term = |x: f64| if x > 0.0 { x * (x / m).ln() } else { 0.0 };
            (term(p) + term(q)) / 2.0
        })
        .sum();
    Some(divergence.clamp(0.0, std::f64::consts::LN_2))
}

/// W1 and JS divergence between a simulated and an expert distribution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Distance {
    pub wasserstein: Option<f64>,
    pub jensen_shannon: Option<f64>,
}

/// Distances between simulated and expert distributions of speed (m/s),
/// acceleration (m/s²) and following time headway (s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistributionDistances {
    pub speed: Distance,
    pub acceleration: Distance,
    pub headway: Distance,
}

/// Compares the simulated samples with the expert's (ranges in the module doc;
/// headway only over following samples).
pub fn distribution_distances(simulated: &[FrameSample], expert: &[FrameSample]) -> DistributionDistances {
    let compare = |quantity: fn(&FrameSample) -> Option<f64>, (lo, hi): (f64, f64)| {
        let a: Vec<f64> = simulated.iter().filter_map(quantity).collect();
        let b: Vec<f64> = expert.iter().filter_map(quantity).collect();
        Distance {
            wasserstein: wasserstein_1d(&a, &b),
            jensen_shannon: jensen_shannon(&a, &b, lo, hi, DISTRIBUTION_BINS),
        }
    };
    DistributionDistances {
        speed: compare(|f| Some(f.speed), SPEED_RANGE),
        acceleration: compare(|f| Some(f.acceleration), ACCELERATION_RANGE),
        headway: compare(FrameSample::following_headway, HEADWAY_RANGE),
    }
}

fn sorted_finite(values: &[f64]) -> Vec<f64> {
    let mut finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    finite.sort_by(f64::total_cmp);
    finite
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, count) = values.fold((0.0, 0usize), |(sum, count), v| (sum + v, count + 1));
    (count > 0).then(|| sum / count as f64)
}

fn squared_distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    squared_distance(a, b).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::LN_2;

    fn assert_close(actual: Option<f64>, expected: f64) {
        let actual = actual.expect("expected a value");
        assert!((actual - expected).abs() < 1e-9, "{actual} != {expected}");
    }

    /// Points (k, 0) for k = 0..len: a straight path along x at 1 m per step.
    fn line(len: usize) -> Vec<[f64; 2]> {
        (0..len).map(|k| [k as f64, 0.0]).collect()
    }

    fn shifted(path: &[[f64; 2]], offsets: &[[f64; 2]]) -> Vec<[f64; 2]> {
        path.iter().zip(offsets).map(|(p, o)| [p[0] + o[0], p[1] + o[1]]).collect()
    }

    /// A run with the given (agent, expert) positions and (agent, expert) controls.
    fn run<'a>(xy: [&'a [[f64; 2]]; 2], controls: [&'a [[f64; 2]]; 2]) -> AgentRun<'a> {
        let ([agent_xy, expert_xy], [agent_controls, expert_controls]) = (xy, controls);
        AgentRun { agent_xy, expert_xy, agent_controls, expert_controls }
    }

    const NO_CONTROLS: &[[f64; 2]] = &[[0.0; 2]; 101];

    #[test]
    fn rmse_holds_agents_that_ended_early_where_they_ended() {
        let expert_a = line(4);
        let agent_a = shifted(&expert_a, &[[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 4.0]]);
        let expert_b = line(6); // full expert log, but agent B ended at step 1, at (7, 8)
        let agent_b = shifted(&expert_b, &[[0.0, 0.0], [6.0, 8.0]]);
        let a = run([&agent_a, &expert_a], [NO_CONTROLS; 2]);
        let b = run([&agent_b, &expert_b], [NO_CONTROLS; 2]);
        let m = micro_metrics(&[a, b], 1.0);
        assert_eq!(m.agents, 2);
        let horizons: Vec<f64> = m.rmse_at_horizon_s.iter().map(|&(h, _)| h).collect();
        assert_eq!(horizons, RMSE_HORIZONS_S);
        // 1 s, k = 1: sqrt((25 + 100) / 2) = sqrt(62.5)
        assert_close(m.rmse_at_horizon_s[0].1, 62.5_f64.sqrt());
        // k = 2, 3: B stays at (7, 8) while its expert moves on to (2, 0), (3, 0)
        assert_close(m.rmse_at_horizon_s[1].1, ((25.0 + 89.0) / 2.0_f64).sqrt());
        assert_close(m.rmse_at_horizon_s[2].1, ((25.0 + 80.0) / 2.0_f64).sqrt());
        // k = 4, 5: A's expert log has ended, B's has not
        assert_close(m.rmse_at_horizon_s[3].1, 73.0_f64.sqrt());
        assert_close(m.rmse_at_horizon_s[4].1, 68.0_f64.sqrt());
        // k = 6: beyond both expert logs
        assert_eq!(m.rmse_at_horizon_s[5].1, None);
        // pooled over the expert spans: (0 + 25 + 25 + 25 + 0 + 100 + 89 + 80 + 73 + 68) / 10
        assert_close(m.rmse_episode, 48.5_f64.sqrt());
        // relative to the experts' squared displacements, (0 + 1 + 4 + 9) + (0 + 1 + 4 + 9 + 16 + 25)
        assert_close(m.rmse_episode_normalised, (485.0 / 69.0_f64).sqrt());
    }

    #[test]
    fn an_agent_that_never_leaves_its_start_scores_one_normalised() {
        let expert = line(50);
        let standing = vec![expert[0]; 50];
        let m = micro_metrics(&[run([&standing, &expert], [NO_CONTROLS; 2])], 0.1);
        assert_close(m.rmse_episode_normalised, 1.0);
        let m = micro_metrics(&[run([&expert, &expert], [NO_CONTROLS; 2])], 0.1);
        assert_close(m.rmse_episode_normalised, 0.0);
    }

    #[test]
    fn horizon_index_is_rounded_from_dt() {
        let expert = line(101);
        let mut agent = expert.clone();
        agent[30][1] += 2.0; // 3 s at dt = 0.1: 3 / 0.1 = 30.000000000000004 → k = 30
        agent[100][1] += 4.0; // 7 s at dt = 0.07: 7 / 0.07 = 99.99999999999999 → k = 100
        let runs = [run([&agent, &expert], [NO_CONTROLS; 2])];
        let m = micro_metrics(&runs, 0.1);
        assert_close(m.rmse_at_horizon_s[0].1, 0.0);
        assert_close(m.rmse_at_horizon_s[2].1, 2.0);
        assert_close(m.rmse_at_horizon_s[9].1, 4.0);
        let m = micro_metrics(&runs, 0.07);
        assert_close(m.rmse_at_horizon_s[6].1, 4.0);
        assert_eq!(m.rmse_at_horizon_s[7].1, None); // 8 / 0.07 ≈ 114 > 100
    }

    #[test]
    fn frechet_and_travelled_distance_use_the_usable_span() {
        let expert_a = line(4);
        let agent_a = shifted(&expert_a, &[[0.0, 3.0]; 4]);
        let expert_b = line(6);
        let agent_b = shifted(&expert_b[..2], &[[0.0, 1.0]; 2]);
        let a = run([&agent_a, &expert_a], [NO_CONTROLS; 2]);
        let b = run([&agent_b, &expert_b], [NO_CONTROLS; 2]);
        let m = micro_metrics(&[a, b], 0.1);
        // parallel paths at distance 3 and 1: (3 + 1) / 2
        assert_close(m.frechet, 2.0);
        // agent A 3 m, agent B 1 m: (3 + 1) / 2
        assert_close(m.travelled_distance_agent, 2.0);
        // expert B over its usable span of 2 points is 1 m, not the 5 m logged: (3 + 1) / 2
        assert_close(m.travelled_distance_expert, 2.0);
    }

    #[test]
    fn mce_normalises_each_channel_by_the_expert_std() {
        let path = line(4);
        // expert accel ±1 → mean 0, σ = 1; yaw ±0.1 → σ = 0.1
        let expert = [[1.0, 0.1], [-1.0, -0.1], [1.0, 0.1], [-1.0, -0.1]];
        // accel errors ±0.5 → RMSE 0.5; yaw errors all 0.2 → RMSE 0.2
        let agent = [[1.5, 0.3], [-1.5, 0.1], [1.5, 0.3], [-1.5, 0.1]];
        // split over two agents: the pooled steps, and so the numbers, are the same
        let first = run([&path, &path], [&agent[..2], &expert[..2]]);
        let second = run([&path, &path], [&agent[2..], &expert[2..]]);
        // (0.5 / 1 + 0.2 / 0.1) / 2 = (0.5 + 2) / 2
        assert_close(micro_metrics(&[first, second], 0.1).mce, 1.25);
    }

    #[test]
    fn mce_falls_back_to_the_raw_rmse_for_a_constant_expert_channel() {
        let path = line(4);
        let expert = [[1.0, 0.2], [-1.0, 0.2], [1.0, 0.2], [-1.0, 0.2]]; // yaw σ = 0
        // accel errors ±0.5 → 0.5 / 1; yaw errors (0, 0, 0, 0.3) → sqrt(0.09 / 4) = 0.15, raw
        let agent = [[1.5, 0.2], [-1.5, 0.2], [1.5, 0.2], [-1.5, 0.5]];
        let runs = [run([&path, &path], [&agent, &expert])];
        // (0.5 + 0.15) / 2
        assert_close(micro_metrics(&runs, 0.1).mce, 0.325);
    }

    #[test]
    fn empty_runs_give_no_micro_metrics() {
        let path = line(3);
        for runs in [&[][..], &[run([&path, &path], [&[], &[]])][..]] {
            let m = micro_metrics(runs, 0.1);
            assert_eq!(m.agents, 0);
            assert_eq!(m.rmse_at_horizon_s.len(), 10);
            assert!(m.rmse_at_horizon_s.iter().all(|&(_, rmse)| rmse.is_none()));
            assert_eq!([m.rmse_episode, m.mce, m.frechet], [None; 3]);
            assert_eq!([m.travelled_distance_agent, m.travelled_distance_expert], [None; 2]);
        }
    }

    #[test]
    fn frechet_of_parallel_paths_is_their_distance() {
        let same_sampling = [[0.0, 3.0], [1.0, 3.0], [2.0, 3.0]];
        assert_close(Some(discrete_frechet(&line(3), &same_sampling)), 3.0);
        // coarser b: the middle point (1, 0) couples with (0, 3) or (2, 3): sqrt(1 + 9)
        let coarser = [[0.0, 3.0], [2.0, 3.0]];
        assert_close(Some(discrete_frechet(&line(3), &coarser)), 10.0_f64.sqrt());
        // against a single point, every point of the path couples with it: farthest is 2 m
        assert_close(Some(discrete_frechet(&line(3), &[[2.0, 0.0]])), 2.0);
        assert!(discrete_frechet(&[], &line(2)).is_nan());
    }

    #[test]
    fn frechet_exceeds_hausdorff_for_a_reversed_path() {
        // Same point set (Hausdorff 0), opposite direction: starts (0,0)–(2,0) are 2 apart
        // and the diagonal coupling (2, 0, 2) achieves it.
        let forward = line(3);
        let backward: Vec<[f64; 2]> = forward.iter().rev().copied().collect();
        assert_close(Some(discrete_frechet(&forward, &backward)), 2.0);
    }

    #[test]
    fn travelled_distance_sums_segments() {
        // 3-4-5 segment then 6 m up: 5 + 6
        let path = [[0.0, 0.0], [3.0, 4.0], [3.0, 10.0]];
        assert_close(Some(travelled_distance(&path)), 11.0);
        assert_close(Some(travelled_distance(&[[1.0, 1.0]])), 0.0);
    }

    /// Frame samples from (speed, acceleration, gap to leader).
    fn frames(samples: &[(f64, f64, Option<f64>)]) -> Vec<FrameSample> {
        let frame = |&(speed, acceleration, gap_to_leader)| FrameSample { speed, acceleration, gap_to_leader };
        samples.iter().map(frame).collect()
    }

    #[test]
    fn macro_rates_headway_and_flow_speed() {
        let outcome =
            |collided, off_road, steps, hard_brake_steps| AgentOutcome { collided, off_road, steps, hard_brake_steps };
        let outcomes = [
            outcome(false, false, 100, 0), // succeeded
            outcome(true, false, 40, 4),   // collided
            outcome(false, true, 60, 2),   // left the road
            outcome(true, true, 50, 4),    // both
        ];
        let frames = frames(&[
            (10.0, 0.0, Some(20.0)), // following, 2 s
            (20.0, 0.0, Some(30.0)), // following, 1.5 s
            (0.5, 0.0, Some(2.0)),   // too slow
            (10.0, 0.0, None),       // no leader
            (5.0, 0.0, Some(100.0)), // 20 s > 10 s
            (10.0, 0.0, Some(-1.0)), // overlapping its leader
        ]);
        let m = macro_metrics(&outcomes, &frames);
        assert_eq!(m.agents, 4);
        assert_close(Some(m.tsr), 0.25); // 1 / 4
        assert_close(Some(m.cr), 0.5); // 2 / 4
        assert_close(Some(m.off_road_rate), 0.5); // 2 / 4
        // (0 + 4 + 2 + 4) / (100 + 40 + 60 + 50) = 10 / 250
        assert_close(Some(m.hard_brake_rate), 0.04);
        assert_close(m.th, 1.75); // (2 + 1.5) / 2
        assert_close(m.afs, 9.25); // (10 + 20 + 0.5 + 10 + 5 + 10) / 6 = 55.5 / 6
    }

    #[test]
    fn macro_without_agents_or_frames() {
        let m = macro_metrics(&[], &[]);
        assert_eq!(m.agents, 0);
        assert_eq!([m.tsr, m.cr, m.off_road_rate, m.hard_brake_rate], [0.0; 4]);
        assert_eq!([m.th, m.afs], [None; 2]);
        let nan_speed = frames(&[(f64::NAN, 0.0, Some(5.0))]);
        assert_eq!(macro_metrics(&[], &nan_speed).th, None);
    }

    #[test]
    fn hard_brake_is_strictly_beyond_the_threshold() {
        assert!(is_hard_brake(-4.01));
        assert!(!is_hard_brake(-HARD_BRAKE_DECEL));
        assert!(!is_hard_brake(5.0));
        assert!(!is_hard_brake(f64::NAN));
    }

    #[test]
    fn wasserstein_of_empirical_distributions() {
        // shift {0, 1} by 1: each half of the mass moves 1 m
        assert_close(wasserstein_1d(&[0.0, 1.0], &[1.0, 2.0]), 1.0);
        // F_a = 1/3, 2/3, 1 at 0, 1, 2; F_b = 1/2, 1 at 0, 2: |1/3 − 1/2|·1 + |2/3 − 1/2|·1
        assert_close(wasserstein_1d(&[2.0, 0.0, 1.0], &[0.0, 2.0]), 1.0 / 3.0);
        // {0, 3} vs {1}: (1 + 2) / 2
        assert_close(wasserstein_1d(&[3.0, 0.0], &[1.0]), 1.5);
        // non-finite values are skipped
        let (a, b) = ([f64::NAN, 0.0, 1.0], [1.0, f64::INFINITY, 2.0]);
        assert_close(wasserstein_1d(&a, &b), 1.0);
        assert_eq!(wasserstein_1d(&[], &[1.0]), None);
        assert_eq!(wasserstein_1d(&[1.0], &[f64::NAN]), None);
    }

    #[test]
    fn jensen_shannon_of_histograms() {
        let (a, b) = ([1.0, 2.5, 7.0], [7.0, 2.5, 1.0]);
        assert_close(jensen_shannon(&a, &b, 0.0, 10.0, 10), 0.0);
        assert_close(jensen_shannon(&[0.5], &[9.5], 0.0, 10.0, 10), LN_2);
        // P = (1/2, 1/2), Q = (1, 0), M = (3/4, 1/4):
        // KL(P‖M) = ½ln(2/3) + ½ln 2 = ½ln(4/3), KL(Q‖M) = ln(4/3); JS = ¾ ln(4/3)
        let expected = 0.75 * (4.0_f64 / 3.0).ln();
        assert_close(jensen_shannon(&[0.5, 1.5], &[0.5], 0.0, 2.0, 2), expected);
        // out-of-range values go to the edge bins; NaN is skipped.
        // P = 1 in bin 0; Q = 1/3 in bin 0 (0.05), 2/3 in bin 9 (0.95, 42); M = (2/3, 1/3):
        // KL(P‖M) = ln(3/2), KL(Q‖M) = ⅓ln(1/2) + ⅔ln 2 = ⅓ln 2; JS = ½ln(3/2) + ⅙ln 2
        let (a, b) = ([-5.0, f64::NAN], [0.05, 0.95, 42.0, f64::NAN]);
        assert_close(jensen_shannon(&a, &b, 0.0, 1.0, 10), 0.5 * 1.5_f64.ln() + LN_2 / 6.0);
        assert_eq!(jensen_shannon(&[], &[1.0], 0.0, 1.0, 10), None);
        assert_eq!(jensen_shannon(&[1.0], &[1.0], 1.0, 1.0, 10), None);
        assert_eq!(jensen_shannon(&[1.0], &[1.0], 0.0, 1.0, 0), None);
    }

    #[test]
    fn distribution_distances_of_speed_and_acceleration() {
        let simulated = frames(&[(10.0, 0.0, None), (20.0, 0.0, None)]);
        let expert = frames(&[(20.0, 1.0, None), (30.0, 1.0, None)]);
        let d = distribution_distances(&simulated, &expert);
        // speeds {10, 20} vs {20, 30}: W1 = 10; 1 m/s bins, P = ½,½ at 10, 20; Q = ½,½ at 20, 30;
        // M = ¼, ½, ¼: KL(P‖M) = ½ln 2 + ½ln 1 = KL(Q‖M), JS = ½ln 2
        assert_close(d.speed.wasserstein, 10.0);
        assert_close(d.speed.jensen_shannon, 0.5 * LN_2);
        // accelerations 0 vs 1: W1 = 1; 0.32 m/s² bins 25 and 28 are disjoint, JS = ln 2
        assert_close(d.acceleration.wasserstein, 1.0);
        assert_close(d.acceleration.jensen_shannon, LN_2);
        assert_eq!([d.headway.wasserstein, d.headway.jensen_shannon], [None; 2]);
    }

    #[test]
    fn distribution_distance_of_headway_uses_following_samples_only() {
        // 2 s, and a slow sample that is not following (4 s if it counted)
        let simulated = frames(&[(10.0, 0.0, Some(20.0)), (0.5, 0.0, Some(2.0))]);
        let expert = frames(&[(20.0, 0.0, Some(20.0))]); // 1 s
        let d = distribution_distances(&simulated, &expert);
        // {2} vs {1}: W1 = 1; 0.2 s bins 10 and 5 are disjoint, JS = ln 2
        assert_close(d.headway.wasserstein, 1.0);
        assert_close(d.headway.jensen_shannon, LN_2);
    }
}
