//! Re-simulating a recorded track from a perturbed state: the vehicle moves
//! by the simulation's kinematics ([`Motion::advance`]) under actions that
//! steer it back toward the recorded speed profile and lateral path, so
//! what follows the perturbation differs (speed, position, timing) while the
//! manoeuvre — the lanes it drives through, in order — stays the recorded one.

use super::tracks::Row;
use cusgail_sim::kinematics::wrap_angle;
use cusgail_sim::road::Road;
use cusgail_sim::vehicle::{Action, Motion};

/// A change to a track's state at its first row.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Perturbation {
    /// Added to the speed, m/s (the result is at least 0).
    pub speed: f64,
    /// Added to the acceleration, m/s²; fades over the speed recovery time.
    pub acceleration: f64,
    /// Added to the heading, rad.
    pub heading: f64,
    /// Added to the arc length, m (a neighbour moved along its lane).
    pub s: f64,
}

/// How fast the re-simulated vehicle returns toward the recording.
#[derive(Clone, Copy, Debug)]
pub struct Recovery {
    /// Time constant of the speed error, s.
    pub speed_s: f64,
    /// Time constant of the lateral offset error, s.
    pub lateral_s: f64,
}

/// The motion, row by row, of `recorded` re-simulated from its first row
/// changed by `perturbation`, steps of `dt`. The first entry is the
/// perturbed start.
pub fn resimulate(
    road: &Road,
    recorded: &[Row],
    perturbation: Perturbation,
    recovery: Recovery,
    dt: f64,
) -> Vec<Motion> {
    let Some(start) = recorded.first() else { return Vec::new() };
    let mut motion = Motion {
        s: start.s + perturbation.s,
        d: start.d,
        heading: start.heading_to_lane + perturbation.heading,
        speed: (start.speed + perturbation.speed).max(0.0),
        acceleration: start.acceleration + perturbation.acceleration,
        yaw_rate: start.yaw_rate,
    };
    let mut motions = Vec::with_capacity(recorded.len());
    motions.push(motion);
    for k in 0..recorded.len().saturating_sub(1) {
        let (from, to) = (&recorded[k], &recorded[k + 1]);
        let after = recorded.get(k + 2).unwrap_or(to);
        let elapsed = (k + 1) as f64 * dt;
        let fading = perturbation.acceleration * (-elapsed / recovery.speed_s).exp();
        let acceleration = (to.speed - from.speed) / dt + (from.speed - motion.speed) / recovery.speed_s + fading;
        // This step moves along the heading already set; the yaw rate sets
        // the next step's: the one whose lateral rate follows the recorded
        // path and closes the offset this step leaves, driving the way the
        // recording drives (wrong-way tracks face back).
        let speed = (motion.speed + acceleration * dt).max(0.0);
        let d_end = motion.d + speed * motion.heading.sin() * dt;
        let lateral_rate = (after.d - to.d) / dt + (to.d - d_end) / recovery.lateral_s;
        let ratio = (lateral_rate / speed.max(0.5)).clamp(-0.9, 0.9);
        let forward = if to.heading_to_lane.cos() >= 0.0 { 1.0 } else { -1.0 };
        let wanted = ratio.atan2(forward * (1.0 - ratio * ratio).sqrt());
        let curvature = road.reference.curvature_at(motion.s);
        let s_dot = speed * motion.heading.cos() / (1.0 - curvature * motion.d);
        let turn = wrap_angle(wanted - motion.heading);
        let yaw_rate = curvature * s_dot + turn / dt;
        motion.advance(Action { acceleration, yaw_rate }, curvature, dt);
        motions.push(motion);
    }
    motions
}

#[cfg(test)]
mod tests {
    use super::*;
    use cusgail_sim::scenario::Scenario;

    /// A straight track at 20 m/s changing lanes by `shift` m over 4 s.
    fn lane_change(road: &Road, shift: f64) -> Vec<Row> {
        (0..80)
            .map(|k| {
                let t = k as f64 * 0.1;
                let progress = ((t - 2.0) / 4.0).clamp(0.0, 1.0);
                let d = 1.875 + shift * (3.0 - 2.0 * progress) * progress * progress;
                let s = 200.0 + 20.0 * t;
                let (x, y) = road.reference.to_world(s, d);
                Row { frame: k, time: t, s, d, x, y, speed: 20.0, ..Row::default() }
            })
            .collect()
    }

    #[test]
    fn an_unperturbed_track_is_reproduced_and_a_perturbed_one_returns_to_its_path() {
        let road = Scenario::load("merge").unwrap().road;
        let recorded = lane_change(&road, 3.75);
        let recovery = Recovery { speed_s: 3.0, lateral_s: 1.0 };
        let same = resimulate(&road, &recorded, Perturbation::default(), recovery, 0.1);
        for (m, r) in same.iter().zip(&recorded) {
            assert!((m.s - r.s).abs() < 0.3 && (m.d - r.d).abs() < 0.15, "{m:?} against {r:?}");
        }
        let faster = Perturbation { speed: 2.0, heading: 0.02, ..Perturbation::default() };
        let moved = resimulate(&road, &recorded, faster, recovery, 0.1);
        let last = moved.last().unwrap();
        assert!((last.speed - 20.0).abs() < 0.2, "the speed came back: {}", last.speed);
        assert!(last.s - recorded.last().unwrap().s > 3.0, "ahead of the recording: {}", last.s);
        assert!((last.d - recorded.last().unwrap().d).abs() < 0.1, "on the recorded lane: {}", last.d);
    }
}
