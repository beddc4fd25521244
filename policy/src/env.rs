//! Episodes on expert scenes, PS-GAIL style: an episode starts from one
//! recorded frame of a data set and hands up to N of its vehicles to the
//! policy. The rest, and every vehicle that arrives later, are either left
//! to the simulation's own expert drivers (data the simulation generated:
//! its drivers are the recording's) or replayed from the log (imported
//! data: real drivers, whom no model of ours reproduces; the recorded
//! vehicles do not react to the agents, as in PS-GAIL's NGSIM episodes).
//!
//! [`ExpertScenes`] holds a data set as episodes need it: the scenario, the
//! frames, and each vehicle's expert track (world positions and controls per
//! frame), which the micro metrics compare agents against. An [`Env`] is one
//! simulation: [`Env::reset`] starts an episode, then each step is
//! [`Env::observe`] (every live agent's stacked observation, style, command and
//! id appended to a [`Batch`] shared by all of an actor's envs) followed by
//! [`Env::step`] with one action per observed agent, which says for each
//! whether it is done (collision, off-road) or truncated (end of road, exit,
//! horizon). An episode ends when every agent has.
//!
//! What this module must not do: decide actions (the policy does), or send
//! samples anywhere (the caller builds chunks from what it returns). Scenes
//! are observed through `cusgail_dataset::recorded_vehicle`, the same path as
//! expert samples, so agents see recorded scenes as the discriminator's
//! expert samples do.

use crate::policy::{Policy, PolicyInput};
use cusgail_dataset::styles::StyleModel;
use cusgail_dataset::{Dataset, DatasetError, recorded_vehicle};
use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::calibration::{Calibration, calibrate};
use cusgail_sim::driver::RareBehaviours;
use cusgail_sim::metrics::FrameSample;
use cusgail_sim::observation::{Feature, History, OBSERVATION_LEN, Terminal, observe, schema_hash};
use cusgail_sim::realism::VehicleState;
use cusgail_sim::rng::Rng;
use cusgail_sim::road::Command;
use cusgail_sim::scenario::Scenario;
use cusgail_sim::style::{StyleFrame, moment_features, style_frame};
use cusgail_sim::traffic::{DT, DepartureReason, RecordedVehicle, Simulation};
use cusgail_sim::vehicle::Action;
use std::collections::{HashMap, VecDeque};
use std::ops::Range;
use std::path::Path;

/// Default episode length: 20 s.
pub const DEFAULT_HORIZON_STEPS: usize = 200;

/// Why expert scenes could not be loaded; names the file and the place.
#[derive(Debug, thiserror::Error)]
pub enum ScenesError {
    #[error(transparent)]
    Read(#[from] DatasetError),
    #[error("{origin}: {message}")]
    Data { origin: String, message: String },
}

/// A vehicle's expert track: its first frame and its column in each frame
/// from there (a track is contiguous: a vehicle never comes back).
#[derive(Clone, Debug)]
struct Track {
    first: usize,
    columns: Vec<u32>,
}

impl Track {
    fn last(&self) -> usize {
        self.first + self.columns.len() - 1
    }

    fn column(&self, frame: usize) -> Option<usize> {
        frame.checked_sub(self.first).and_then(|k| self.columns.get(k)).map(|&c| c as usize)
    }
}

/// The expert over part of its track, from an episode's start frame: what
/// the metrics compare an agent with.
#[derive(Clone, Debug, Default)]
pub struct ExpertWindow {
    /// World positions, the start frame first.
    pub xy: Vec<[f64; 2]>,
    /// (acceleration, yaw rate) of each step from the start frame on.
    pub controls: Vec<[f64; 2]>,
    /// The states after each step.
    pub frames: Vec<FrameSample>,
    /// The track ended in the window by a collision / by leaving the road.
    pub collided: bool,
    pub off_road: bool,
}

/// A data set's frames and tracks, ready to start episodes from.
#[derive(Debug)]
pub struct ExpertScenes {
    scenario: Scenario,
    frames: Vec<pb::Frame>,
    labels: HashMap<u32, pb::VehicleInfo>,
    tracks: HashMap<u32, Track>,
    /// The driver classifier's style per vehicle and its model, if the
    /// data set is classified.
    styles: Option<(HashMap<u32, u32>, StyleModel)>,
    /// The vehicles the policy does not drive are replayed from the log
    /// rather than driven by the simulation's drivers.
    log_replay: bool,
}

/// Where an episode starts and whom the policy drives.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EpisodeStart {
    pub frame: usize,
    /// Vehicle ids, in the order of the start frame's columns.
    pub agents: Vec<u32>,
}

impl ExpertScenes {
    /// Reads and checks the data set at `path`.
    pub fn load(path: &Path) -> Result<Self, ScenesError> {
        Self::new(cusgail_dataset::read(path)?, &path.display().to_string())
    }

    /// Takes a data set read from `origin` (named in errors). It must be
    /// sampled at the simulation's step, every vehicle must have its labels,
    /// and tracks must be contiguous.
    pub fn new(data: Dataset, origin: &str) -> Result<Self, ScenesError> {
        let bad = |message: String| ScenesError::Data { origin: origin.to_string(), message };
        if (data.info.dt - DT).abs() > 1e-9 {
            return Err(bad(format!(
                "sampled every {} s; episodes need the simulation's step of {DT} s",
                data.info.dt
            )));
        }
        if data.frames.is_empty() {
            return Err(bad("has no frames".into()));
        }
        if data.info.synthesis.is_some() {
            return Err(bad("is a synthesized data set (DSD): its windows are no timeline to start episodes in; \
                 it serves replay's expert table only"
                .into()));
        }
        let scenario = Scenario::from_toml(&data.info.scenario_toml, &format!("embedded in {origin}"))
            .map_err(|e| bad(e.to_string()))?;
        let styles = match (data.classified_styles(), data.styles.as_ref().and_then(|s| s.model.as_ref())) {
            (Some(styles), Some(model)) => Some((styles, StyleModel::from_proto(model).map_err(bad)?)),
            _ => None,
        };
        let labels: HashMap<u32, pb::VehicleInfo> = data.vehicles.into_iter().map(|v| (v.id, v)).collect();
        let mut tracks: HashMap<u32, Track> = HashMap::new();
        for (f, frame) in data.frames.iter().enumerate() {
            for (k, &id) in frame.vehicle_id.iter().enumerate() {
                if !labels.contains_key(&id) {
                    return Err(bad(format!("frame {}: vehicle {id} has no /cusgail/vehicles record", frame.index)));
                }
                let track = tracks.entry(id).or_insert_with(|| Track { first: f, columns: Vec::new() });
                if track.first + track.columns.len() != f {
                    return Err(bad(format!("frame {}: vehicle {id} reappears after leaving", frame.index)));
                }
                track.columns.push(k as u32);
            }
        }
        // Imported data were driven by people, the simulation's by its own drivers.
        let log_replay = data.info.import.is_some();
        Ok(Self { scenario, frames: data.frames, labels, tracks, styles, log_replay })
    }

    /// Whether episodes replay the uncontrolled vehicles from the log (by
    /// default: the data set is imported) or leave them to the simulation's drivers.
    pub fn log_replay(&self) -> bool {
        self.log_replay
    }

    /// Who drives the vehicles the policy does not, in words for the logs.
    pub fn others_driven_by(&self) -> &'static str {
        if self.log_replay { "replayed from the log (imported data)" } else { "the simulation's drivers" }
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Recording time of frame `f`, s.
    fn time(&self, frame: usize) -> f64 {
        self.frames[frame].time
    }

    /// Frame `f`'s vehicles as [`Simulation::replace_vehicles`] takes them.
    fn scene(&self, f: usize) -> impl Iterator<Item = RecordedVehicle> + '_ {
        let frame = &self.frames[f];
        let lanes = self.scenario.road.lanes.len();
        frame.vehicle_id.iter().enumerate().map(move |(k, id)| {
            let track = &self.tracks[id];
            // The motion's last action is the expert's in the previous frame.
            let last_action = match f.checked_sub(1).and_then(|p| track.column(p)) {
                Some(c) => (self.frames[f - 1].acceleration[c] as f64, self.frames[f - 1].yaw_rate[c] as f64),
                None => (0.0, 0.0),
            };
            recorded_vehicle(frame, k, &self.labels[id], last_action, lanes)
        })
    }

    /// Frame `f`'s vehicles for the realism score, with their ids.
    pub fn states(&self, f: usize) -> Vec<(u32, VehicleState)> {
        let road = &self.scenario.road;
        self.scene(f).map(|v| (v.id, VehicleState::of(road, &v.motion, v.length, v.width))).collect()
    }

    /// Frames in the data set.
    pub fn frame_count(&self) -> usize {
        self.frames.len()
    }

    /// The driver classifier's style (1..=3) of vehicle `id`; 0 where the
    /// data set is not classified (the ground truth is never used here).
    fn style(&self, id: u32) -> u32 {
        self.styles.as_ref().and_then(|(styles, _)| styles.get(&id).copied()).unwrap_or(0)
    }

    /// The driver classifier, if the data set is classified.
    pub fn style_model(&self) -> Option<&StyleModel> {
        self.styles.as_ref().map(|(_, model)| model)
    }

    /// Picks a start frame uniformly among those whose tracks can last
    /// `horizon_steps` more steps, and up to `agents` of its vehicles: first,
    /// in random order, those whose track lasts the whole horizon, then the
    /// longest-lasting others; never a wrong-way vehicle. A frame without
    /// any vehicle to drive is passed over (up to a point).
    pub fn pick(&self, agents: usize, horizon_steps: usize, rng: &mut Rng) -> EpisodeStart {
        const TRIES: usize = 100;
        let starts = self.frames.len().saturating_sub(horizon_steps).max(1);
        let mut start = EpisodeStart { frame: 0, agents: Vec::new() };
        for _ in 0..TRIES {
            let frame = ((rng.uniform() * starts as f64) as usize).min(starts - 1);
            let recorded = &self.frames[frame];
            let mut whole = Vec::new();
            let mut partial = Vec::new();
            for (k, &id) in recorded.vehicle_id.iter().enumerate() {
                let wrong_way = recorded.heading_to_lane[k].cos() < 0.0
                    || RareBehaviours(self.labels[&id].rare_behaviours as u8).has(RareBehaviours::WRONG_WAY);
                if wrong_way {
                    continue;
                }
                let remaining = self.tracks[&id].last() - frame;
                if remaining >= horizon_steps { whole.push(id) } else { partial.push((remaining, id)) }
            }
            shuffle(&mut whole, rng);
            partial.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
            let mut chosen: Vec<u32> =
                whole.into_iter().chain(partial.into_iter().map(|(_, id)| id)).take(agents).collect();
            // In column order, which is the order of their vehicles in the simulation.
            chosen.sort_by_key(|id| self.tracks[id].column(frame));
            start = EpisodeStart { frame, agents: chosen };
            if !start.agents.is_empty() || agents == 0 {
                break;
            }
        }
        start
    }

    /// Vehicle `id`'s expert from frame `start` for up to `horizon_steps` steps.
    pub fn expert_window(&self, id: u32, start: usize, horizon_steps: usize) -> ExpertWindow {
        let track = &self.tracks[&id];
        let last = track.last().min(start + horizon_steps);
        let at = |f: usize| (&self.frames[f], track.column(f).expect("the window lies in the track"));
        let mut window = ExpertWindow::default();
        for f in start..=last {
            let (frame, c) = at(f);
            window.xy.push([frame.x[c], frame.y[c]]);
            if f > start {
                window.frames.push(FrameSample {
                    speed: frame.speed[c] as f64,
                    acceleration: frame.acceleration[c] as f64,
                    gap_to_leader: (frame.leader_id[c] != 0).then_some(frame.gap[c] as f64),
                });
            }
        }
        // One control per step: the horizon's, or up to and including the
        // last frame of a track that departs within it.
        let departs_within = track.last() < start + horizon_steps;
        let control_end = if departs_within { last + 1 } else { last };
        for f in start..control_end {
            let (frame, c) = at(f);
            window.controls.push([frame.acceleration[c] as f64, frame.yaw_rate[c] as f64]);
        }
        if departs_within {
            let departure = self.labels[&id].departure;
            window.collided = departure == pb::DepartureReason::Collision as i32;
            window.off_road = departure == pb::DepartureReason::OffRoad as i32;
        }
        window
    }
}

/// Why a policy cannot drive these envs.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PolicyMismatch {
    #[error("the policy was trained on observation schema {policy:016x}; this simulation's is {ours:016x}")]
    Schema { policy: u64, ours: u64 },
    #[error("the policy takes frames of {policy} features; this simulation's have {OBSERVATION_LEN}")]
    FrameLength { policy: u32 },
    #[error("the policy stacks {policy} history frames; these envs are set up for {ours}")]
    HistoryFrames { policy: u32, ours: usize },
    #[error(
        "the policy drives as a driver style, but the expert scenes have no driver-style classification: \
         run `cusgail data classify` on them (with `--model-from` the training data for other data sets)"
    )]
    Unclassified,
}

/// Checks that the scenes give every agent a style if `policy` needs one.
pub fn check_styles(policy: &Policy, scenes: &ExpertScenes) -> Result<(), PolicyMismatch> {
    if policy.architecture().style_classes > 0 && scenes.style_model().is_none() {
        return Err(PolicyMismatch::Unclassified);
    }
    Ok(())
}

/// Checks that `policy` reads the observations these envs write with
/// `history_frames` stacked frames.
pub fn check_policy(policy: &Policy, history_frames: usize) -> Result<(), PolicyMismatch> {
    let (policy_hash, ours) = (policy.schema().hash, schema_hash());
    if policy_hash != ours {
        return Err(PolicyMismatch::Schema { policy: policy_hash, ours });
    }
    let architecture = policy.architecture();
    if architecture.frame_len as usize != OBSERVATION_LEN {
        return Err(PolicyMismatch::FrameLength { policy: architecture.frame_len });
    }
    if architecture.frames as usize != history_frames {
        return Err(PolicyMismatch::HistoryFrames { policy: architecture.frames, ours: history_frames });
    }
    Ok(())
}

/// Fisher–Yates with the project's generator.
fn shuffle<T>(items: &mut [T], rng: &mut Rng) {
    for i in (1..items.len()).rev() {
        let j = ((rng.uniform() * (i + 1) as f64) as usize).min(i);
        items.swap(i, j);
    }
}

/// How an [`Env`] runs its episodes.
#[derive(Clone, Copy, Debug)]
pub struct EnvConfig {
    /// Frames per stacked observation (1 = the current frame only).
    pub history_frames: usize,
    /// Steps after which an episode is truncated.
    pub horizon_steps: usize,
    /// Latent codes of the policy (InfoGAIL): each agent draws one per
    /// episode; 0 for none.
    pub latent_codes: u32,
    /// Keep each agent's path, controls and frames for the metrics.
    pub record: bool,
    /// Measure each agent's distance from its style's centre (DC); needs
    /// classified expert scenes.
    pub style_distance: bool,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            history_frames: 4,
            horizon_steps: DEFAULT_HORIZON_STEPS,
            latent_codes: 0,
            record: false,
            style_distance: false,
        }
    }
}

/// The policy inputs of every live agent of one or more envs, row by row.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// Rows × history frames × [`OBSERVATION_LEN`].
    pub observations: Vec<f32>,
    pub styles: Vec<u32>,
    /// Distance of each agent's last moment from its style's centre
    /// (driver classifier units); empty unless [`EnvConfig::style_distance`].
    pub style_distances: Vec<f32>,
    /// Empty unless the policy has latent codes.
    pub latents: Vec<u32>,
    pub commands: Vec<u32>,
    pub agent_ids: Vec<u32>,
}

impl Batch {
    pub fn clear(&mut self) {
        self.observations.clear();
        self.styles.clear();
        self.style_distances.clear();
        self.latents.clear();
        self.commands.clear();
        self.agent_ids.clear();
    }

    pub fn len(&self) -> usize {
        self.agent_ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.agent_ids.is_empty()
    }

    pub fn input(&self) -> PolicyInput<'_> {
        PolicyInput {
            observations: &self.observations,
            styles: &self.styles,
            latents: &self.latents,
            commands: &self.commands,
        }
    }
}

/// What one step did to one agent.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StepResult {
    pub agent_id: u32,
    /// Collided or left the road: the episode ended in a terminal state.
    pub done: bool,
    /// Reached the end of the road, took an exit, or the horizon came.
    pub truncated: bool,
    pub collision: bool,
    pub off_road: bool,
}

/// Sets the indicator features of a terminal step in the newest frame of a
/// stacked observation, as expert samples flag a track's last frame.
pub fn mark_terminal(observation: &mut [f32], result: &StepResult) {
    let newest = observation.len() - OBSERVATION_LEN;
    observation[newest + Feature::Collision as usize] = result.collision as u8 as f32;
    observation[newest + Feature::OffRoad as usize] = result.off_road as u8 as f32;
}

/// How an agent's episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AgentEnd {
    Departed(DepartureReason),
    Horizon,
}

/// What an agent did in its episode (with [`EnvConfig::record`]).
#[derive(Clone, Debug, Default)]
pub struct AgentRecord {
    /// World positions: the start, then after each step.
    pub xy: Vec<[f64; 2]>,
    /// (acceleration, yaw rate) realised in each step.
    pub controls: Vec<[f64; 2]>,
    /// The states after each step while on the road.
    pub frames: Vec<FrameSample>,
}

/// One policy-controlled vehicle in an episode.
#[derive(Clone, Debug)]
pub struct Agent {
    pub id: u32,
    /// The driver classifier's style of its recorded driver, 1..=3 (0 on
    /// unclassified data).
    pub style: u32,
    pub latent: u32,
    /// Its index in the simulation's vehicles while it drives.
    index: Option<usize>,
    pub end: Option<AgentEnd>,
    history: History,
    /// Its last moment's style frames (with [`EnvConfig::style_distance`]).
    style_window: VecDeque<StyleFrame>,
    /// Its latest moment's distance from its style's centre.
    style_distance: f32,
    /// Its latest moment's calibration, where the classifier uses one: the
    /// next moment's starts from it.
    calibration: Option<Calibration>,
    /// Steps it has been observed.
    observed_steps: usize,
    pub record: AgentRecord,
}

/// One simulation running episodes from expert scenes.
pub struct Env<'s> {
    scenes: &'s ExpertScenes,
    config: EnvConfig,
    sim: Simulation,
    start: usize,
    steps: usize,
    /// In the order of their vehicles in the simulation, which steps keep.
    agents: Vec<Agent>,
    /// Agents observed for the coming step, in batch order.
    observed: Vec<usize>,
    frame: Vec<f32>,
    actions: Vec<(usize, Action)>,
}

impl<'s> Env<'s> {
    /// An env whose simulation (arrivals, driver variation) draws from
    /// `seed`; it holds no episode until [`Self::reset`].
    pub fn new(scenes: &'s ExpertScenes, config: EnvConfig, seed: u64) -> Self {
        assert!(config.history_frames >= 1, "a history holds at least the current frame");
        assert!(
            !config.style_distance || scenes.style_model().is_some(),
            "style distances need classified expert scenes (checked by the caller)"
        );
        Self {
            scenes,
            config,
            sim: Simulation::new(&scenes.scenario, seed),
            start: 0,
            steps: 0,
            agents: Vec::new(),
            observed: Vec::new(),
            frame: vec![0.0; OBSERVATION_LEN],
            actions: Vec::new(),
        }
    }

    /// Lets each agent's own expert driver (IDM and MOBIL, with its style's
    /// parameters) drive it from now on: [`Self::step`] then ignores the
    /// actions it is given. The classic microsimulator in a policy's place.
    pub fn let_drivers_drive_agents(&mut self) {
        self.sim.let_drivers_drive_controlled();
    }

    pub fn simulation(&self) -> &Simulation {
        &self.sim
    }

    /// The simulation's vehicles for the realism score, with their ids.
    pub fn states(&self) -> Vec<(u32, VehicleState)> {
        let road = &self.scenes.scenario.road;
        self.sim.vehicles().iter().map(|v| (v.id, VehicleState::of(road, &v.motion, v.length, v.width))).collect()
    }

    /// The episode's start frame.
    pub fn start_frame(&self) -> usize {
        self.start
    }

    /// Steps taken in this episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    pub fn agents(&self) -> &[Agent] {
        &self.agents
    }

    /// True when every agent's episode has ended (or none began).
    pub fn finished(&self) -> bool {
        self.agents.iter().all(|a| a.end.is_some())
    }

    /// Starts an episode with up to `controlled_agents` policy-driven
    /// vehicles, picked by [`ExpertScenes::pick`] with `rng`. Their histories
    /// begin with the frames recorded before the start.
    pub fn reset(&mut self, controlled_agents: usize, rng: &mut Rng) {
        let start = self.scenes.pick(controlled_agents, self.config.horizon_steps, rng);
        self.start = start.frame;
        self.steps = 0;
        self.observed.clear();
        self.agents.clear();
        for id in start.agents {
            let latent = if self.config.latent_codes > 0 {
                (rng.next_u64() % self.config.latent_codes as u64) as u32
            } else {
                0
            };
            self.agents.push(Agent {
                id,
                style: self.scenes.style(id),
                latent,
                index: None,
                end: None,
                history: History::new(self.config.history_frames),
                style_window: VecDeque::new(),
                style_distance: 0.0,
                calibration: None,
                observed_steps: 0,
                record: AgentRecord::default(),
            });
        }
        let earliest = self.start.saturating_sub(self.config.history_frames - 1);
        for f in earliest..=self.start {
            self.sim.replace_vehicles(self.scenes.time(f), self.scenes.scene(f));
            let ids = &self.scenes.frames[f].vehicle_id;
            for agent in &mut self.agents {
                if let Some(index) = ids.iter().position(|&id| id == agent.id) {
                    agent.index = Some(index);
                    if f < self.start {
                        observe(&self.sim, index, Terminal::default(), &mut self.frame);
                        agent.history.push(&self.frame);
                    }
                }
            }
        }
        for agent in &mut self.agents {
            let index = agent.index.expect("agents are picked from the start frame");
            self.sim.set_controlled(index, true);
            if self.config.record {
                let m = &self.sim.vehicles()[index].motion;
                let (x, y) = self.scenes.scenario.road.reference.to_world(m.s, m.d);
                agent.record.xy.reserve(self.config.horizon_steps + 1);
                agent.record.xy.push([x, y]);
            }
        }
    }

    /// Appends every live agent's inputs for the coming step to `batch` and
    /// returns their rows. Call it once before each [`Self::step`].
    pub fn observe(&mut self, batch: &mut Batch) -> Range<usize> {
        assert!(self.observed.is_empty(), "observe is called once per step");
        let first = batch.len();
        let stacked = self.config.history_frames * OBSERVATION_LEN;
        for (a, agent) in self.agents.iter_mut().enumerate() {
            let Some(index) = agent.index else { continue };
            observe(&self.sim, index, Terminal::default(), &mut self.frame);
            agent.history.push(&self.frame);
            let row = batch.observations.len();
            batch.observations.resize(row + stacked, 0.0);
            agent.history.stacked(&mut batch.observations[row..]);
            batch.styles.push(agent.style);
            if self.config.style_distance {
                let model = self.scenes.style_model().expect("checked in Env::new");
                if agent.style_window.len() == model.window_frames() {
                    agent.style_window.pop_front();
                }
                agent.style_window.push_back(style_frame(&self.sim, index));
                // A new moment every stride, as the classifier takes them
                // from recorded tracks; its distance holds until the next.
                if agent.observed_steps % model.stride_frames() == 0 && agent.style != 0 {
                    let window = agent.style_window.make_contiguous();
                    let calibration =
                        model.needs_calibration().then(|| calibrate(window, agent.calibration.as_ref())).flatten();
                    agent.calibration = calibration.or(agent.calibration);
                    let moment = moment_features(window, calibration.as_ref());
                    agent.style_distance = model.distance(&moment, agent.style) as f32;
                }
                batch.style_distances.push(agent.style_distance);
            }
            agent.observed_steps += 1;
            if self.config.latent_codes > 0 {
                batch.latents.push(agent.latent);
            }
            let v = &self.sim.vehicles()[index];
            let section = self.sim.section_of(index);
            let road_type = v.lane.map_or(section.road_type_off_lanes, |l| section.lanes[l].road_type);
            batch.commands.push(Command::of(road_type, section.signs_ahead) as u32);
            batch.agent_ids.push(agent.id);
            self.observed.push(a);
        }
        first..batch.len()
    }

    /// Applies `actions` (one (acceleration, yaw rate) pair per row that
    /// [`Self::observe`] returned, in order) and appends to `results` what
    /// happened to each of those agents.
    pub fn step(&mut self, actions: &[f32], results: &mut Vec<StepResult>) {
        assert_eq!(actions.len(), 2 * self.observed.len(), "one action per observed agent");
        self.actions.clear();
        if !self.sim.drivers_drive_controlled() {
            for (&a, action) in self.observed.iter().zip(actions.chunks_exact(2)) {
                let index = self.agents[a].index.expect("observed agents drive");
                self.actions.push((index, Action { acceleration: action[0] as f64, yaw_rate: action[1] as f64 }));
            }
        }
        if self.scenes.log_replay {
            // The recording's next frame (none past its end), but for the agents' own records.
            let next = self.start + self.steps + 1;
            let recorded = self.scenes.frames.get(next).map(|_| self.scenes.scene(next)).into_iter().flatten();
            let agents = &self.agents;
            let others = recorded.filter(|v| !agents.iter().any(|a| a.id == v.id));
            self.sim.step_replayed(&self.actions, others);
        } else {
            self.sim.step_with(&self.actions);
        }
        self.steps += 1;
        let road = &self.scenes.scenario.road;
        let record = self.config.record;
        for departure in self.sim.drain_departures().filter(|d| d.vehicle.controlled) {
            let agent =
                self.agents.iter_mut().find(|a| a.id == departure.vehicle.id).expect("controlled vehicles are agents");
            agent.index = None;
            agent.end = Some(AgentEnd::Departed(departure.reason));
            if record {
                let m = &departure.vehicle.motion;
                let (x, y) = road.reference.to_world(m.s, m.d);
                agent.record.xy.push([x, y]);
                agent.record.controls.push([m.acceleration, m.yaw_rate]);
            }
        }
        // Departures keep the order of the vehicles that stay, and arrivals
        // come last: the k-th controlled vehicle is the k-th driving agent.
        let mut driving = self.agents.iter_mut().filter(|a| a.index.is_some());
        for (index, v) in self.sim.vehicles().iter().enumerate().filter(|(_, v)| v.controlled) {
            let agent = driving.next().expect("every controlled vehicle is an agent");
            debug_assert_eq!(agent.id, v.id);
            agent.index = Some(index);
            if record {
                let m = &v.motion;
                let (x, y) = road.reference.to_world(m.s, m.d);
                agent.record.xy.push([x, y]);
                agent.record.controls.push([m.acceleration, m.yaw_rate]);
                let gap_to_leader = self.sim.leader(index).map(|l| l.gap);
                agent.record.frames.push(FrameSample { speed: m.speed, acceleration: m.acceleration, gap_to_leader });
            }
        }
        let horizon = self.steps >= self.config.horizon_steps;
        for &a in &self.observed {
            let agent = &mut self.agents[a];
            if horizon && let Some(index) = agent.index.take() {
                agent.end = Some(AgentEnd::Horizon);
                // Its driver takes over what is left of its run.
                self.sim.set_controlled(index, false);
            }
            let (collision, off_road) = match agent.end {
                Some(AgentEnd::Departed(DepartureReason::Collision)) => (true, false),
                Some(AgentEnd::Departed(DepartureReason::OffRoad)) => (false, true),
                _ => (false, false),
            };
            results.push(StepResult {
                agent_id: agent.id,
                done: collision || off_road,
                truncated: agent.end.is_some() && !(collision || off_road),
                collision,
                off_road,
            });
        }
        self.observed.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::scenes;
    use cusgail_sim::metrics::{AgentRun, micro_metrics};

    #[test]
    fn a_synthesized_data_set_is_refused_for_episodes() {
        let mut data = cusgail_dataset::read(&crate::testing::dataset()).unwrap();
        data.info.synthesis = Some(Default::default());
        let Err(error) = ExpertScenes::new(data, "dsd.mcap") else { panic!("a synthesized data set was accepted") };
        let error = error.to_string();
        assert!(error.contains("dsd.mcap") && error.contains("synthesized data set"), "{error}");
    }

    #[test]
    fn reset_gives_n_agents_with_finite_observations_of_the_right_length() {
        let scenes = scenes();
        let config = EnvConfig { history_frames: 3, horizon_steps: 100, ..EnvConfig::default() };
        let mut env = Env::new(scenes, config, 1);
        assert!(env.finished(), "no episode before the first reset");
        env.reset(5, &mut Rng::new(2));
        assert_eq!(env.agents().len(), 5);
        let mut batch = Batch::default();
        assert_eq!(env.observe(&mut batch), 0..5);
        assert_eq!(batch.observations.len(), 5 * 3 * OBSERVATION_LEN);
        assert!(batch.observations.iter().all(|x| x.is_finite()));
        assert!(batch.styles.iter().all(|s| (1..=3).contains(s)));
        assert!(batch.commands.iter().all(|&c| (c as usize) < Command::COUNT));
        let ids: Vec<u32> = env.agents().iter().map(|a| a.id).collect();
        assert_eq!(batch.agent_ids, ids);
        let start = env.start_frame();
        for agent in env.agents() {
            let index = agent.index.unwrap();
            let v = &env.simulation().vehicles()[index];
            assert!(v.controlled && !v.wrong_way && v.id == agent.id);
            let expert = scenes.expert_window(agent.id, start, 100);
            assert_eq!(expert.xy.len(), 101, "the track lasts the whole horizon");
        }
        let drivers = env.simulation().vehicles().iter().filter(|v| !v.controlled).count();
        assert!(drivers > 5, "the rest of the scene is driven by the experts' models");
    }

    /// Into `actions`, each observed agent's recorded control at this step.
    fn expert_controls(env: &Env<'_>, experts: &[ExpertWindow], batch: &Batch, actions: &mut Vec<f32>) {
        actions.clear();
        for &id in &batch.agent_ids {
            let a = env.agents().iter().position(|a| a.id == id).unwrap();
            let [acceleration, yaw_rate] = experts[a].controls[env.steps()];
            actions.extend([acceleration as f32, yaw_rate as f32]);
        }
    }

    #[test]
    fn imported_scenes_replay_the_other_vehicles_from_the_log() {
        let mut data = cusgail_dataset::read(&crate::testing::dataset()).unwrap();
        assert!(!ExpertScenes::new(data.clone(), "generated").unwrap().log_replay(), "generated: the drivers");
        data.info.import = Some(pb::Import::default());
        let scenes = ExpertScenes::new(data, "imported").unwrap();
        assert!(scenes.log_replay(), "imported: the log");
        let config = EnvConfig { history_frames: 1, horizon_steps: 50, ..EnvConfig::default() };
        let mut env = Env::new(&scenes, config, 4);
        env.reset(3, &mut Rng::new(5));
        let start = env.start_frame();
        let experts: Vec<ExpertWindow> = env.agents().iter().map(|a| scenes.expert_window(a.id, start, 50)).collect();
        let agent_ids: Vec<u32> = env.agents().iter().map(|a| a.id).collect();
        let (mut batch, mut actions, mut results) = (Batch::default(), Vec::new(), Vec::new());
        while !env.finished() {
            batch.clear();
            env.observe(&mut batch);
            expert_controls(&env, &experts, &batch, &mut actions);
            results.clear();
            env.step(&actions, &mut results);
            // Everyone but the agents is exactly where the recording has them.
            let frame = &scenes.frames[start + env.steps()];
            let mut want: Vec<(u32, f64)> = frame
                .vehicle_id
                .iter()
                .zip(&frame.s)
                .filter(|(id, _)| !agent_ids.contains(id))
                .map(|(&id, &s)| (id, s))
                .collect();
            let mut got: Vec<(u32, f64)> = env
                .simulation()
                .vehicles()
                .iter()
                .filter(|v| !agent_ids.contains(&v.id))
                .map(|v| (v.id, v.motion.s))
                .collect();
            want.sort_by_key(|w| w.0);
            got.sort_by_key(|g| g.0);
            assert_eq!(got, want, "step {}", env.steps());
        }
        assert!(env.agents().iter().all(|a| a.end == Some(AgentEnd::Horizon)), "nobody crashed replaying its expert");
    }

    #[test]
    fn replaying_the_experts_controls_keeps_agents_on_their_tracks() {
        let scenes = scenes();
        let config = EnvConfig {
            history_frames: 1,
            horizon_steps: 50,
            record: true,
            style_distance: true,
            ..EnvConfig::default()
        };
        let mut env = Env::new(scenes, config, 4);
        env.reset(5, &mut Rng::new(5));
        let start = env.start_frame();
        let experts: Vec<ExpertWindow> = env.agents().iter().map(|a| scenes.expert_window(a.id, start, 50)).collect();
        let (mut batch, mut actions, mut results) = (Batch::default(), Vec::new(), Vec::new());
        let classified = &scenes.styles.as_ref().expect("the fixture is classified").0;
        while !env.finished() {
            batch.clear();
            env.observe(&mut batch);
            // Each agent drives as its recorded driver's classified style, and
            // its distance from that style's centre is measured every step.
            assert_eq!(batch.style_distances.len(), batch.len());
            assert!(batch.style_distances.iter().all(|d| d.is_finite() && *d >= 0.0));
            assert!(batch.agent_ids.iter().zip(&batch.styles).all(|(id, s)| classified[id] == *s));
            expert_controls(&env, &experts, &batch, &mut actions);
            results.clear();
            env.step(&actions, &mut results);
        }
        assert!(env.agents().iter().all(|a| a.end == Some(AgentEnd::Horizon)), "nobody crashed replaying its expert");
        let runs: Vec<AgentRun<'_>> = env
            .agents()
            .iter()
            .zip(&experts)
            .map(|(a, e)| AgentRun {
                agent_xy: &a.record.xy,
                expert_xy: &e.xy,
                agent_controls: &a.record.controls,
                expert_controls: &e.controls,
            })
            .collect();
        let m = micro_metrics(&runs, DT);
        // Centimetres after seconds: the start state and the controls line up
        // with the recording.
        let at = |h: usize| m.rmse_at_horizon_s[h].1.unwrap();
        assert!(at(0) < 0.02 && at(1) < 0.05 && at(3) < 0.25, "{m:?}");
        assert!(m.mce.unwrap() < 1e-6, "the realised controls are the expert's: {m:?}");
    }
}
