//! Inverse kinematics: the (acceleration, yaw rate) actions, speeds and
//! headings implied by a sampled trajectory of world positions.
//!
//! Every source of expert data — the built-in synthetic experts, and any
//! importer of real tracks (UAV, NGSIM, highD, SUMO output) — derives its
//! actions here and nowhere else, so an action means the same thing in every
//! data set and in the simulation.
//!
//! The differences are the exact inverse of [`crate::vehicle::Motion::advance`]:
//! with `u_t = (p_{t+1} − p_t)/dt`, the speed after step t is `|u_t|` and the
//! heading during it is `atan2(u_t)`, so
//!
//! ```text
//! a_t = (|u_t| − |u_{t−1}|) / dt          ω_t = (∠u_{t+1} − ∠u_t) / dt
//! ```
//!
//! Before differencing, positions get `smoothing_passes` passes of the
//! binomial filter [1 2 1]/4 (light smoothing against detection jitter; it
//! leaves constant-acceleration motion unchanged up to an offset). Where a
//! vehicle stands (speed below 0.1 m/s) its heading is undefined and the last
//! known one is held.

/// `angle` brought into [−π, π): the turn from one heading to another the
/// short way round.
pub fn wrap_angle(angle: f64) -> f64 {
    (angle + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// Positions are smoothed this many times by default (real and synthetic alike).
pub const DEFAULT_SMOOTHING_PASSES: usize = 1;

/// Below this speed (m/s) a vehicle stands: its heading is held.
pub const STANDING_SPEED: f64 = 0.1;

/// Per-sample motion derived from a track; every vector has the track's length.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DerivedMotion {
    /// The positions after smoothing: those the rest is derived from, and
    /// so the ones that agree with it (the raw ones keep their noise).
    pub position: Vec<[f64; 2]>,
    pub speed: Vec<f64>,
    pub heading: Vec<f64>,
    pub acceleration: Vec<f64>,
    pub yaw_rate: Vec<f64>,
}

/// Derives speeds, headings and actions from world positions sampled every
/// `dt` seconds. Tracks of fewer than two samples have no motion: zeros.
pub fn derive(xy: &[[f64; 2]], dt: f64, smoothing_passes: usize) -> DerivedMotion {
    derive_with(xy, dt, smoothing_passes, Noise::None)
}

/// [`derive`] for measured positions with errors of their own (NGSIM's
/// video tracking): each smoothing pass also carries the track's two end
/// points along with the smoothed positions next to them (linearly
/// extrapolated; [`derive`] keeps them, which for noisy ends makes the
/// first and last actions the noise's), and the heading is held wherever
/// the speed is below `standing_speed` (m/s) rather than [`STANDING_SPEED`]:
/// a vehicle that stands or creeps moves by noise, in noise's direction.
pub fn derive_noisy(xy: &[[f64; 2]], dt: f64, smoothing_passes: usize, standing_speed: f64) -> DerivedMotion {
    derive_with(xy, dt, smoothing_passes, Noise::Measured { standing_speed })
}

/// What [`derive_with`] assumes of the positions' errors.
#[derive(Clone, Copy)]
enum Noise {
    None,
    Measured { standing_speed: f64 },
}

fn derive_with(xy: &[[f64; 2]], dt: f64, smoothing_passes: usize, noise: Noise) -> DerivedMotion {
    let standing_speed = match noise {
        Noise::None => STANDING_SPEED,
        Noise::Measured { standing_speed } => standing_speed,
    };
    let n = xy.len();
    if n < 2 {
        return DerivedMotion {
            position: xy.to_vec(),
            speed: vec![0.0; n],
            heading: vec![0.0; n],
            acceleration: vec![0.0; n],
            yaw_rate: vec![0.0; n],
        };
    }
    let mut p = xy.to_vec();
    for _ in 0..smoothing_passes {
        smooth(&mut p);
        if let (Noise::Measured { .. }, 3..) = (noise, n) {
            p[0] = [2.0 * p[1][0] - p[2][0], 2.0 * p[1][1] - p[2][1]];
            p[n - 1] = [2.0 * p[n - 2][0] - p[n - 3][0], 2.0 * p[n - 2][1] - p[n - 3][1]];
        }
    }
    // Segment velocities u_t for t in 0..n-1.
    let segments: Vec<[f64; 2]> = p.windows(2).map(|w| [(w[1][0] - w[0][0]) / dt, (w[1][1] - w[0][1]) / dt]).collect();
    let mut heading_of_segment = Vec::with_capacity(n - 1);
    let mut last: Option<f64> = None;
    for u in &segments {
        let speed = u[0].hypot(u[1]);
        let raw = u[1].atan2(u[0]);
        let angle = match last {
            _ if speed >= standing_speed => match last {
                // Unwrap so yaw rates never jump by 2π.
                Some(prev) => prev + wrap_angle(raw - prev),
                None => raw,
            },
            Some(prev) => prev,
            None => f64::NAN,
        };
        heading_of_segment.push(angle);
        if !angle.is_nan() {
            last = Some(angle);
        }
    }
    // A track that starts standing takes its first known heading.
    let first_known = heading_of_segment.iter().copied().find(|a| !a.is_nan()).unwrap_or(0.0);
    for a in heading_of_segment.iter_mut().take_while(|a| a.is_nan()) {
        *a = first_known;
    }
    let segment_speed: Vec<f64> = segments.iter().map(|u| u[0].hypot(u[1])).collect();

    let speed: Vec<f64> = (0..n).map(|t| segment_speed[t.saturating_sub(1)]).collect();
    let heading: Vec<f64> = (0..n).map(|t| heading_of_segment[t.min(n - 2)]).collect();
    // Interior differences exist for 3+ samples; the ends repeat their neighbour.
    let acceleration: Vec<f64> = (0..n)
        .map(|t| {
            let t = t.clamp(1, n.saturating_sub(2).max(1));
            if n < 3 { 0.0 } else { (segment_speed[t] - segment_speed[t - 1]) / dt }
        })
        .collect();
    let yaw_rate: Vec<f64> = (0..n)
        .map(|t| {
            let t = t.min(n.saturating_sub(3));
            if n < 3 { 0.0 } else { (heading_of_segment[t + 1] - heading_of_segment[t]) / dt }
        })
        .collect();
    DerivedMotion { position: p, speed, heading, acceleration, yaw_rate }
}

/// One pass of [1 2 1]/4; the end points keep their values.
fn smooth(p: &mut [[f64; 2]]) {
    if p.len() < 3 {
        return;
    }
    let mut previous = p[0];
    for t in 1..p.len() - 1 {
        let current = p[t];
        for k in 0..2 {
            p[t][k] = 0.25 * previous[k] + 0.5 * current[k] + 0.25 * p[t + 1][k];
        }
        previous = current;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::road::{Piece, ReferenceLine};
    use crate::vehicle::{Action, Motion};

    #[test]
    fn constant_acceleration_on_a_straight_is_recovered_exactly() {
        // p_t = 10·t·dt + ½·2·(t·dt)²  ⇒ a = 2, ω = 0 everywhere inside the track.
        let dt = 0.1;
        let xy: Vec<[f64; 2]> = (0..50)
            .map(|t| {
                let time = t as f64 * dt;
                [10.0 * time + time * time, 0.0]
            })
            .collect();
        let m = derive(&xy, dt, 0);
        for t in 1..48 {
            assert!((m.acceleration[t] - 2.0).abs() < 1e-9, "t={t}: {}", m.acceleration[t]);
            assert!(m.yaw_rate[t].abs() < 1e-12);
        }
        // Speed after the first step: |p1 − p0|/dt = (1 + 0.01)/0.1 = 10.1
        assert!((m.speed[1] - 10.1).abs() < 1e-9);
    }

    #[test]
    fn circle_gives_speed_over_radius() {
        let (radius, speed, dt) = (50.0, 10.0, 0.1);
        let omega = speed / radius;
        let xy: Vec<[f64; 2]> = (0..200)
            .map(|t| {
                let a = omega * t as f64 * dt;
                [radius * a.sin(), radius * (1.0 - a.cos())]
            })
            .collect();
        let m = derive(&xy, dt, DEFAULT_SMOOTHING_PASSES);
        for t in 2..197 {
            assert!((m.yaw_rate[t] - omega).abs() < 1e-6, "t={t}: {}", m.yaw_rate[t]);
            assert!((m.speed[t] - speed).abs() < 0.01);
        }
        // 200 steps at 0.2 rad/s turn 4 rad: headings unwrap beyond π.
        assert!(m.heading[199] > std::f64::consts::PI);
    }

    #[test]
    fn inverts_the_simulation_integrator() {
        // Drive a vehicle through a lane change on a curved road with known
        // actions; the actions derived from its world positions must match.
        let road = ReferenceLine::new(&[
            Piece { length: 300.0, curvature: 0.0 },
            Piece { length: 600.0, curvature: 1.0 / 800.0 },
        ]);
        let dt = 0.1;
        let mut motion = Motion { s: 250.0, d: 1.875, speed: 20.0, ..Motion::default() };
        let mut applied = Vec::new();
        let mut xy = Vec::new();
        for t in 0..300 {
            let time = t as f64 * dt;
            let steer = if (5.0..6.0).contains(&time) {
                0.06
            } else if (6.0..7.0).contains(&time) {
                -0.06
            } else {
                0.0
            };
            let kappa = road.curvature_at(motion.s);
            let action = Action {
                acceleration: (time * 0.7).sin(),
                yaw_rate: steer + kappa * motion.speed * motion.heading.cos(),
            };
            let (x, y) = road.to_world(motion.s, motion.d);
            xy.push([x, y]);
            applied.push(action);
            motion.advance(action, kappa, dt);
        }
        let exact = derive(&xy, dt, 0);
        // The integrator samples curvature once per step, so the step that
        // crosses the straight-to-arc joint differs from exact geometry.
        let crosses_joint = |t: usize| (xy[t][0] - 300.0).abs() < 5.0 || (xy[t + 1][0] - 300.0).abs() < 5.0;
        for t in (1..297).filter(|&t| !crosses_joint(t) && !crosses_joint(t - 1)) {
            assert!((exact.acceleration[t] - applied[t].acceleration).abs() < 2e-3, "a at {t}");
            assert!((exact.yaw_rate[t] - applied[t].yaw_rate).abs() < 2e-3, "ω at {t}");
        }
        let smoothed = derive(&xy, dt, DEFAULT_SMOOTHING_PASSES);
        let rms = |f: &dyn Fn(usize) -> f64| ((2..296).map(|t| f(t).powi(2)).sum::<f64>() / 294.0).sqrt();
        assert!(rms(&|t| smoothed.acceleration[t] - applied[t].acceleration) < 0.02);
        assert!(rms(&|t| smoothed.yaw_rate[t] - applied[t].yaw_rate) < 0.01);
    }

    #[test]
    fn the_positions_returned_are_the_smoothed_ones_the_actions_come_from() {
        // A straight line at 20 m/s with ±0.3 m of alternating noise across it.
        let truth: Vec<[f64; 2]> = (0..60).map(|t| [2.0 * t as f64, 0.0]).collect();
        let noisy: Vec<[f64; 2]> =
            truth.iter().enumerate().map(|(t, p)| [p[0], if t % 2 == 0 { 0.3 } else { -0.3 }]).collect();
        assert_eq!(derive(&noisy, 0.1, 0).position, noisy, "no smoothing: the positions as given");
        let smoothed = derive(&noisy, 0.1, 10);
        let off = |p: &[[f64; 2]]| p[5..55].iter().map(|q| q[1].abs()).fold(0.0, f64::max);
        assert!(off(&smoothed.position) < 0.01, "the noise is filtered out: {}", off(&smoothed.position));
        // Their speeds are the smoothed positions' own.
        let speed = (smoothed.position[31][0] - smoothed.position[30][0])
            .hypot(smoothed.position[31][1] - smoothed.position[30][1])
            / 0.1;
        assert!((smoothed.speed[31] - speed).abs() < 1e-9);
    }

    #[test]
    fn standing_vehicle_keeps_its_heading_and_short_tracks_are_zero() {
        let xy = [[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [0.0, 2.0], [0.0, 2.0], [0.0, 3.0]];
        let m = derive(&xy, 0.1, 0);
        assert!(m.heading.iter().all(|h| (h - std::f64::consts::FRAC_PI_2).abs() < 1e-12));
        assert!(m.yaw_rate.iter().all(|w| w.abs() < 1e-12));
        assert_eq!(
            derive(&[[1.0, 2.0]], 0.1, 1),
            DerivedMotion {
                position: vec![[1.0, 2.0]],
                speed: vec![0.0],
                heading: vec![0.0],
                acceleration: vec![0.0],
                yaw_rate: vec![0.0]
            }
        );
        // Two samples: a speed but no second difference; three: one of each.
        let two = derive(&[[0.0, 0.0], [1.0, 0.0]], 0.1, 0);
        assert_eq!((two.speed, two.acceleration), (vec![10.0, 10.0], vec![0.0, 0.0]));
        let three = derive(&[[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]], 0.1, 0);
        assert_eq!(three.acceleration, vec![100.0, 100.0, 100.0]); // (20 − 10 m/s) / 0.1 s
    }
}
