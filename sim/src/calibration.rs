//! Car-following calibration: the IDM parameters that best explain a
//! vehicle's recorded accelerations, the way traffic engineers calibrate
//! a car-following model to trajectory data (Treiber & Kesting, *Traffic
//! Flow Dynamics*, ch. 16): minimise the error between the accelerations
//! the model predicts from each recorded frame's speed, gap and closing
//! speed and the accelerations the driver chose.
//!
//! The driver classifier uses the calibrated desired time gap, maximum
//! acceleration and desired speed as style features
//! ([`crate::style::StyleFeature::CalibratedTimeGap`] …): unlike one
//! frame's inversion of IDM with textbook constants, a calibration uses
//! every frame and fits the desired speed too, which the inversion has to
//! take as the limit.
//!
//! The error is Huber's (quadratic below [`HUBER_M_S2`], linear above): a
//! recorded acceleration that something other than the leader set (a red
//! signal, a lane's end, a merging vehicle) is an outlier, not a reason to
//! move every parameter. Minimised by Nelder–Mead (`argmin`) over the
//! logarithms of the five parameters, each kept within [`BOUNDS`].

use crate::driver::{DriverParams, Style};
use crate::style::StyleFrame;
use argmin::core::{CostFunction, Executor};
use argmin::solver::neldermead::NelderMead;

/// Every this many frames is used (5 Hz): car following changes more slowly
/// than that, and the calibration runs for every agent once a second in
/// style-conditioned runs. On the default training data (whole-track
/// moments) every frame and a tolerance of 1e-7 classified 0.970 of the
/// drivers right at three times the cost of these settings, which gave
/// 0.967 (EXPERIMENTS.md, "Driver classifier").
const FRAME_STEP: usize = 2;
/// Fewest usable frames a calibration needs (4 s at [`FRAME_STEP`]).
pub const MIN_FRAMES: usize = 20;
/// Where Huber's error turns from quadratic to linear (m/s²).
const HUBER_M_S2: f64 = 0.1;
/// Frames slower than this (m/s) are left out: a standing vehicle shows no
/// choice of its driver.
const MIN_SPEED: f64 = 1.0;
/// Frames turned further than this from their lane (rad) are changing lanes,
/// when the leader that matters is the one in the target lane.
const MAX_HEADING_TO_LANE: f64 = 0.01;
/// A leader farther than this (s of headway) no longer holds the driver back
/// measurably; the frame counts as free driving for [`Calibration::free_frames`].
const CLOSE_LEADER_HEADWAY_S: f64 = 4.0;
/// Nelder–Mead's iteration budget, the spread of the simplex's costs it
/// stops at, and the spread of its first simplex (in the logarithm of each
/// parameter) from the normal style's parameters, or from a previous
/// calibration of the same driver (a warm start).
const MAX_ITERATIONS: u64 = 600;
const SD_TOLERANCE: f64 = 1e-5;
const SIMPLEX_STEP: f64 = 0.2;
const WARM_SIMPLEX_STEP: f64 = 0.05;

/// (lowest, highest) of time gap (s), maximum acceleration (m/s²), desired
/// speed as a share of the limit, jam gap (m), comfortable deceleration (m/s²).
pub const BOUNDS: [(f64, f64); 5] = [(0.2, 4.0), (0.2, 5.0), (0.5, 1.8), (0.3, 8.0), (0.3, 8.0)];

/// A calibrated driver.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Calibration {
    /// The calibrated IDM driver: time gap, maximum acceleration, speed
    /// factor, jam gap and comfortable deceleration as fitted (its MOBIL
    /// parameters, which a calibration does not see, the normal style's).
    pub driver: DriverParams,
    /// Frames used that followed a leader within 4 s: what the time gap rests on.
    pub following_frames: usize,
    /// Frames used with no leader that close: what the desired speed rests on.
    pub free_frames: usize,
    /// Root mean square acceleration error over the usable frames, m/s².
    pub rms_error: f64,
}

impl Calibration {
    /// The time gap, where the frames determine it: at least [`MIN_FRAMES`]
    /// of following, and the fit not held at a bound.
    pub fn determined_time_gap(&self) -> Option<f64> {
        (self.following_frames >= MIN_FRAMES).then_some(self.driver.time_gap).filter(|&x| within_bounds(0, x))
    }

    /// The maximum acceleration, where the fit is not held at a bound.
    pub fn determined_max_accel(&self) -> Option<f64> {
        Some(self.driver.max_accel).filter(|&x| within_bounds(1, x))
    }

    /// The desired speed's share of the limit, where the frames determine
    /// it: at least [`MIN_FRAMES`] of free driving, the fit not at a bound.
    pub fn determined_speed_factor(&self) -> Option<f64> {
        (self.free_frames >= MIN_FRAMES).then_some(self.driver.speed_factor).filter(|&x| within_bounds(2, x))
    }
}

/// Whether parameter `k`'s value lies clear of its bounds (1 %): a fit held
/// at a bound says the frames do not determine it (on 2 minutes of a road
/// still filling up, such fits were the outliers that merged two styles
/// into one cluster; EXPERIMENTS.md, "Driver classifier").
fn within_bounds(k: usize, value: f64) -> bool {
    let (lowest, highest) = BOUNDS[k];
    value > 1.01 * lowest && value < 0.99 * highest
}

/// The frames a calibration uses: on a lane, keeping it, moving.
fn usable(frame: &StyleFrame) -> bool {
    frame.lane.is_some() && frame.speed >= MIN_SPEED && frame.heading_to_lane.abs() <= MAX_HEADING_TO_LANE
}

fn huber(error: f64) -> f64 {
    let e = error.abs();
    if e <= HUBER_M_S2 { 0.5 * e * e } else { HUBER_M_S2 * (e - 0.5 * HUBER_M_S2) }
}

/// The five calibrated parameters of `p` in [`BOUNDS`] order.
fn calibrated_parameters(p: &DriverParams) -> [f64; 5] {
    [p.time_gap, p.max_accel, p.speed_factor, p.min_gap, p.comfort_decel]
}

/// The IDM driver of a parameter vector (logarithms, clamped to [`BOUNDS`]).
fn driver(log_params: &[f64]) -> DriverParams {
    let value = |k: usize| log_params[k].exp().clamp(BOUNDS[k].0, BOUNDS[k].1);
    DriverParams {
        time_gap: value(0),
        max_accel: value(1),
        speed_factor: value(2),
        min_gap: value(3),
        comfort_decel: value(4),
        ..DriverParams::of_style(Style::Normal)
    }
}

/// IDM's prediction for one frame.
fn predicted(p: &DriverParams, frame: &StyleFrame) -> f64 {
    let desired_speed = p.speed_factor * frame.speed_limit;
    match frame.leader {
        Some((gap, leader_speed)) => p.idm(frame.speed, desired_speed, gap, frame.speed - leader_speed),
        None => p.idm(frame.speed, desired_speed, f64::INFINITY, 0.0),
    }
}

struct Problem<'a> {
    frames: &'a [StyleFrame],
}

impl CostFunction for Problem<'_> {
    type Param = Vec<f64>;
    type Output = f64;

    fn cost(&self, log_params: &Self::Param) -> Result<f64, argmin::core::Error> {
        let p = driver(log_params);
        Ok(self.frames.iter().map(|f| huber(f.acceleration - predicted(&p, f))).sum())
    }
}

/// Calibrates IDM to `window`, starting from `previous` (the same driver's
/// calibration over an earlier, overlapping window: an agent's moments
/// each second) if given; `None` with fewer than [`MIN_FRAMES`] usable
/// frames (counted at [`FRAME_STEP`]).
pub fn calibrate(window: &[StyleFrame], previous: Option<&Calibration>) -> Option<Calibration> {
    let frames: Vec<StyleFrame> = window.iter().step_by(FRAME_STEP).copied().filter(usable).collect();
    if frames.len() < MIN_FRAMES {
        return None;
    }
    let (from, step) = match previous {
        Some(c) => (c.driver, WARM_SIMPLEX_STEP),
        None => (DriverParams::of_style(Style::Normal), SIMPLEX_STEP),
    };
    let start = calibrated_parameters(&from).map(f64::ln).to_vec();
    let simplex = std::iter::once(start.clone())
        .chain((0..start.len()).map(|k| {
            let mut vertex = start.clone();
            vertex[k] += step;
            vertex
        }))
        .collect();
    let solver = NelderMead::new(simplex).with_sd_tolerance(SD_TOLERANCE).ok()?;
    let result = Executor::new(Problem { frames: &frames }, solver)
        .configure(|state| state.max_iters(MAX_ITERATIONS))
        .run()
        .ok()?;
    let best = result.state.best_param?;
    let p = driver(&best);
    let squared: f64 = frames.iter().map(|f| (f.acceleration - predicted(&p, f)).powi(2)).sum();
    let following_frames =
        frames.iter().filter(|f| f.leader.is_some_and(|(gap, _)| gap <= CLOSE_LEADER_HEADWAY_S * f.speed)).count();
    Some(Calibration {
        driver: p,
        following_frames,
        free_frames: frames.len() - following_frames,
        rms_error: (squared / frames.len() as f64).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 90 s of an IDM driver: 45 s behind a leader that speeds up and slows
    /// down, then 45 s free from standing at the limit's half.
    fn drive(p: &DriverParams, limit: f64) -> Vec<StyleFrame> {
        let dt = crate::traffic::DT;
        let (mut v, mut gap, mut frames) = (15.0, 30.0, Vec::new());
        for k in 0..900 {
            let t = k as f64 * dt;
            let following = k < 450;
            if k == 450 {
                v = 0.5 * limit;
            }
            let leader_speed = 15.0 + 5.0 * (0.2 * t).sin();
            let leader = following.then_some((gap, leader_speed));
            let frame = StyleFrame {
                speed: v,
                acceleration: 0.0,
                yaw_rate: 0.0,
                heading_to_lane: 0.0,
                lane: Some(1),
                leader,
                speed_limit: limit,
            };
            let acceleration = predicted(p, &frame);
            frames.push(StyleFrame { acceleration, ..frame });
            gap += (leader_speed - v) * dt;
            v = (v + acceleration * dt).max(0.0);
        }
        frames
    }

    #[test]
    fn calibration_recovers_the_parameters_of_an_idm_driver() {
        let truth = DriverParams {
            time_gap: 1.1,
            max_accel: 1.9,
            speed_factor: 1.08,
            min_gap: 1.7,
            comfort_decel: 2.6,
            ..DriverParams::of_style(Style::Normal)
        };
        let mut frames = drive(&truth, 30.0);
        let c = calibrate(&frames, None).expect("enough frames");
        for (found, true_value) in [(c.driver.time_gap, 1.1), (c.driver.max_accel, 1.9), (c.driver.speed_factor, 1.08)]
        {
            assert!((found / true_value - 1.0).abs() < 0.02, "{c:?}");
        }
        assert!(c.rms_error < 0.01 && c.following_frames == 225 && c.free_frames == 225, "{c:?}");
        assert_eq!(c.determined_time_gap(), Some(c.driver.time_gap));
        // Held at a bound, or without following: not determined.
        let with_driver = |driver: DriverParams| Calibration { driver, ..c };
        assert_eq!(with_driver(DriverParams { time_gap: BOUNDS[0].1, ..c.driver }).determined_time_gap(), None);
        assert_eq!(Calibration { following_frames: MIN_FRAMES - 1, ..c }.determined_time_gap(), None);
        assert_eq!(with_driver(DriverParams { max_accel: BOUNDS[1].0, ..c.driver }).determined_max_accel(), None);
        assert_eq!(Calibration { free_frames: 0, ..c }.determined_speed_factor(), None);
        // A red signal's hard stop in a few frames moves the fit little (Huber).
        for f in &mut frames[100..110] {
            f.acceleration = -6.0;
        }
        let robust = calibrate(&frames, None).unwrap();
        assert!(
            (robust.driver.time_gap / 1.1 - 1.0).abs() < 0.05 && (robust.driver.max_accel / 1.9 - 1.0).abs() < 0.05,
            "{robust:?}"
        );
        // Standing, changing lanes or off the lanes: no frame to calibrate on.
        let unusable: Vec<StyleFrame> = frames[..40]
            .iter()
            .enumerate()
            .map(|(k, f)| match k % 3 {
                0 => StyleFrame { speed: 0.0, ..*f },
                1 => StyleFrame { heading_to_lane: 0.05, ..*f },
                _ => StyleFrame { lane: None, ..*f },
            })
            .collect();
        assert!(calibrate(&unusable, None).is_none());
        // Started from a nearby calibration (an agent's previous moment), the
        // same optimum.
        let near = with_driver(DriverParams { time_gap: 1.2, max_accel: 1.8, ..c.driver });
        let warm = calibrate(&frames[..400], Some(&near)).unwrap();
        let cold = calibrate(&frames[..400], None).unwrap();
        assert!((warm.driver.time_gap / cold.driver.time_gap - 1.0).abs() < 0.01, "{warm:?} vs {cold:?}");
        assert!((warm.driver.max_accel / cold.driver.max_accel - 1.0).abs() < 0.01, "{warm:?} vs {cold:?}");
    }
}
