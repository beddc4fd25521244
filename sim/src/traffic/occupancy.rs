//! Per-lane occupancy lists sorted by `s`, and what is read from them: each
//! vehicle's leader, and the vehicles ahead of and behind one in a lane.

use super::Simulation;

/// Lateral clearance below which a vehicle ahead counts as in one's path, m.
const PATH_MARGIN_M: f64 = 0.3;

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

impl Simulation {
    /// Nearest vehicles ahead of and behind `s` in `lane`, with bumper gaps
    /// measured from the vehicle at `me`, which is skipped if listed.
    pub(crate) fn around_in_lane(&self, lane: usize, me: usize) -> (Option<Leader>, Option<Leader>) {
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

    pub(super) fn rebuild_occupancy(&mut self) {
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

    /// Each vehicle's leader: the nearest vehicle ahead in the lanes it
    /// touches whose footprint overlaps its own across the road (a car merely
    /// beside the path, e.g. in the lane one is leaving, is not followed).
    /// The same pass over the lists notes each vehicle's own-lane slot.
    pub(super) fn find_leaders(&mut self) {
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
}

/// `list.partition_point(|o| o.s < s)` for a list sorted by `s`, searching
/// only down to a short stretch that is then counted without branches: the
/// chain of dependent loads of a full binary search, not its instructions,
/// made it a large share of an observation.
pub(super) fn split_at_s(list: &[Occupant], s: f64) -> usize {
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
