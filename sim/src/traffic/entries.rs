//! Entries: Poisson arrivals per entry, the sampling of each new vehicle,
//! and its insertion where there is room.

use super::{BehaviourEvents, MotionTerms, Occupant, Simulation, Vehicle};
use crate::driver::decisions::WRONG_WAY_SPEED_FACTOR;
use crate::driver::{DriverParams, Manoeuvre, RareBehaviours, Style};
use crate::rng::Rng;
use crate::scenario::{Demand, Entry};
use crate::vehicle::{Motion, VehicleId};
use std::f64::consts::PI;

/// A wrong-way vehicle enters only if its lane's far end is clear this far, m.
const WRONG_WAY_CLEARANCE_M: f64 = 80.0;
/// New vehicles enter with this share of their desired time gap (1: the IDM
/// equilibrium, so they do not brake on entry).
const INSERTION_TIME_GAP_SHARE: f64 = 1.0;

/// One entry's arrivals and the vehicles waiting at it.
#[derive(Clone, Debug)]
pub(super) struct EntryState {
    lane: usize,
    rate: f64,
    exit_lane: Option<usize>,
    exit_share: f64,
    next_arrival: f64,
    pub(super) queued: u32,
    /// The next vehicle to enter, drawn once so that waiting for space does
    /// not re-roll it (which would bias the sizes that get in).
    pending: Option<Vehicle>,
    rng: Rng,
}

impl EntryState {
    /// The arrivals of entry `e`, drawn from `rng` from time 0.
    pub(super) fn new(e: &Entry, mut rng: Rng) -> Self {
        let next_arrival = if e.rate > 0.0 { rng.exponential(e.rate) } else { f64::INFINITY };
        Self {
            lane: e.lane,
            rate: e.rate,
            exit_lane: e.exit_lane,
            exit_share: e.exit_share,
            next_arrival,
            queued: 0,
            pending: None,
            rng,
        }
    }

    /// Empties the queue and draws the next arrival afresh from `time`.
    pub(super) fn restart(&mut self, time: f64) {
        self.queued = 0;
        self.pending = None;
        self.next_arrival = if self.rate > 0.0 { time + self.rng.exponential(self.rate) } else { f64::INFINITY };
    }
}

impl Simulation {
    /// Queues the arrivals due at each entry and lets the next waiting
    /// vehicle in where there is room.
    pub(super) fn spawn_arrivals(&mut self) {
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
