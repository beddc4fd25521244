//! Departures: why a vehicle leaves the road (the end of its route, its
//! exit, off the road, a collision) and its removal from the scene.

use super::{Departure, DepartureReason, Simulation, Vehicle};
use crate::road::{LaneKind, Road, Section, footprint_outside};

impl Simulation {
    pub(super) fn remove_departed(&mut self) {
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

    /// Marks every pair of nearby vehicles whose boxes overlap; true if any.
    pub(super) fn detect_collisions(&mut self) -> bool {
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
}

/// Why the vehicle, just moved into `section` and reaching
/// `lateral_half_extent` across the road, departs, if it does; its lane is
/// still the one it moved from.
pub(super) fn departure_reason(
    v: &Vehicle,
    road: &Road,
    section: &Section,
    lateral_half_extent: f64,
) -> Option<DepartureReason> {
    let s = v.motion.s;
    let previous_lane = v.lane.map(|l| &road.lanes[l]);
    if !v.wrong_way && s > road.length() {
        Some(DepartureReason::ReachedEnd)
    } else if previous_lane.is_some_and(|l| l.kind == LaneKind::Exit && s >= l.to) {
        Some(DepartureReason::TookExit)
    } else if v.wrong_way && previous_lane.is_some_and(|l| s < l.from) {
        Some(DepartureReason::ReachedEnd)
    } else if is_off_road(road, section, v, lateral_half_extent) {
        Some(DepartureReason::OffRoad)
    } else {
        None
    }
}

/// Has the vehicle's footprint, reaching `half` across the road, left the
/// drivable area (beyond a tolerance of wheels over the edge line)? It lies
/// in `section`.
fn is_off_road(road: &Road, section: &Section, v: &Vehicle, half: f64) -> bool {
    let d = v.motion.d;
    if let Some(l) = v.lane
        && section.lanes[l].exists
        && (d - road.lanes[l].center).abs() + half <= 0.5 * road.lanes[l].width
    {
        return false;
    }
    footprint_outside(section.drivable_interval(d), d, half)
}
