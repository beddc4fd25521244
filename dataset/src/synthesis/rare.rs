//! Finding the rare samples of a data set (DSD's input): each rare-class
//! event is one vehicle's run of frames, found from the per-frame manoeuvre
//! labels and, for the classes no label names, from kinematics.

use super::tracks::{Row, Tracks};
use cusgail_sim::driver::Manoeuvre;

/// The rare behaviours DSD synthesizes (seed 000 Table 1, and the ones our
/// test road shows matter: standing queues at a lane drop and a signal).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RareClass {
    Overtaking,
    CuttingIn,
    /// Two or more lane changes within `continuous_lane_change_s`.
    ContinuousLaneChange,
    RestrictedArea,
    RunningRedLight,
    WrongWay,
    /// Braking at `hard_brake` or harder towards a leader slower than
    /// `queue_speed` (the end of a standing queue).
    HardBrakingIntoQueue,
}

impl RareClass {
    pub const ALL: [RareClass; 7] = [
        RareClass::Overtaking,
        RareClass::CuttingIn,
        RareClass::ContinuousLaneChange,
        RareClass::RestrictedArea,
        RareClass::RunningRedLight,
        RareClass::WrongWay,
        RareClass::HardBrakingIntoQueue,
    ];

    pub fn name(self) -> &'static str {
        match self {
            RareClass::Overtaking => "overtaking",
            RareClass::CuttingIn => "cutting_in",
            RareClass::ContinuousLaneChange => "continuous_lane_change",
            RareClass::RestrictedArea => "restricted_area",
            RareClass::RunningRedLight => "running_red_light",
            RareClass::WrongWay => "wrong_way",
            RareClass::HardBrakingIntoQueue => "hard_braking_into_queue",
        }
    }

    /// The per-frame label that marks this class, where one does.
    fn manoeuvre(self) -> Option<Manoeuvre> {
        match self {
            RareClass::Overtaking => Some(Manoeuvre::Overtaking),
            RareClass::CuttingIn => Some(Manoeuvre::CuttingIn),
            RareClass::RestrictedArea => Some(Manoeuvre::RestrictedArea),
            RareClass::RunningRedLight => Some(Manoeuvre::RunningRedLight),
            RareClass::WrongWay => Some(Manoeuvre::WrongWay),
            RareClass::ContinuousLaneChange | RareClass::HardBrakingIntoQueue => None,
        }
    }
}

/// What makes a frame rare where no label says so.
#[derive(Clone, Copy, Debug)]
pub struct Thresholds {
    pub continuous_lane_change_s: f64,
    pub hard_brake: f64,
    pub queue_speed: f64,
}

/// One occurrence of a rare class: a vehicle's rows `first..=last` (indices
/// into its track).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RareEvent {
    pub class: RareClass,
    pub vehicle: u32,
    pub first: usize,
    pub last: usize,
}

/// Every event of `classes` in `tracks`, in (class, vehicle, time) order.
pub fn find_events(tracks: &Tracks, classes: &[RareClass], thresholds: &Thresholds, dt: f64) -> Vec<RareEvent> {
    let mut events = Vec::new();
    for &class in classes {
        for (&vehicle, rows) in tracks.iter() {
            let marks: Vec<bool> = match class.manoeuvre() {
                Some(m) => rows.iter().map(|r| r.manoeuvre == m).collect(),
                None if class == RareClass::HardBrakingIntoQueue => rows
                    .iter()
                    .map(|r| {
                        r.acceleration <= -thresholds.hard_brake
                            && r.leader_speed.is_some_and(|v| v < thresholds.queue_speed)
                    })
                    .collect(),
                None => continuous_lane_changes(rows, thresholds.continuous_lane_change_s, dt),
            };
            let mut k = 0;
            while k < marks.len() {
                if !marks[k] {
                    k += 1;
                    continue;
                }
                let first = k;
                while k + 1 < marks.len() && marks[k + 1] {
                    k += 1;
                }
                events.push(RareEvent { class, vehicle, first, last: k });
                k += 1;
            }
        }
    }
    events
}

/// Marks the rows from one lane change to the next where the two are at
/// most `within_s` apart.
fn continuous_lane_changes(rows: &[Row], within_s: f64, dt: f64) -> Vec<bool> {
    let changes: Vec<usize> = (1..rows.len())
        .filter(|&k| rows[k].lane >= 0 && rows[k - 1].lane >= 0 && rows[k].lane != rows[k - 1].lane)
        .collect();
    let within = (within_s / dt).round() as usize;
    let mut marks = vec![false; rows.len()];
    for pair in changes.windows(2) {
        if pair[1] - pair[0] <= within {
            marks[pair[0]..=pair[1]].iter_mut().for_each(|m| *m = true);
        }
    }
    marks
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(lane: i32, manoeuvre: Manoeuvre, acceleration: f64, leader_speed: Option<f64>) -> Row {
        Row { lane, manoeuvre, acceleration, leader_speed, ..Row::default() }
    }

    #[test]
    fn events_are_runs_of_labelled_or_kinematic_frames() {
        let keep = Manoeuvre::LaneKeeping;
        let mut tracks = Tracks::default();
        tracks.insert(
            7,
            vec![
                row(2, keep, 0.0, None),
                row(2, Manoeuvre::Overtaking, 0.0, None),
                row(3, Manoeuvre::Overtaking, 0.0, None),
                row(3, keep, -4.0, Some(0.5)),
                row(3, keep, -4.0, Some(5.0)),
                row(2, keep, 0.0, None),
            ],
        );
        let thresholds = Thresholds { continuous_lane_change_s: 0.3, hard_brake: 3.0, queue_speed: 2.0 };
        let events = find_events(&tracks, &RareClass::ALL, &thresholds, 0.1);
        let found: Vec<(RareClass, usize, usize)> = events.iter().map(|e| (e.class, e.first, e.last)).collect();
        assert_eq!(
            found,
            [
                (RareClass::Overtaking, 1, 2),
                (RareClass::ContinuousLaneChange, 2, 5),
                (RareClass::HardBrakingIntoQueue, 3, 3)
            ]
        );
    }
}
