//! The simulation: vehicles on a [`Road`], stepped at 10 Hz by expert drivers.
//!
//! One [`Simulation::step`] is: every driver decides an action from the state
//! at the start of the step (IDM, MOBIL every second, lateral control), all
//! vehicles move, vehicles that reached the end, took an exit, left the road
//! or collided depart, and new vehicles enter by Poisson arrivals per entry.
//!
//! Neighbours come from per-lane occupancy lists sorted by `s` and rebuilt
//! once per step; a vehicle is listed in every lane its footprint touches, so
//! leaders, lane-change gaps, collisions and observations all read the same
//! lists. Nothing allocates in the step
//! once the buffers have grown.
//!
//! What drivers and observations read many times per vehicle is derived once,
//! when the vehicle moves: the trigonometry of its heading and its road
//! section ([`RoadSections`], the lane layout answered per stretch of road),
//! and, with the lists, its place in its own lane's list. Each derived value
//! is exactly what the direct computation gives, so caching changes no bit.
//!
//! Policy-controlled vehicles ([`Simulation::set_controlled`]) take the
//! actions given to [`Simulation::step_with`] instead of their driver's: no
//! decisions of their own, their lane is wherever their centre is, and they
//! depart (collision, off-road, end, exit) like any other vehicle, which
//! [`Departure::vehicle`]'s `controlled` flag tells. Everyone else reacts to
//! them as to any vehicle (they lead, follow and block as their boxes do).
//!
//! Determinism: all randomness comes from [`Rng`] streams seeded from the run
//! seed; iteration orders are fixed, so a seed gives a bit-identical run.

use crate::driver::{DriverParams, Manoeuvre, RareBehaviours, Style};
use crate::rng::Rng;
use crate::road::{LOOKAHEAD_M, LaneKind, Road, RoadSections, Section, SignalState};
use crate::scenario::{Demand, Scenario};
use crate::vehicle::{Action, Motion, OrientedBox, VehicleId};
use std::f64::consts::PI;

/// Simulation step, s (design §3: 10 Hz).
pub const DT: f64 = 0.1;
/// Drivers reconsider lanes once a second, staggered over the steps.
const DECISION_PERIOD_STEPS: u64 = 10;
/// Keep-right bias of MOBIL, m/s².
const KEEP_RIGHT_BIAS: f64 = 0.3;
/// A lane that ends within this distance is not chosen discretionarily, m.
const AVOID_ENDING_LANE_M: f64 = 200.0;
/// Mandatory lane changes grow urgent over this distance before a lane end, m.
const MANDATORY_HORIZON_M: f64 = 300.0;

/// Counts of the manoeuvres a vehicle performed (ground-truth labels).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BehaviourEvents {
    pub lane_changes: u16,
    pub overtakes: u16,
    pub cut_ins: u16,
    pub restricted_entries: u16,
    pub red_light_runs: u16,
}

#[derive(Clone, Debug)]
pub struct Vehicle {
    pub id: VehicleId,
    pub style: Style,
    pub params: DriverParams,
    pub rare: RareBehaviours,
    pub length: f64,
    pub width: f64,
    pub motion: Motion,
    /// Lane that holds the vehicle's centre, if any.
    pub lane: Option<usize>,
    /// Lane being changed into.
    pub target_lane: Option<usize>,
    /// What it is doing this frame.
    pub manoeuvre: Manoeuvre,
    /// The exit lane this vehicle is routed to, if it leaves by a ramp.
    pub exit_lane: Option<usize>,
    pub wrong_way: bool,
    /// Driven by the actions given to [`Simulation::step_with`], not by its driver.
    pub controlled: bool,
    pub entered_at: f64,
    pub events: BehaviourEvents,
    /// The vehicle being overtaken and since when, until this one is back
    /// in its lane (or gives up).
    overtaking: Option<(VehicleId, f64)>,
    /// Label of the lane change in progress.
    change_label: Manoeuvre,
    /// Whether the lane change in progress goes to the right (an overtaking
    /// driver's return).
    changing_right: bool,
}

impl Vehicle {
    pub fn oriented_box(&self) -> OrientedBox {
        OrientedBox {
            s: self.motion.s,
            d: self.motion.d,
            heading: self.motion.heading,
            half_length: 0.5 * self.length,
            half_width: 0.5 * self.width,
        }
    }
}

/// A vehicle as a recording knows it, for [`Simulation::replace_vehicles`].
#[derive(Clone, Debug)]
pub struct RecordedVehicle {
    pub id: VehicleId,
    pub style: Style,
    pub length: f64,
    pub width: f64,
    pub wrong_way: bool,
    pub lane: Option<usize>,
    /// The exit lane it is routed to, if known: its driver heads there.
    pub exit_lane: Option<usize>,
    pub motion: Motion,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepartureReason {
    /// Reached the end of its route (the road end, or the start of a
    /// restricted lane for a wrong-way vehicle).
    ReachedEnd,
    TookExit,
    Collision,
    OffRoad,
}

#[derive(Clone, Debug)]
pub struct Departure {
    pub vehicle: Vehicle,
    pub time: f64,
    pub reason: DepartureReason,
}

/// One vehicle's place in a lane's occupancy list.
#[derive(Clone, Copy, Debug)]
pub struct Occupant {
    pub s: f64,
    pub index: u32,
}

/// The nearest vehicle ahead and the bumper-to-bumper gap to it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Leader {
    pub index: u32,
    pub gap: f64,
}

#[derive(Clone, Debug)]
struct EntryState {
    lane: usize,
    rate: f64,
    exit_lane: Option<usize>,
    exit_share: f64,
    next_arrival: f64,
    queued: u32,
    /// The next vehicle to enter, drawn once so that waiting for space does
    /// not re-roll it (which would bias the sizes that get in).
    pending: Option<Vehicle>,
    rng: Rng,
}

/// What one driver decided this step.
#[derive(Clone, Copy, Debug)]
struct Decision {
    action: Action,
    lane_change: Option<(usize, Manoeuvre)>,
}

/// What a step and the observations read, many times over, of a vehicle's
/// current motion, derived once whenever it moves or enters: `sin_cos` of the
/// heading was the largest single cost of a step (each leader candidate,
/// occupancy test, IDM speed and observation recomputed it), and the road
/// section replaces scans over lanes, lines and pieces.
#[derive(Clone, Copy, Debug)]
struct MotionTerms {
    sin_cos: (f64, f64),
    /// [`OrientedBox::lateral_half_extent`] of the vehicle's box.
    lateral_half_extent: f64,
    /// [`Motion::speed_along`].
    speed_along: f64,
    /// The [`RoadSections`] index of the section that holds the vehicle.
    section: usize,
}

impl MotionTerms {
    /// The terms of `v`, which lies in road section `section`.
    fn of(v: &Vehicle, section: usize) -> Self {
        let sin_cos = v.motion.heading.sin_cos();
        Self {
            sin_cos,
            lateral_half_extent: v.oriented_box().lateral_half_extent_with_heading_sin_cos(sin_cos),
            speed_along: v.motion.speed * sin_cos.1,
            section,
        }
    }
}

#[derive(Clone)]
pub struct Simulation {
    road: Road,
    sections: RoadSections,
    demand: Demand,
    time: f64,
    steps: u64,
    vehicles: Vec<Vehicle>,
    /// Per vehicle (index-aligned with `vehicles`), terms of its current motion.
    terms: Vec<MotionTerms>,
    occupancy: Vec<Vec<Occupant>>,
    /// Per lane, vehicles changing into it whose footprint has not reached it
    /// yet: a gap others may not take at the same time.
    claims: Vec<Vec<Occupant>>,
    leaders: Vec<Option<Leader>>,
    /// Per vehicle, its place in the occupancy list of its own lane, if it is
    /// listed there, noted while finding leaders: drivers and observations
    /// split that list at the vehicle, which otherwise takes a binary search.
    own_lane_slots: Vec<Option<u32>>,
    decisions: Vec<Decision>,
    departing: Vec<Option<DepartureReason>>,
    entries: Vec<EntryState>,
    departures: Vec<Departure>,
    next_id: VehicleId,
    /// Reused buffer for removing departed vehicles without reallocating.
    spare: Vec<Vehicle>,
}

impl Simulation {
    /// An empty road at time 0; traffic enters as the simulation steps.
    pub fn new(scenario: &Scenario, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let entries = scenario
            .demand
            .entries
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let mut entry_rng = rng.fork(i as u64);
                let next_arrival = if e.rate > 0.0 { entry_rng.exponential(e.rate) } else { f64::INFINITY };
                EntryState {
                    lane: e.lane,
                    rate: e.rate,
                    exit_lane: e.exit_lane,
                    exit_share: e.exit_share,
                    next_arrival,
                    queued: 0,
                    pending: None,
                    rng: entry_rng,
                }
            })
            .collect();
        Self {
            occupancy: vec![Vec::new(); scenario.road.lanes.len()],
            claims: vec![Vec::new(); scenario.road.lanes.len()],
            road: scenario.road.clone(),
            sections: RoadSections::new(&scenario.road),
            demand: scenario.demand.clone(),
            time: 0.0,
            steps: 0,
            vehicles: Vec::new(),
            terms: Vec::new(),
            leaders: Vec::new(),
            own_lane_slots: Vec::new(),
            decisions: Vec::new(),
            departing: Vec::new(),
            entries,
            departures: Vec::new(),
            next_id: 1,
            spare: Vec::new(),
        }
    }

    pub fn road(&self) -> &Road {
        &self.road
    }

    pub fn time(&self) -> f64 {
        self.time
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Vehicles on the road, in order of entry.
    pub fn vehicles(&self) -> &[Vehicle] {
        &self.vehicles
    }

    /// Occupancy list of a lane, sorted by `s`.
    pub fn occupants(&self, lane: usize) -> &[Occupant] {
        &self.occupancy[lane]
    }

    /// Where the occupancy list of `lane` splits at the vehicle at `index` in
    /// [`Self::vehicles`]: the number of occupants with a smaller `s`.
    pub fn split_point(&self, lane: usize, index: usize) -> usize {
        let list = &self.occupancy[lane];
        let s = self.vehicles[index].motion.s;
        match self.own_lane_slots[index] {
            // Listed at `slot`: only occupants at the same `s` can precede it there.
            Some(slot) if self.vehicles[index].lane == Some(lane) => {
                list[..slot as usize].iter().rposition(|o| o.s < s).map_or(0, |before| before + 1)
            }
            _ => split_at_s(list, s),
        }
    }

    /// Leader of the vehicle at `index` in [`Self::vehicles`].
    pub fn leader(&self, index: usize) -> Option<Leader> {
        self.leaders[index]
    }

    /// Speed along the road of the vehicle at `index` in [`Self::vehicles`]:
    /// its [`Motion::speed_along`], kept from when it last moved.
    pub fn speed_along(&self, index: usize) -> f64 {
        self.terms[index].speed_along
    }

    /// The road section that holds the vehicle at `index` in [`Self::vehicles`].
    pub fn section_of(&self, index: usize) -> &Section {
        self.sections.section(self.terms[index].section)
    }

    /// Vehicles waiting to enter, per entry (a demand the road cannot take shows here).
    pub fn queued(&self) -> Vec<u32> {
        self.entries.iter().map(|e| e.queued).collect()
    }

    /// Replaces every vehicle by recorded ones at `time`, so that
    /// [`crate::observation::observe`] sees a recorded scene exactly as it
    /// would see a simulated one (expert samples, episode starts). Drivers of
    /// recorded vehicles get their style's central parameters. Arrivals start
    /// afresh from `time` (an episode starting late in a recording must not
    /// find every arrival since time 0 queued at the entries), and new
    /// vehicles get ids above the recorded ones.
    pub fn replace_vehicles(&mut self, time: f64, recorded: impl IntoIterator<Item = RecordedVehicle>) {
        self.time = time;
        self.vehicles.clear();
        self.terms.clear();
        for r in recorded {
            let wrong_way = r.wrong_way;
            let v = Vehicle {
                id: r.id,
                style: r.style,
                params: DriverParams::of_style(r.style),
                rare: RareBehaviours(if wrong_way { RareBehaviours::WRONG_WAY } else { 0 }),
                length: r.length,
                width: r.width,
                motion: r.motion,
                lane: r.lane,
                target_lane: None,
                manoeuvre: if wrong_way { Manoeuvre::WrongWay } else { Manoeuvre::LaneKeeping },
                exit_lane: r.exit_lane,
                wrong_way,
                controlled: false,
                entered_at: time,
                events: BehaviourEvents::default(),
                overtaking: None,
                change_label: Manoeuvre::LaneKeeping,
                changing_right: false,
            };
            self.terms.push(MotionTerms::of(&v, self.sections.locate(v.motion.s)));
            self.vehicles.push(v);
        }
        self.departing.clear();
        self.departing.resize(self.vehicles.len(), None);
        for entry in &mut self.entries {
            entry.queued = 0;
            entry.pending = None;
            entry.next_arrival =
                if entry.rate > 0.0 { time + entry.rng.exponential(entry.rate) } else { f64::INFINITY };
        }
        let above_recorded = self.vehicles.iter().map(|v| v.id + 1).max().unwrap_or(1);
        self.next_id = self.next_id.max(above_recorded);
        self.rebuild_occupancy();
        self.find_leaders();
    }

    /// Hands the vehicle at `index` in [`Self::vehicles`] to an external
    /// policy (`true`) or back to its driver (`false`). A lane change its
    /// driver had begun is dropped either way: a controlled vehicle's lane is
    /// wherever its centre is, and a driver taking over starts from there.
    pub fn set_controlled(&mut self, index: usize, controlled: bool) {
        let v = &mut self.vehicles[index];
        v.controlled = controlled;
        v.target_lane = None;
        v.overtaking = None;
        v.change_label = Manoeuvre::LaneKeeping;
        v.changing_right = false;
    }

    /// Vehicles that departed since the last call.
    pub fn drain_departures(&mut self) -> std::vec::Drain<'_, Departure> {
        self.departures.drain(..)
    }

    /// Advances the simulation by [`DT`], every vehicle driven by its driver
    /// (controlled ones coast: see [`Self::step_with`]).
    pub fn step(&mut self) {
        self.step_with(&[]);
    }

    /// Advances the simulation by [`DT`], the controlled vehicles at the given
    /// indices in [`Self::vehicles`] taking the given actions (clamped by
    /// [`Motion::advance`]'s bounds); a controlled vehicle given none takes
    /// the zero action. Indices are those before the step: departures and
    /// arrivals renumber vehicles.
    ///
    /// # Panics
    /// If an index is out of range or its vehicle is not controlled.
    pub fn step_with(&mut self, actions: &[(usize, Action)]) {
        self.decisions.clear();
        for i in 0..self.vehicles.len() {
            let decision = self.decide(i);
            self.decisions.push(decision);
        }
        for &(i, action) in actions {
            assert!(self.vehicles[i].controlled, "an action for vehicle {i}, which is not policy-controlled");
            self.decisions[i].action = action;
        }
        self.departing.clear();
        self.departing.resize(self.vehicles.len(), None);
        for i in 0..self.vehicles.len() {
            let Decision { action, lane_change } = self.decisions[i];
            if let Some((target, label)) = lane_change {
                let leader_id = self.leaders[i].map(|l| self.vehicles[l.index as usize].id);
                begin_lane_change(&mut self.vehicles[i], target, label, leader_id, self.time);
            }
            let before = self.terms[i];
            let v = &mut self.vehicles[i];
            let s_before = v.motion.s;
            let curvature = self.sections.section(before.section).curvature;
            v.motion.advance_with_heading_sin_cos(action, curvature, DT, before.sin_cos);
            let after = MotionTerms::of(v, self.sections.locate_from(v.motion.s, before.section));
            self.terms[i] = after;
            let time = self.time + DT;
            self.departing[i] =
                settle(v, &self.road, self.sections.section(after.section), s_before, time, after.lateral_half_extent);
        }
        self.time += DT;
        self.steps += 1;
        self.remove_departed();
        self.rebuild_occupancy();
        if self.detect_collisions() {
            self.remove_departed();
            self.rebuild_occupancy();
        }
        self.spawn_arrivals();
        self.find_leaders();
    }

    /// What the driver of vehicle `i` does this step; a controlled vehicle
    /// has no driver, and waits for its action.
    fn decide(&self, i: usize) -> Decision {
        let v = &self.vehicles[i];
        if v.controlled {
            return Decision { action: Action::default(), lane_change: None };
        }
        let desired_speed = self.desired_speed(i);
        let acceleration = self.car_following(i, desired_speed);
        let decides_now = v.target_lane.is_none()
            && !v.wrong_way
            && self.time - v.entered_at >= ENTRY_SETTLE_S
            && (self.steps + v.id as u64).is_multiple_of(DECISION_PERIOD_STEPS);
        let lane_change = if decides_now { self.choose_lane(i, desired_speed, acceleration) } else { None };
        let steer_to = lane_change.map(|(t, _)| t).or(v.target_lane).or(v.lane);
        let curvature = self.section_of(i).curvature;
        let heading_cos = self.terms[i].sin_cos.1;
        let yaw_rate = match steer_to {
            Some(l) => {
                let lane = &self.road.lanes[l];
                steer(v, heading_cos, lane.center, lane.width, curvature)
            }
            None => steer(v, heading_cos, v.motion.d, 3.75, curvature),
        };
        Decision { action: Action { acceleration, yaw_rate }, lane_change }
    }

    fn desired_speed(&self, i: usize) -> f64 {
        let v = &self.vehicles[i];
        let limit = match v.target_lane.or(v.lane) {
            Some(l) => self.section_of(i).lanes[l].speed_limit,
            None => self.road.default_speed_limit,
        };
        if v.wrong_way { WRONG_WAY_SPEED_FACTOR * limit } else { limit * v.params.speed_factor }
    }

    /// IDM behind the leader, a lane end, and a red or yellow signal.
    fn car_following(&self, i: usize, desired_speed: f64) -> f64 {
        let v = &self.vehicles[i];
        let (p, m) = (&v.params, &v.motion);
        let mut a = match self.leaders[i] {
            Some(l) => {
                let direction = if v.wrong_way { -1.0 } else { 1.0 };
                p.idm(
                    m.speed,
                    desired_speed,
                    l.gap,
                    direction * (self.speed_along(i) - self.speed_along(l.index as usize)),
                )
            }
            None => p.idm(m.speed, desired_speed, f64::INFINITY, 0.0),
        };
        if v.wrong_way {
            return a.max(-crate::vehicle::MAX_DECELERATION);
        }
        let front = m.s + 0.5 * v.length;
        let mut stop_at = |line: f64| {
            let gap = line - front;
            if gap > -0.5 {
                a = a.min(p.idm(m.speed, desired_speed, gap.max(0.1), m.speed));
            }
        };
        if let Some(lane) = v.lane.map(|l| &self.road.lanes[l])
            && lane.to < self.road.length()
            && lane.kind != LaneKind::Exit
        {
            // Wait short of the end, so that once a gap opens there is room
            // to creep forward while steering out (a kinematic vehicle cannot
            // move sideways on the spot).
            let changing_out = v.target_lane.is_some_and(|t| self.road.lanes[t].to > lane.to);
            stop_at(if changing_out { lane.to } else { lane.to - LANE_END_CREEP_ROOM_M });
        }
        if !v.rare.has(RareBehaviours::RED_LIGHT)
            && let Some(signal) = self.road.signal_ahead(front, LOOKAHEAD_M)
        {
            let gap = signal.s - front;
            match signal.state_at(self.time) {
                SignalState::Red => stop_at(signal.s),
                SignalState::Yellow if gap > m.speed * m.speed / (2.0 * p.comfort_decel) => stop_at(signal.s),
                _ => {}
            }
        }
        a.max(-crate::vehicle::MAX_DECELERATION)
    }

    /// Nearest vehicles ahead of and behind `s` in `lane`, with bumper gaps
    /// measured from the vehicle at `me`, which is skipped if listed.
    fn around_in_lane(&self, lane: usize, me: usize) -> (Option<Leader>, Option<Leader>) {
        let v = &self.vehicles[me];
        let list = &self.occupancy[lane];
        let split = self.split_point(lane, me);
        let gap = |o: &Occupant| {
            let other = &self.vehicles[o.index as usize];
            Leader { index: o.index, gap: (o.s - v.motion.s).abs() - 0.5 * (other.length + v.length) }
        };
        let ahead = list[split..].iter().find(|o| o.index as usize != me).map(gap);
        let behind = list[..split].iter().rev().find(|o| o.index as usize != me).map(gap);
        (ahead, behind)
    }

    fn idm_behind(&self, follower: usize, leader: Option<Leader>) -> f64 {
        let f = &self.vehicles[follower];
        let desired = self.desired_speed(follower);
        match leader {
            Some(l) => f.params.idm(
                f.motion.speed,
                desired,
                l.gap,
                self.speed_along(follower) - self.speed_along(l.index as usize),
            ),
            None => f.params.idm(f.motion.speed, desired, f64::INFINITY, 0.0),
        }
    }

    /// MOBIL over the lanes to the left and right, with the routing, lane-end
    /// and rare-behaviour terms; returns the best lane and its label.
    fn choose_lane(&self, i: usize, desired_speed: f64, acceleration: f64) -> Option<(usize, Manoeuvre)> {
        let v = &self.vehicles[i];
        let lane_index = v.lane?;
        let lane = &self.road.lanes[lane_index];
        let (s, speed) = (v.motion.s, v.motion.speed);
        let (own_leader, own_follower) = self.around_in_lane(lane_index, i);
        let leader_speed = own_leader.map(|l| self.speed_along(l.index as usize));
        // A kinematic vehicle needs forward room to move sideways.
        if speed < LANE_CHANGE_MIN_SPEED && own_leader.is_some_and(|l| l.gap < LANE_END_CREEP_ROOM_M) {
            return None;
        }
        let blocked_by_slower = matches!((own_leader, leader_speed), (Some(l), Some(u)) if l.gap < 60.0 && u < speed.min(desired_speed) - 1.5);
        let cutting_in = v.rare.has(RareBehaviours::CUTTING_IN);
        let (min_gap, safe_decel) = if cutting_in { (0.5, 6.0) } else { (2.0, v.params.safe_decel) };
        let mut best: Option<(f64, usize, Manoeuvre)> = None;
        for left in [true, false] {
            let Some(c) = self.section_of(i).lanes[lane_index].neighbours[left as usize] else { continue };
            if !self.lane_allowed(v, lane_index, c, left) {
                continue;
            }
            let target = &self.road.lanes[c];
            let claimed = self.claims[c].iter().any(|o| (o.s - s).abs() < CLAIM_CLEARANCE_M + speed);
            if claimed {
                continue;
            }
            let (new_leader, new_follower) = self.around_in_lane(c, i);
            if new_leader.is_some_and(|l| l.gap < min_gap) || new_follower.is_some_and(|f| f.gap < min_gap) {
                continue;
            }
            // The new follower's braking if we pull in front of it: the safety criterion.
            let (new_follower_after, new_follower_before) = match new_follower {
                Some(f) => {
                    let fi = f.index as usize;
                    let me_as_leader = Some(Leader { index: i as u32, gap: f.gap });
                    let after = self.idm_behind(fi, me_as_leader);
                    let before_gap = new_leader.map(|l| Leader { index: l.index, gap: f.gap + v.length + l.gap });
                    (after, self.idm_behind(fi, before_gap))
                }
                None => (0.0, 0.0),
            };
            if new_follower_after < -safe_decel {
                continue;
            }
            let mut own_after = self.idm_behind(i, new_leader);
            if target.to < self.road.length() && target.kind != LaneKind::Exit {
                own_after = own_after.min(v.params.idm(speed, desired_speed, (target.to - s).max(0.1), speed));
            }
            let (old_follower_after, old_follower_before) = match own_follower {
                Some(f) => {
                    let fi = f.index as usize;
                    let after_gap = own_leader.map(|l| Leader { index: l.index, gap: f.gap + v.length + l.gap });
                    (self.idm_behind(fi, after_gap), self.idm_behind(fi, Some(Leader { index: i as u32, gap: f.gap })))
                }
                None => (0.0, 0.0),
            };
            let mut incentive = own_after - acceleration
                + v.params.politeness
                    * ((new_follower_after - new_follower_before) + (old_follower_after - old_follower_before));
            let threshold = v.params.change_threshold + if left { KEEP_RIGHT_BIAS } else { -KEEP_RIGHT_BIAS };
            incentive += self.route_incentive(v, lane_index, c);
            let mut label = if left { Manoeuvre::LaneChangeLeft } else { Manoeuvre::LaneChangeRight };
            if target.kind == LaneKind::Restricted {
                if !blocked_by_slower {
                    continue;
                }
                incentive += 0.5;
                label = Manoeuvre::RestrictedArea;
            } else if lane.kind == LaneKind::Restricted {
                incentive += 0.8;
            } else if v.rare.has(RareBehaviours::OVERTAKING) && (v.overtaking.is_some() || (left && blocked_by_slower))
            {
                incentive += 0.7;
                label = Manoeuvre::Overtaking;
            } else if cutting_in
                && new_follower.is_some_and(|f| f.gap < 1.2 * self.vehicles[f.index as usize].motion.speed)
            {
                label = Manoeuvre::CuttingIn;
            }
            let score = incentive - threshold;
            if score > 0.0 && best.is_none_or(|b| score > b.0) {
                best = Some((score, c, label));
            }
        }
        best.map(|(_, c, label)| (c, label))
    }

    /// May this driver move from lane `from` into the neighbouring lane `to`?
    fn lane_allowed(&self, v: &Vehicle, from: usize, to: usize, left: bool) -> bool {
        let (source, target) = (&self.road.lanes[from], &self.road.lanes[to]);
        let s = v.motion.s;
        let kind_ok = match target.kind {
            LaneKind::Acceleration => false,
            LaneKind::Exit => v.exit_lane == Some(to),
            LaneKind::Restricted => v.rare.has(RareBehaviours::RESTRICTED_AREA),
            LaneKind::Driving => target.to >= self.road.length() || target.to - s > AVOID_ENDING_LANE_M,
        };
        let rule_breaking = v.rare.has(RareBehaviours::RESTRICTED_AREA)
            && (source.kind == LaneKind::Restricted || target.kind == LaneKind::Restricted);
        let markings_ok = source.may_cross(left, s) || rule_breaking;
        let passed_overtaken = left
            || match v.overtaking {
                None => true,
                Some((id, _)) => {
                    self.vehicles.iter().find(|o| o.id == id).is_none_or(|o| o.motion.s < s - v.length - 10.0)
                }
            };
        kind_ok && markings_ok && passed_overtaken
    }

    /// Lane-change incentive (m/s²) from the route: leave a lane that ends,
    /// head for the exit one is routed to, leave an exit one is not.
    fn route_incentive(&self, v: &Vehicle, from: usize, to: usize) -> f64 {
        let (source, target) = (&self.road.lanes[from], &self.road.lanes[to]);
        let s = v.motion.s;
        let mut incentive = 0.0;
        let source_ends = source.to < self.road.length() && source.kind != LaneKind::Exit;
        if source_ends && target.to > source.to {
            let urgency = (1.0 - (source.to - s) / MANDATORY_HORIZON_M).clamp(0.0, 1.0);
            incentive += 1.0 + 6.0 * urgency;
        }
        if source.kind == LaneKind::Exit && v.exit_lane != Some(from) {
            incentive += 2.0;
        }
        if let Some(exit) = v.exit_lane.map(|e| &self.road.lanes[e])
            && exit.from - s < 600.0
            && s < exit.to
        {
            let closer = (target.center - exit.center).abs() < (source.center - exit.center).abs();
            incentive += if std::ptr::eq(target, exit) {
                3.0
            } else if closer {
                1.0
            } else {
                -1.0
            };
        }
        incentive
    }

    fn remove_departed(&mut self) {
        if self.departing.iter().all(Option::is_none) {
            return;
        }
        let mut departing = self.departing.iter();
        self.terms.retain(|_| departing.next().is_some_and(Option::is_none));
        self.spare.clear();
        for (v, reason) in self.vehicles.drain(..).zip(self.departing.drain(..)) {
            match reason {
                Some(reason) => self.departures.push(Departure { vehicle: v, time: self.time, reason }),
                None => self.spare.push(v),
            }
        }
        std::mem::swap(&mut self.vehicles, &mut self.spare);
        self.departing.resize(self.vehicles.len(), None);
    }

    fn rebuild_occupancy(&mut self) {
        for list in self.occupancy.iter_mut().chain(self.claims.iter_mut()) {
            list.clear();
        }
        // Newer vehicles entered behind older ones, so listing from the last
        // vehicle to the first leaves each list nearly sorted by `s` already.
        for (index, v) in self.vehicles.iter().enumerate().rev() {
            let (s, d) = (v.motion.s, v.motion.d);
            let terms = &self.terms[index];
            let (half, section) = (terms.lateral_half_extent, self.sections.section(terms.section));
            let occupant = Occupant { s, index: index as u32 };
            let touches = |l: usize| {
                let lane = &self.road.lanes[l];
                (d - lane.center).abs() < half + 0.5 * lane.width
            };
            for &l in &section.existing_lanes {
                if touches(l) {
                    self.occupancy[l].push(occupant);
                }
            }
            if let Some(target) = v.target_lane
                && !(section.lanes[target].exists && touches(target))
            {
                self.claims[target].push(occupant);
            }
        }
        for list in &mut self.occupancy {
            sort_nearly_sorted(list);
        }
    }

    /// Marks every pair of nearby vehicles whose boxes overlap; true if any.
    fn detect_collisions(&mut self) -> bool {
        let mut any = false;
        for list in &self.occupancy {
            for (j, a) in list.iter().enumerate() {
                let va = &self.vehicles[a.index as usize];
                for b in &list[j + 1..] {
                    let vb = &self.vehicles[b.index as usize];
                    if b.s - a.s > 0.5 * (va.length + vb.length) {
                        break;
                    }
                    if va.oriented_box().overlaps(&vb.oriented_box()) {
                        self.departing[a.index as usize] = Some(DepartureReason::Collision);
                        self.departing[b.index as usize] = Some(DepartureReason::Collision);
                        any = true;
                    }
                }
            }
        }
        any
    }

    /// Each vehicle's leader: the nearest vehicle ahead in the lanes it
    /// touches whose footprint overlaps its own across the road (a car merely
    /// beside the path, e.g. in the lane one is leaving, is not followed).
    /// The same pass over the lists notes each vehicle's own-lane slot.
    fn find_leaders(&mut self) {
        const LOOK_PAST: usize = 4;
        self.leaders.clear();
        self.leaders.resize(self.vehicles.len(), None);
        self.own_lane_slots.clear();
        self.own_lane_slots.resize(self.vehicles.len(), None);
        let closer = |slot: &mut Option<Leader>, candidate: Leader| {
            if slot.is_none_or(|l| candidate.gap < l.gap) {
                *slot = Some(candidate);
            }
        };
        let (vehicles, terms) = (&self.vehicles, &self.terms);
        let in_path = |a: &Occupant, b: &Occupant| {
            let (a, b) = (a.index as usize, b.index as usize);
            let reach = terms[a].lateral_half_extent + terms[b].lateral_half_extent;
            (vehicles[a].motion.d - vehicles[b].motion.d).abs() < reach + PATH_MARGIN_M
        };
        for (lane, list) in self.occupancy.iter().enumerate() {
            for (j, a) in list.iter().enumerate() {
                let va = &vehicles[a.index as usize];
                if va.lane == Some(lane) {
                    self.own_lane_slots[a.index as usize] = Some(j as u32);
                }
                let gap = |b: &Occupant| (b.s - a.s).abs() - 0.5 * (va.length + vehicles[b.index as usize].length);
                let (ahead, behind) = (&list[j + 1..], &list[..j]);
                let leader = if va.wrong_way {
                    behind.iter().rev().take(LOOK_PAST).find(|b| in_path(a, b))
                } else {
                    ahead.iter().take(LOOK_PAST).find(|b| in_path(a, b))
                };
                if let Some(b) = leader {
                    closer(&mut self.leaders[a.index as usize], Leader { index: b.index, gap: gap(b) });
                }
            }
        }
    }

    fn spawn_arrivals(&mut self) {
        for e in 0..self.entries.len() {
            let entry = &mut self.entries[e];
            while entry.next_arrival <= self.time {
                entry.queued += 1;
                entry.next_arrival += entry.rng.exponential(entry.rate);
            }
            if entry.queued == 0 {
                continue;
            }
            let vehicle = match entry.pending.take() {
                Some(v) => v,
                None => {
                    let id = self.next_id;
                    self.next_id += 1;
                    sample_vehicle(&self.demand, entry, id, self.time)
                }
            };
            match self.try_insert(vehicle, e) {
                Ok(()) => self.entries[e].queued -= 1,
                Err(vehicle) => self.entries[e].pending = Some(vehicle),
            }
        }
    }

    /// Places a new vehicle at its entry (or, driving the wrong way, at the
    /// far end of a restricted lane) if there is room; gives it back if not.
    // The vehicle handed back waits for room at its entry; boxing it to make
    // the error small would allocate in the step each time.
    #[allow(clippy::result_large_err)]
    fn try_insert(&mut self, mut v: Vehicle, entry: usize) -> Result<(), Vehicle> {
        let lane_index = if v.wrong_way {
            let lanes = &self.demand.wrong_way_lanes;
            lanes[v.id as usize % lanes.len()]
        } else {
            self.entries[entry].lane
        };
        let lane = &self.road.lanes[lane_index];
        let limit = self.road.speed_limit(lane_index, if v.wrong_way { lane.to } else { lane.from });
        let list = &self.occupancy[lane_index];
        let (s, heading, speed) = if v.wrong_way {
            let s = lane.to - 0.5 * v.length - 1.0;
            if list.last().is_some_and(|o| o.s > s - WRONG_WAY_CLEARANCE_M) {
                return Err(v);
            }
            (s, PI, WRONG_WAY_SPEED_FACTOR * limit)
        } else {
            let s = lane.from + 0.5 * v.length;
            let desired = limit * v.params.speed_factor;
            let split = list.partition_point(|o| o.s < s);
            if list[..split]
                .last()
                .is_some_and(|o| s - o.s - 0.5 * (v.length + self.vehicles[o.index as usize].length) < 1.0)
            {
                return Err(v);
            }
            // Enter at the speed the gap allows (IDM equilibrium at a shortened
            // time gap), and never slower than the vehicle ahead: a slow insertion
            // would start a platoon of ever slower entries at a busy entry.
            let speed = match list.get(split) {
                None => desired,
                Some(o) => {
                    let ahead = &self.vehicles[o.index as usize];
                    let gap = o.s - s - 0.5 * (v.length + ahead.length);
                    let allowed = (gap - v.params.min_gap) / (INSERTION_TIME_GAP_SHARE * v.params.time_gap);
                    let speed = desired.min(allowed);
                    if gap < v.params.min_gap || speed < desired.min(self.speed_along(o.index as usize)) - 1.0 {
                        return Err(v);
                    }
                    speed
                }
            };
            (s, 0.0, speed)
        };
        v.motion = Motion { s, d: lane.center, heading, speed, acceleration: 0.0, yaw_rate: 0.0 };
        v.lane = Some(lane_index);
        v.entered_at = self.time;
        v.manoeuvre = if v.wrong_way { Manoeuvre::WrongWay } else { Manoeuvre::LaneKeeping };
        let index = self.vehicles.len() as u32;
        let list = &mut self.occupancy[lane_index];
        let at = list.partition_point(|o| o.s < s);
        list.insert(at, Occupant { s, index });
        self.terms.push(MotionTerms::of(&v, self.sections.locate(s)));
        self.vehicles.push(v);
        Ok(())
    }
}

/// `list.partition_point(|o| o.s < s)` for a list sorted by `s`, searching
/// only down to a short stretch that is then counted without branches: the
/// chain of dependent loads of a full binary search, not its instructions,
/// made it a large share of an observation.
fn split_at_s(list: &[Occupant], s: f64) -> usize {
    const COUNTED: usize = 16;
    let (mut base, mut size) = (0, list.len());
    while size > COUNTED {
        let half = size / 2;
        if list[base + half].s < s {
            base += half;
        }
        size -= half;
    }
    base + list[base..base + size].iter().filter(|o| o.s < s).count()
}

/// Sorts an occupancy list by `s`, ties by index (the order a stable sort of
/// the list in vehicle order gives). Insertion sort: the lists come nearly
/// sorted, where it does about one comparison per element.
fn sort_nearly_sorted(list: &mut [Occupant]) {
    let before = |a: &Occupant, b: &Occupant| a.s.total_cmp(&b.s).then(a.index.cmp(&b.index)).is_lt();
    for i in 1..list.len() {
        let item = list[i];
        let mut j = i;
        while j > 0 && before(&item, &list[j - 1]) {
            list[j] = list[j - 1];
            j -= 1;
        }
        list[j] = item;
    }
}

/// Wrong-way drivers crawl at this share of the limit.
const WRONG_WAY_SPEED_FACTOR: f64 = 0.4;
/// A wrong-way vehicle enters only if its lane's far end is clear this far, m.
const WRONG_WAY_CLEARANCE_M: f64 = 80.0;
/// New vehicles enter with this share of their desired time gap (1: the IDM
/// equilibrium, so they do not brake on entry).
const INSERTION_TIME_GAP_SHARE: f64 = 1.0;
/// Time constant of the heading controller, s.
const HEADING_TIME_CONSTANT: f64 = 0.4;
/// Largest heading a driver takes relative to the lane, as its sine.
const MAX_LANE_CHANGE_HEADING_SIN: f64 = 0.35;
/// A lane change is not begun toward a gap that another vehicle is already
/// changing into within this distance plus one second of travel, m.
const CLAIM_CLEARANCE_M: f64 = 15.0;
/// Drivers wait this far before the end of a lane they must leave, m: the
/// forward distance a lane change needs at the largest lane-change heading.
const LANE_END_CREEP_ROOM_M: f64 = 12.0;
/// Lateral clearance below which a vehicle ahead counts as in one's path, m.
const PATH_MARGIN_M: f64 = 0.3;
/// Below this speed (m/s) a lane change is neither begun without forward
/// room nor continued while the vehicle is still in its old lane.
const LANE_CHANGE_MIN_SPEED: f64 = 1.0;
/// New vehicles drive this long before they consider changing lanes, s: the
/// entry is a boundary of the modelled road, where traffic arrives sorted.
const ENTRY_SETTLE_S: f64 = 4.0;
/// An overtaking driver who has not passed and returned by then gives up, s.
const OVERTAKE_GIVE_UP_S: f64 = 30.0;
/// A lane change is complete this close to the target lane's centre, m.
const LANE_CHANGE_DONE_M: f64 = 0.15;

fn begin_lane_change(v: &mut Vehicle, target: usize, label: Manoeuvre, leader: Option<VehicleId>, time: f64) {
    v.target_lane = Some(target);
    v.change_label = label;
    // Lanes are sorted right to left, so a lower index lies to the right.
    v.changing_right = v.lane.is_some_and(|from| target < from);
    v.events.lane_changes += 1;
    match label {
        Manoeuvre::CuttingIn => v.events.cut_ins += 1,
        Manoeuvre::RestrictedArea => v.events.restricted_entries += 1,
        Manoeuvre::Overtaking if v.overtaking.is_none() => v.overtaking = leader.map(|id| (id, time)),
        _ => {}
    }
}

/// Yaw rate that steers toward lateral position `target_d`: a lateral speed
/// proportional to the error, bounded by the driver's lane-change time, turned
/// into a heading and tracked with a first-order heading controller.
fn steer(v: &Vehicle, heading_cos: f64, target_d: f64, lane_width: f64, curvature: f64) -> f64 {
    let m = &v.motion;
    let change_time = v.params.lane_change_time;
    let max_lateral_speed = 1.6 * lane_width / change_time;
    let lateral_speed = ((target_d - m.d) / (0.25 * change_time)).clamp(-max_lateral_speed, max_lateral_speed);
    let sine = if m.speed > 0.5 {
        (lateral_speed / m.speed).clamp(-MAX_LANE_CHANGE_HEADING_SIN, MAX_LANE_CHANGE_HEADING_SIN)
    } else {
        0.0
    };
    let target_heading = if v.wrong_way { PI - sine.asin() } else { sine.asin() };
    let error = wrap_to_turn(target_heading - m.heading + PI) - PI;
    let s_dot = m.speed * heading_cos / (1.0 - curvature * m.d);
    curvature * s_dot + error / HEADING_TIME_CONSTANT
}

/// `angle.rem_euclid(2π)`, without its division (a library call) in the
/// usual case of an angle already in [0, 2π), which it returns unchanged.
fn wrap_to_turn(angle: f64) -> f64 {
    const TURN: f64 = 2.0 * PI;
    if (0.0..TURN).contains(&angle) { angle } else { angle.rem_euclid(TURN) }
}

/// After a vehicle moved into `section`: lane bookkeeping, labels, and whether it departs.
fn settle(
    v: &mut Vehicle,
    road: &Road,
    section: &Section,
    s_before: f64,
    time: f64,
    lateral_half_extent: f64,
) -> Option<DepartureReason> {
    let (s, d) = (v.motion.s, v.motion.d);
    let half_length = 0.5 * v.length;
    let mut ran_red = false;
    if !v.wrong_way {
        let crossed = road.signals.iter().find(|g| s_before + half_length < g.s && s + half_length >= g.s);
        if crossed.is_some_and(|g| g.state_at(time) == SignalState::Red) {
            v.events.red_light_runs += 1;
            ran_red = true;
        }
    }
    let previous_lane = v.lane.map(|l| &road.lanes[l]);
    let reason = if !v.wrong_way && s > road.length() {
        Some(DepartureReason::ReachedEnd)
    } else if previous_lane.is_some_and(|l| l.kind == LaneKind::Exit && s >= l.to) {
        Some(DepartureReason::TookExit)
    } else if v.wrong_way && previous_lane.is_some_and(|l| s < l.from) {
        Some(DepartureReason::ReachedEnd)
    } else if is_off_road(road, section, v, lateral_half_extent) {
        Some(DepartureReason::OffRoad)
    } else {
        None
    };
    if reason.is_some() {
        return reason;
    }
    v.lane = section.lane_at(road, d).or(v.lane);
    // Give up a lane change that stalled before reaching the new lane, so a
    // stopped vehicle never blocks two lanes.
    if v.target_lane.is_some_and(|t| v.lane != Some(t)) && v.motion.speed < LANE_CHANGE_MIN_SPEED {
        v.target_lane = None;
    }
    if let Some(t) = v.target_lane
        && (d - road.lanes[t].center).abs() < LANE_CHANGE_DONE_M
    {
        v.lane = Some(t);
        v.target_lane = None;
        if v.change_label == Manoeuvre::Overtaking && v.changing_right && v.overtaking.is_some() {
            v.overtaking = None;
            v.events.overtakes += 1;
        }
    }
    // An overtaking that has not come back within its time is abandoned
    // (the other lane was no faster): the label says what happened.
    if v.target_lane.is_none() && v.overtaking.is_some_and(|(_, since)| time - since > OVERTAKE_GIVE_UP_S) {
        v.overtaking = None;
    }
    let in_restricted = v.lane.is_some_and(|l| road.lanes[l].kind == LaneKind::Restricted);
    v.manoeuvre = if v.wrong_way {
        Manoeuvre::WrongWay
    } else if ran_red {
        Manoeuvre::RunningRedLight
    } else if in_restricted {
        Manoeuvre::RestrictedArea
    } else if v.target_lane.is_some() {
        v.change_label
    } else if v.overtaking.is_some() {
        Manoeuvre::Overtaking
    } else {
        Manoeuvre::LaneKeeping
    };
    None
}

/// Has the vehicle's footprint, reaching `half` across the road, left the
/// drivable area (beyond a tolerance of wheels over the edge line)? It lies
/// in `section`.
fn is_off_road(road: &Road, section: &Section, v: &Vehicle, half: f64) -> bool {
    const TOLERANCE_M: f64 = 0.5;
    let d = v.motion.d;
    if let Some(l) = v.lane
        && section.lanes[l].exists
        && (d - road.lanes[l].center).abs() + half <= 0.5 * road.lanes[l].width
    {
        return false;
    }
    match section.drivable_interval(d) {
        None => true,
        Some((lo, hi)) => d - half < lo - TOLERANCE_M || d + half > hi + TOLERANCE_M,
    }
}

fn sample_vehicle(demand: &Demand, entry: &mut EntryState, id: VehicleId, time: f64) -> Vehicle {
    let rng = &mut entry.rng;
    let mix = &demand.styles;
    let u = rng.uniform();
    let style = if u < mix.conservative {
        Style::Conservative
    } else if u < mix.conservative + mix.normal {
        Style::Normal
    } else {
        Style::Aggressive
    };
    let params = DriverParams::sample(style, mix.variation, rng);
    let size = &demand.vehicles;
    let length = size.length[0] + (size.length[1] - size.length[0]) * rng.uniform();
    let width = size.width[0] + (size.width[1] - size.width[0]) * rng.uniform();
    // Rare behaviours keep their configured overall rate while leaning toward aggressive styles.
    let mean_weight = Style::ALL
        .iter()
        .zip([mix.conservative, mix.normal, mix.aggressive])
        .map(|(s, share)| s.rare_behaviour_weight() * share)
        .sum::<f64>();
    let lean = style.rare_behaviour_weight() / mean_weight;
    let b = &demand.behaviours;
    let mut rare = 0u8;
    for (bit, rate) in [
        (RareBehaviours::OVERTAKING, b.overtaking),
        (RareBehaviours::CUTTING_IN, b.cutting_in),
        (RareBehaviours::RESTRICTED_AREA, b.restricted_area),
        (RareBehaviours::RED_LIGHT, b.red_light),
        (RareBehaviours::WRONG_WAY, b.wrong_way),
    ] {
        if rng.chance((rate * lean).min(1.0)) {
            rare |= bit;
        }
    }
    let rare = RareBehaviours(rare);
    let exit_lane = entry.exit_lane.filter(|_| rng.chance(entry.exit_share));
    Vehicle {
        id,
        style,
        params,
        rare,
        length,
        width,
        motion: Motion::default(),
        lane: None,
        target_lane: None,
        manoeuvre: Manoeuvre::LaneKeeping,
        exit_lane,
        wrong_way: rare.has(RareBehaviours::WRONG_WAY),
        controlled: false,
        entered_at: time,
        events: BehaviourEvents::default(),
        overtaking: None,
        change_label: Manoeuvre::LaneKeeping,
        changing_right: false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::observation::{OBSERVATION_LEN, Terminal, observe};

    fn run(name: &str, seed: u64, steps: usize) -> (Simulation, Vec<Departure>) {
        let scenario = Scenario::load(name).unwrap();
        let mut sim = Simulation::new(&scenario, seed);
        let mut departures = Vec::new();
        for _ in 0..steps {
            sim.step();
            departures.extend(sim.drain_departures());
        }
        (sim, departures)
    }

    #[test]
    fn same_seed_same_traffic_and_another_seed_differs() {
        let state =
            |sim: &Simulation| format!("{:?}", sim.vehicles().iter().map(|v| (v.id, v.motion)).collect::<Vec<_>>());
        let (a, _) = run("merge", 3, 900);
        let (b, _) = run("merge", 3, 900);
        let (c, _) = run("merge", 4, 900);
        assert_eq!(state(&a), state(&b));
        assert_ne!(state(&a), state(&c));
    }

    #[test]
    fn expert_traffic_flows_with_rare_collisions() {
        let (_, merge) = run("merge", 1, 3000);
        let count = |d: &[Departure], r: DepartureReason| d.iter().filter(|x| x.reason == r).count();
        assert!(
            count(&merge, DepartureReason::ReachedEnd) > 150,
            "{} reached the end",
            count(&merge, DepartureReason::ReachedEnd)
        );
        assert!(
            count(&merge, DepartureReason::Collision) * 100 <= merge.len(),
            "collisions in expert traffic stay rare"
        );
        assert!(merge.iter().map(|d| d.vehicle.events.lane_changes as usize).sum::<usize>() > 50);
        let (_, offramp) = run("offramp", 1, 3000);
        assert!(count(&offramp, DepartureReason::TookExit) > 10, "the off-ramp is used");
    }

    /// A normal-style car of `id` at (s, d) in `lane` of the merge segment at `speed`.
    fn car(id: VehicleId, s: f64, d: f64, lane: usize, speed: f64) -> RecordedVehicle {
        RecordedVehicle {
            id,
            style: Style::Normal,
            length: 4.5,
            width: 1.8,
            wrong_way: false,
            lane: Some(lane),
            exit_lane: None,
            motion: Motion { s, d, speed, ..Motion::default() },
        }
    }

    /// The merge segment holding only `cars` at time 0 (arrivals enter far behind them).
    fn scene(cars: Vec<RecordedVehicle>) -> Simulation {
        let mut sim = Simulation::new(&Scenario::load("merge").unwrap(), 1);
        sim.replace_vehicles(0.0, cars);
        sim
    }

    /// Steps with `action` for the controlled vehicle `id` while it is on the
    /// road, up to `steps` times; returns the departures.
    fn drive(sim: &mut Simulation, id: VehicleId, action: Action, steps: usize) -> Vec<Departure> {
        let mut departures = Vec::new();
        for _ in 0..steps {
            let Some(index) = sim.vehicles().iter().position(|v| v.id == id) else { break };
            sim.step_with(&[(index, action)]);
            departures.extend(sim.drain_departures());
        }
        departures
    }

    // Lanes of the merge segment (right to left): shoulder, ramp, main_0, main_1, main_2.
    const MAIN_1: usize = 3;
    const MAIN_2: usize = 4;

    #[test]
    fn a_controlled_vehicle_moves_as_the_kinematics_say_and_its_lane_follows_it() {
        let mut sim = scene(vec![car(1, 200.0, 5.625, MAIN_1, 20.0)]);
        sim.set_controlled(0, true);
        let mut expected = sim.vehicles()[0].motion;
        let accelerate = Action { acceleration: 1.5, yaw_rate: 0.0 };
        let left = Action { acceleration: 0.0, yaw_rate: 0.15 };
        let straighten = Action { acceleration: 0.0, yaw_rate: -0.15 };
        let plan = [(accelerate, 10), (left, 10), (straighten, 10)];
        for action in plan.iter().flat_map(|&(a, n)| std::iter::repeat_n(a, n)) {
            let curvature = sim.road().reference.curvature_at(expected.s);
            expected.advance(action, curvature, DT);
            sim.step_with(&[(0, action)]);
            let v = &sim.vehicles()[0];
            assert_eq!((v.id, v.motion), (1, expected), "arrivals are appended, so it stays at index 0");
            assert_eq!(v.target_lane, None, "a controlled vehicle makes no lane change of its own");
        }
        assert!((expected.speed - 21.5).abs() < 1e-12 && expected.heading.abs() < 1e-12);
        let v = &sim.vehicles()[0];
        assert!(v.motion.d > 7.5, "two seconds of steering moved it into main_2: d = {}", v.motion.d);
        assert_eq!(v.lane, Some(MAIN_2));
        assert!(sim.occupants(MAIN_2).iter().any(|o| o.index == 0));
        assert!(!sim.occupants(MAIN_1).iter().any(|o| o.index == 0), "its footprint has left main_1");
        assert!(sim.drain_departures().next().is_none());
    }

    #[test]
    fn a_controlled_vehicle_steered_off_the_road_departs_off_road() {
        let mut sim = scene(vec![car(1, 200.0, 9.375, MAIN_2, 20.0)]);
        sim.set_controlled(0, true);
        let departures = drive(&mut sim, 1, Action { acceleration: 0.0, yaw_rate: 0.3 }, 50);
        let off = departures.iter().find(|d| d.vehicle.id == 1).expect("it left the road within 5 s");
        assert_eq!(off.reason, DepartureReason::OffRoad);
        assert!(off.vehicle.controlled);
        assert!(off.vehicle.motion.d > 10.0, "it left over the left edge: d = {}", off.vehicle.motion.d);
    }

    #[test]
    fn a_controlled_vehicle_driven_into_its_leader_departs_in_a_collision() {
        let mut sim = scene(vec![car(1, 200.0, 5.625, MAIN_1, 25.0), car(2, 230.0, 5.625, MAIN_1, 5.0)]);
        sim.set_controlled(0, true);
        assert_eq!(sim.leader(0).map(|l| l.index), Some(1));
        let departures = drive(&mut sim, 1, Action { acceleration: 4.0, yaw_rate: 0.0 }, 30);
        let reason = |id| departures.iter().find(|d| d.vehicle.id == id).map(|d| (d.reason, d.vehicle.controlled));
        assert_eq!(reason(1), Some((DepartureReason::Collision, true)));
        assert_eq!(reason(2), Some((DepartureReason::Collision, false)), "the driver ahead was hit");
    }

    #[test]
    fn drivers_follow_a_controlled_vehicle() {
        let mut sim = scene(vec![car(1, 240.0, 5.625, MAIN_1, 20.0), car(2, 200.0, 5.625, MAIN_1, 20.0)]);
        sim.set_controlled(0, true);
        let mut hardest = 0.0f64;
        for _ in 0..20 {
            assert_eq!(sim.leader(1).map(|l| l.index), Some(0), "the driver follows the controlled car");
            sim.step_with(&[(0, Action { acceleration: -6.0, yaw_rate: 0.0 })]);
            hardest = hardest.min(sim.vehicles()[1].motion.acceleration);
        }
        assert!(hardest < -3.0, "the driver brakes for it: {hardest} m/s²");
    }

    #[test]
    #[should_panic(expected = "not policy-controlled")]
    fn actions_for_a_driven_vehicle_are_refused() {
        let mut sim = scene(vec![car(1, 200.0, 5.625, MAIN_1, 20.0)]);
        sim.step_with(&[(0, Action::default())]);
    }

    #[test]
    fn a_replaced_scene_restarts_arrivals_with_new_ids() {
        let mut sim = scene(vec![car(1, 200.0, 5.625, MAIN_1, 20.0)]);
        sim.replace_vehicles(600.0, vec![car(40, 200.0, 5.625, MAIN_1, 20.0)]);
        sim.step();
        assert!(sim.queued().iter().all(|&q| q <= 1), "no backlog of ten minutes of arrivals: {:?}", sim.queued());
        for _ in 0..100 {
            sim.step();
        }
        assert!(sim.vehicles().len() > 1, "traffic keeps arriving");
        assert!(sim.vehicles().iter().filter(|v| v.id != 40).all(|v| v.id > 40));
    }

    #[test]
    fn a_recorded_scene_observes_like_the_simulated_one() {
        let (sim, _) = run("merge", 2, 1200);
        let recorded: Vec<RecordedVehicle> = sim
            .vehicles()
            .iter()
            .map(|v| RecordedVehicle {
                id: v.id,
                style: v.style,
                length: v.length,
                width: v.width,
                wrong_way: v.wrong_way,
                lane: v.lane,
                exit_lane: v.exit_lane,
                motion: v.motion,
            })
            .collect();
        let mut replayed = Simulation::new(&Scenario::load("merge").unwrap(), 0);
        replayed.replace_vehicles(sim.time(), recorded);
        let (mut a, mut b) = (vec![0.0; OBSERVATION_LEN], vec![0.0; OBSERVATION_LEN]);
        for i in 0..sim.vehicles().len() {
            observe(&sim, i, Terminal::default(), &mut a);
            observe(&replayed, i, Terminal::default(), &mut b);
            assert_eq!(a, b, "vehicle {i}");
        }
    }
}
