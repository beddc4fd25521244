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
//! lists. Nothing allocates in the step once the buffers have grown.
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
//!
//! This file holds the public types and [`Simulation`]'s API; the step's
//! parts are in `occupancy.rs`, `motion.rs`, `departures.rs` and
//! `entries.rs` beside it, and the drivers' decisions in
//! `driver/decisions.rs`.

mod departures;
mod entries;
mod motion;
mod occupancy;

pub use occupancy::{Leader, Occupant};

use crate::driver::decisions::Decision;
use crate::driver::{DriverParams, Manoeuvre, RareBehaviours, Style};
use crate::rng::Rng;
use crate::road::{Road, RoadSections, Section};
use crate::scenario::{Demand, Scenario};
use crate::vehicle::{Action, Motion, OrientedBox, VehicleId};
use entries::EntryState;
use motion::MotionTerms;
use occupancy::split_at_s;

/// Simulation step, s (design §3: 10 Hz).
pub const DT: f64 = 0.1;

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
    pub(crate) overtaking: Option<(VehicleId, f64)>,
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

// The fields that are `pub(crate)` are read by the drivers' decisions
// (`crate::driver::decisions`).
#[derive(Clone)]
pub struct Simulation {
    pub(crate) road: Road,
    sections: RoadSections,
    demand: Demand,
    pub(crate) time: f64,
    pub(crate) steps: u64,
    pub(crate) vehicles: Vec<Vehicle>,
    /// Per vehicle (index-aligned with `vehicles`), terms of its current motion.
    pub(crate) terms: Vec<MotionTerms>,
    occupancy: Vec<Vec<Occupant>>,
    /// Per lane, vehicles changing into it whose footprint has not reached it
    /// yet: a gap others may not take at the same time.
    pub(crate) claims: Vec<Vec<Occupant>>,
    pub(crate) leaders: Vec<Option<Leader>>,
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
    /// Controlled vehicles are driven by their own drivers, not by actions.
    pub(crate) drivers_drive_controlled: bool,
}

impl Simulation {
    /// An empty road at time 0; traffic enters as the simulation steps.
    pub fn new(scenario: &Scenario, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let entries =
            scenario.demand.entries.iter().enumerate().map(|(i, e)| EntryState::new(e, rng.fork(i as u64))).collect();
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
            drivers_drive_controlled: false,
        }
    }

    /// Lets every controlled vehicle's own driver (IDM and MOBIL with its
    /// style's parameters) drive it, in place of the actions the steps are
    /// given, which must then be none: the classic microsimulator as a
    /// baseline in a policy's place. Controlled vehicles stay controlled in
    /// all else (kept out of a replayed recording, colliding, departures
    /// reported).
    pub fn let_drivers_drive_controlled(&mut self) {
        self.drivers_drive_controlled = true;
    }

    /// Whether [`Self::let_drivers_drive_controlled`] was called.
    pub fn drivers_drive_controlled(&self) -> bool {
        self.drivers_drive_controlled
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
        self.add_recorded(recorded);
        self.departing.clear();
        self.departing.resize(self.vehicles.len(), None);
        for entry in &mut self.entries {
            entry.restart(time);
        }
        self.rebuild_occupancy();
        self.find_leaders();
    }

    /// Appends `recorded` as the recording has them now, each driven (if
    /// its driver ever drives it) by its style's central parameters.
    fn add_recorded(&mut self, recorded: impl IntoIterator<Item = RecordedVehicle>) {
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
                entered_at: self.time,
                events: BehaviourEvents::default(),
                overtaking: None,
                change_label: Manoeuvre::LaneKeeping,
                changing_right: false,
            };
            self.terms.push(MotionTerms::of(&v, self.sections.locate(v.motion.s)));
            self.vehicles.push(v);
        }
        // Vehicles the simulation adds get ids above the recorded ones.
        let above_recorded = self.vehicles.iter().map(|v| v.id + 1).max().unwrap_or(1);
        self.next_id = self.next_id.max(above_recorded);
    }

    /// Advances the simulation by [`DT`] in log replay: the controlled
    /// vehicles take `actions` as in [`Self::step_with`], and every other
    /// vehicle is where `recorded` (the recording's frame at the new time,
    /// the controlled vehicles' own records left out by the caller) has it.
    /// Vehicles the recording no longer holds leave without a departure,
    /// those it newly holds enter, the demand adds none. Only controlled
    /// vehicles collide: a recorded vehicle goes on as recorded (a
    /// recording's own overlaps, from measurement noise, end nothing).
    ///
    /// # Panics
    /// If an index is out of range or its vehicle is not controlled.
    pub fn step_replayed(&mut self, actions: &[(usize, Action)], recorded: impl IntoIterator<Item = RecordedVehicle>) {
        self.decisions.clear();
        // The recording moves the others: only controlled vehicles decide.
        for i in 0..self.vehicles.len() {
            let decision = if self.vehicles[i].controlled {
                self.decide(i)
            } else {
                Decision { action: Action::default(), lane_change: None }
            };
            self.decisions.push(decision);
        }
        self.move_with(actions);
        // The controlled vehicles stay in their order; the recording replaces the rest.
        let mut kept = 0;
        for i in 0..self.vehicles.len() {
            if self.vehicles[i].controlled {
                self.vehicles.swap(kept, i);
                self.terms.swap(kept, i);
                self.departing.swap(kept, i);
                kept += 1;
            }
        }
        self.vehicles.truncate(kept);
        self.terms.truncate(kept);
        self.departing.truncate(kept);
        self.remove_departed();
        self.add_recorded(recorded);
        self.departing.resize(self.vehicles.len(), None);
        self.rebuild_occupancy();
        if self.detect_collisions() {
            for (departing, v) in self.departing.iter_mut().zip(&self.vehicles) {
                if !v.controlled {
                    *departing = None;
                }
            }
            self.remove_departed();
            self.rebuild_occupancy();
        }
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

    /// Moves every vehicle by this step's decisions, the controlled ones at
    /// `actions`' indices by those actions, and advances the clock.
    fn move_with(&mut self, actions: &[(usize, Action)]) {
        assert!(actions.is_empty() || !self.drivers_drive_controlled, "actions for vehicles their drivers drive");
        for &(i, action) in actions {
            assert!(self.vehicles[i].controlled, "an action for vehicle {i}, which is not policy-controlled");
            self.decisions[i].action = action;
        }
        self.move_vehicles();
        self.time += DT;
        self.steps += 1;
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
        self.move_with(actions);
        self.remove_departed();
        self.rebuild_occupancy();
        if self.detect_collisions() {
            self.remove_departed();
            self.rebuild_occupancy();
        }
        self.spawn_arrivals();
        self.find_leaders();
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
    fn a_controlled_vehicle_its_driver_drives_moves_as_if_it_were_not_controlled() {
        let (free, _) = run("merge", 2, 600);
        let mut driven = free.clone();
        // The hindmost vehicle keeping its lane at speed: it stays on the road.
        let lane_keeping = |v: &Vehicle| v.target_lane.is_none() && v.lane.is_some() && v.motion.speed > 5.0;
        let (index, id) = (free.vehicles().iter().enumerate())
            .filter(|(_, v)| lane_keeping(v) && v.motion.s > 20.0)
            .min_by(|(_, a), (_, b)| a.motion.s.total_cmp(&b.motion.s))
            .map(|(i, v)| (i, v.id))
            .unwrap();
        driven.set_controlled(index, true);
        driven.let_drivers_drive_controlled();
        let (mut free, mut driven_departures) = (free, Vec::new());
        for _ in 0..100 {
            free.step();
            driven.step_with(&[]);
            driven_departures.extend(driven.drain_departures());
        }
        let motion = |sim: &Simulation| sim.vehicles().iter().find(|v| v.id == id).map(|v| v.motion);
        assert!(motion(&free).is_some(), "the vehicle is still on the road after 10 s");
        assert_eq!(motion(&driven), motion(&free), "its driver drove it as before");
        assert!(driven.vehicles().iter().find(|v| v.id == id).unwrap().controlled, "and it stays controlled");
        assert!(driven_departures.iter().all(|d| d.vehicle.id != id));
    }

    #[test]
    #[should_panic(expected = "actions for vehicles their drivers drive")]
    fn actions_are_refused_once_drivers_drive_the_controlled_vehicles() {
        let (mut sim, _) = run("merge", 2, 300);
        sim.set_controlled(0, true);
        sim.let_drivers_drive_controlled();
        sim.step_with(&[(0, Action::default())]);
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
        let mut replayed = Simulation::new(&Scenario::load("merge").unwrap(), 0);
        replayed.replace_vehicles(sim.time(), recorded(&sim));
        let (mut a, mut b) = (vec![0.0; OBSERVATION_LEN], vec![0.0; OBSERVATION_LEN]);
        for i in 0..sim.vehicles().len() {
            observe(&sim, i, Terminal::default(), &mut a);
            observe(&replayed, i, Terminal::default(), &mut b);
            assert_eq!(a, b, "vehicle {i}");
        }
    }

    /// The simulation's vehicles as a recording of it has them.
    fn recorded(sim: &Simulation) -> Vec<RecordedVehicle> {
        sim.vehicles()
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
            .collect()
    }

    #[test]
    fn log_replay_puts_every_uncontrolled_vehicle_where_the_recording_has_it() {
        // A recording of 30 s of merge traffic, frame by frame.
        let (mut source, _) = run("merge", 5, 1200);
        let mut frames = vec![recorded(&source)];
        for _ in 0..300 {
            source.step();
            frames.push(recorded(&source));
        }
        // The car on main_1 with the longest way ahead.
        let on_main = frames[0].iter().filter(|v| v.lane == Some(MAIN_1));
        let agent = on_main.min_by(|a, b| a.motion.s.total_cmp(&b.motion.s)).expect("a car on main_1").id;
        let without_agent = |f: &[RecordedVehicle]| f.iter().filter(|v| v.id != agent).cloned().collect::<Vec<_>>();
        let mut sim = Simulation::new(&Scenario::load("merge").unwrap(), 9);
        sim.replace_vehicles(source.time() - 30.0, frames[0].clone());
        let index = sim.vehicles().iter().position(|v| v.id == agent).unwrap();
        sim.set_controlled(index, true);
        let (mut arrived, mut left, mut driven) = (0, 0, 0);
        for (step, frame) in frames.iter().enumerate().skip(1).take(300) {
            let before: Vec<u32> = sim.vehicles().iter().map(|v| v.id).collect();
            // The agent drives its recorded actions, so that nobody runs into it.
            let Some(own) = frame.iter().find(|v| v.id == agent) else { break };
            let action = Action { acceleration: own.motion.acceleration, yaw_rate: own.motion.yaw_rate };
            let index = sim.vehicles().iter().position(|v| v.id == agent).expect("the agent drives on");
            sim.step_replayed(&[(index, action)], without_agent(frame));
            assert!(sim.drain_departures().all(|d| d.vehicle.controlled), "recorded vehicles only come and go");
            let others: Vec<(u32, Motion)> =
                sim.vehicles().iter().filter(|v| !v.controlled).map(|v| (v.id, v.motion)).collect();
            let want: Vec<(u32, Motion)> = without_agent(frame).iter().map(|v| (v.id, v.motion)).collect();
            assert_eq!(others, want, "step {step}: every other vehicle as recorded, no arrival of its own");
            let controlled: Vec<u32> = sim.vehicles().iter().filter(|v| v.controlled).map(|v| v.id).collect();
            assert_eq!(controlled, [agent]);
            arrived += want.iter().filter(|(id, _)| !before.contains(id)).count();
            left += before.iter().filter(|id| !sim.vehicles().iter().any(|v| v.id == **id)).count();
            driven += 1;
        }
        assert!(driven >= 100, "the agent drove {driven} steps");
        assert!(arrived > 0 && left > 0, "the recording's vehicles came ({arrived}) and went ({left})");
    }

    #[test]
    fn in_log_replay_an_agent_that_stops_is_hit_by_its_recorded_follower_which_drives_on() {
        let follower = car(2, 150.0, 5.625, MAIN_1, 25.0);
        let mut sim = scene(vec![car(1, 200.0, 5.625, MAIN_1, 25.0), follower.clone()]);
        sim.set_controlled(0, true);
        let mut recorded_follower = follower;
        let brake = Action { acceleration: -6.0, yaw_rate: 0.0 };
        let mut departures = Vec::new();
        for _ in 0..60 {
            let Some(index) = sim.vehicles().iter().position(|v| v.id == 1) else { break };
            // The recording's follower keeps its speed: it never saw this agent brake.
            let curvature = sim.road().reference.curvature_at(recorded_follower.motion.s);
            recorded_follower.motion.advance(Action::default(), curvature, DT);
            sim.step_replayed(&[(index, brake)], [recorded_follower.clone()]);
            departures.extend(sim.drain_departures());
        }
        let hit = departures.iter().find(|d| d.vehicle.id == 1).expect("the agent was hit");
        assert_eq!((hit.reason, departures.len()), (DepartureReason::Collision, 1), "the agent alone departs");
        assert_eq!(sim.vehicles().iter().map(|v| v.id).collect::<Vec<_>>(), [2], "the follower drives on");
    }
}
