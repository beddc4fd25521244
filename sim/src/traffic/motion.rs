//! Moving vehicles: the terms derived from a vehicle's motion, each step's
//! move by the decided actions, and the lane bookkeeping and labels after it.

use super::departures::departure_reason;
use super::{DT, DepartureReason, Simulation, Vehicle};
use crate::driver::Manoeuvre;
use crate::driver::decisions::{Decision, LANE_CHANGE_MIN_SPEED};
use crate::road::{LaneKind, Road, Section, SignalState};
use crate::vehicle::VehicleId;

/// An overtaking driver who has not passed and returned by then gives up, s.
const OVERTAKE_GIVE_UP_S: f64 = 30.0;
/// A lane change is complete this close to the target lane's centre, m.
const LANE_CHANGE_DONE_M: f64 = 0.15;

/// What a step and the observations read, many times over, of a vehicle's
/// current motion, derived once whenever it moves or enters: `sin_cos` of the
/// heading was the largest single cost of a step (each leader candidate,
/// occupancy test, IDM speed and observation recomputed it), and the road
/// section replaces scans over lanes, lines and pieces.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MotionTerms {
    pub(crate) sin_cos: (f64, f64),
    /// [`crate::vehicle::OrientedBox::lateral_half_extent`] of the vehicle's box.
    pub(super) lateral_half_extent: f64,
    /// [`crate::vehicle::Motion::speed_along`].
    pub(super) speed_along: f64,
    /// The [`crate::road::RoadSections`] index of the section that holds the vehicle.
    pub(super) section: usize,
}

impl MotionTerms {
    /// The terms of `v`, which lies in road section `section`.
    pub(super) fn of(v: &Vehicle, section: usize) -> Self {
        let sin_cos = v.motion.heading.sin_cos();
        Self {
            sin_cos,
            lateral_half_extent: v.oriented_box().lateral_half_extent_with_heading_sin_cos(sin_cos),
            speed_along: v.motion.speed * sin_cos.1,
            section,
        }
    }
}

impl Simulation {
    /// Moves every vehicle by its decision (beginning the lane changes
    /// decided) and notes in `departing` which ones depart.
    pub(super) fn move_vehicles(&mut self) {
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
    }
}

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
    let reason = departure_reason(v, road, section, lateral_half_extent);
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
