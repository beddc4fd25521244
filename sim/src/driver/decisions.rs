//! The expert drivers' decisions each step, read from the simulation's
//! scene: IDM car following (leader, lane end, signal), MOBIL lane changes
//! with the routing and rare-behaviour terms, and the steering toward a lane.

use crate::driver::{Manoeuvre, RareBehaviours};
use crate::road::{LOOKAHEAD_M, LaneKind, SignalState};
use crate::traffic::{Leader, Simulation, Vehicle};
use crate::vehicle::Action;
use std::f64::consts::PI;

/// Drivers reconsider lanes once a second, staggered over the steps.
const DECISION_PERIOD_STEPS: u64 = 10;
/// Keep-right bias of MOBIL, m/s².
const KEEP_RIGHT_BIAS: f64 = 0.3;
/// A lane that ends within this distance is not chosen discretionarily, m.
const AVOID_ENDING_LANE_M: f64 = 200.0;
/// Mandatory lane changes grow urgent over this distance before a lane end, m.
const MANDATORY_HORIZON_M: f64 = 300.0;
/// Wrong-way drivers crawl at this share of the limit.
pub(crate) const WRONG_WAY_SPEED_FACTOR: f64 = 0.4;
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
/// Below this speed (m/s) a lane change is neither begun without forward
/// room nor continued while the vehicle is still in its old lane.
pub(crate) const LANE_CHANGE_MIN_SPEED: f64 = 1.0;
/// New vehicles drive this long before they consider changing lanes, s: the
/// entry is a boundary of the modelled road, where traffic arrives sorted.
const ENTRY_SETTLE_S: f64 = 4.0;

/// What one driver decided this step.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Decision {
    pub(crate) action: Action,
    pub(crate) lane_change: Option<(usize, Manoeuvre)>,
}

impl Simulation {
    /// What the driver of vehicle `i` does this step; a controlled vehicle
    /// has no driver, and waits for its action, unless drivers drive
    /// controlled vehicles too.
    pub(crate) fn decide(&self, i: usize) -> Decision {
        let v = &self.vehicles[i];
        if v.controlled && !self.drivers_drive_controlled {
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
