//! Driving-style features of one moment: what the driver classifier (DC,
//! seed 000 §3.1.2, design §4) clusters. A moment is a window of a
//! vehicle's consecutive frames (3 s by default); [`moment_features`] turns
//! it into one value per [`StyleFeature`], NaN where the window does not
//! define it (no leader, say). The same function serves recorded tracks
//! (`cusgail_dataset::styles`) and the agents an actor drives (their
//! distance from their style's centre), so both are measured alike.

use crate::metrics::FOLLOWING_MAX_HEADWAY_S;
use crate::traffic::Simulation;

/// What one frame of a vehicle contributes to its style features.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StyleFrame {
    /// m/s
    pub speed: f64,
    /// Longitudinal acceleration, m/s².
    pub acceleration: f64,
    /// rad/s
    pub yaw_rate: f64,
    /// Heading relative to the lane, rad.
    pub heading_to_lane: f64,
    /// Lane index, if on a lane.
    pub lane: Option<usize>,
    /// Bumper gap to the leader in the same lane (m) and the leader's speed.
    pub leader: Option<(f64, f64)>,
    /// Speed limit at the vehicle's position, m/s.
    pub speed_limit: f64,
}

/// The style frame of the vehicle at `index` in [`Simulation::vehicles`].
pub fn style_frame(sim: &Simulation, index: usize) -> StyleFrame {
    let v = &sim.vehicles()[index];
    let road = sim.road();
    StyleFrame {
        speed: v.motion.speed,
        acceleration: v.motion.acceleration,
        yaw_rate: v.motion.yaw_rate,
        heading_to_lane: v.motion.heading,
        lane: v.lane,
        leader: sim.leader(index).map(|l| (l.gap, sim.vehicles()[l.index as usize].motion.speed)),
        speed_limit: v.lane.map_or(road.default_speed_limit, |l| road.speed_limit(l, v.motion.s)),
    }
}

/// The style features. The first eight are the paper's; the rest are ours
/// (EXPERIMENTS.md measures which set recovers the styles best).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum StyleFeature {
    LongitudinalAccelerationMean,
    LongitudinalAccelerationVariance,
    /// Lateral acceleration is speed × yaw rate.
    LateralAccelerationMean,
    LateralAccelerationVariance,
    /// Over the frames that follow a leader (headway at most 10 s).
    TimeHeadwayMean,
    TimeHeadwayVariance,
    /// Mean |yaw rate|.
    HeadingRate,
    /// Mean |heading to lane × speed|.
    HeadingSpeed,
    /// Mean speed / speed limit.
    SpeedOverLimit,
    LaneChangesPerMinute,
    /// ln of the mean time headway over the frames of *steady* following
    /// ([`is_steady_following`]), where the gap a driver keeps shows its
    /// chosen time gap rather than the traffic's state.
    SteadyTimeHeadway,
    /// ln of the mean acceleration over the frames that speed up freely
    /// ([`is_free_acceleration`]), where a driver shows how hard it likes
    /// to accelerate.
    FreeAcceleration,
    /// ln of the mean desired time gap that the car-following model (IDM
    /// with textbook constants, [`implied_time_gap`]) implies from the
    /// frames that follow a leader: unlike the raw headway, corrected for
    /// the pull of the desired speed, the jam gap and closing.
    ImpliedTimeGap,
    /// ln of the mean maximum acceleration that IDM implies from the frames
    /// that speed up freely ([`implied_max_acceleration`]): the raw
    /// acceleration corrected for how near the limit the vehicle already is.
    ImpliedMaxAcceleration,
    /// ln of the mean speed / limit over the frames that cruise freely
    /// ([`is_free_cruising`]): the desired speed a driver keeps when nothing
    /// holds it back, as a share of the limit.
    FreeSpeedRatio,
    /// ln of the desired time gap, maximum acceleration and desired speed
    /// (as a share of the limit) of IDM calibrated to the moment's frames
    /// ([`crate::calibration`]); the time gap only where the moment follows
    /// a leader, the desired speed only where it drives free.
    CalibratedTimeGap,
    CalibratedMaxAcceleration,
    CalibratedSpeedFactor,
}

impl StyleFeature {
    pub const ALL: [StyleFeature; 18] = [
        Self::LongitudinalAccelerationMean,
        Self::LongitudinalAccelerationVariance,
        Self::LateralAccelerationMean,
        Self::LateralAccelerationVariance,
        Self::TimeHeadwayMean,
        Self::TimeHeadwayVariance,
        Self::HeadingRate,
        Self::HeadingSpeed,
        Self::SpeedOverLimit,
        Self::LaneChangesPerMinute,
        Self::SteadyTimeHeadway,
        Self::FreeAcceleration,
        Self::ImpliedTimeGap,
        Self::ImpliedMaxAcceleration,
        Self::FreeSpeedRatio,
        Self::CalibratedTimeGap,
        Self::CalibratedMaxAcceleration,
        Self::CalibratedSpeedFactor,
    ];
    /// The paper's feature set (seed 000 §3.1.2): the first eight.
    pub fn paper() -> &'static [StyleFeature] {
        &Self::ALL[..8]
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::LongitudinalAccelerationMean => "longitudinal_acceleration_mean",
            Self::LongitudinalAccelerationVariance => "longitudinal_acceleration_variance",
            Self::LateralAccelerationMean => "lateral_acceleration_mean",
            Self::LateralAccelerationVariance => "lateral_acceleration_variance",
            Self::TimeHeadwayMean => "time_headway_mean",
            Self::TimeHeadwayVariance => "time_headway_variance",
            Self::HeadingRate => "heading_rate",
            Self::HeadingSpeed => "heading_speed",
            Self::SpeedOverLimit => "speed_over_limit",
            Self::LaneChangesPerMinute => "lane_changes_per_minute",
            Self::SteadyTimeHeadway => "steady_time_headway",
            Self::FreeAcceleration => "free_acceleration",
            Self::ImpliedTimeGap => "implied_time_gap",
            Self::ImpliedMaxAcceleration => "implied_max_acceleration",
            Self::FreeSpeedRatio => "free_speed_ratio",
            Self::CalibratedTimeGap => "calibrated_time_gap",
            Self::CalibratedMaxAcceleration => "calibrated_max_acceleration",
            Self::CalibratedSpeedFactor => "calibrated_speed_factor",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == name)
    }

    /// Whether the feature needs a car-following calibration of the moment
    /// (a few hundred passes over its frames, not one).
    pub fn is_calibrated(self) -> bool {
        matches!(self, Self::CalibratedTimeGap | Self::CalibratedMaxAcceleration | Self::CalibratedSpeedFactor)
    }
}

/// Fewest frames of a window that must define a headway feature.
pub const MIN_DEFINING_FRAMES: usize = 5;
/// Steady following: slower than this share of the limit (near the
/// desired speed the gap widens with free-flow pull, not with style) …
const STEADY_MAX_SHARE_OF_LIMIT: f64 = 0.9;
/// … faster than this (m/s; at crawling speed the standstill gap dominates) …
const STEADY_MIN_SPEED: f64 = 5.0;
/// … within this headway (s) …
const STEADY_MAX_HEADWAY_S: f64 = 4.0;
/// … at nearly the leader's speed (m/s) …
const STEADY_MAX_CLOSING: f64 = 1.0;
/// … and hardly accelerating (m/s²).
const STEADY_MAX_ACCELERATION: f64 = 0.5;

/// Time headway gap / speed (s) of a frame that follows a leader.
fn headway(frame: &StyleFrame) -> Option<f64> {
    let (gap, _) = frame.leader?;
    let headway = gap / frame.speed;
    (gap >= 0.0 && frame.speed > 1.0 && headway <= FOLLOWING_MAX_HEADWAY_S).then_some(headway)
}

/// Whether the frame follows its leader in a steady state, where its
/// headway is the one its driver chooses.
pub fn is_steady_following(frame: &StyleFrame) -> bool {
    let Some((gap, leader_speed)) = frame.leader else { return false };
    frame.speed > STEADY_MIN_SPEED
        && frame.speed < STEADY_MAX_SHARE_OF_LIMIT * frame.speed_limit
        && gap / frame.speed <= STEADY_MAX_HEADWAY_S
        && (frame.speed - leader_speed).abs() < STEADY_MAX_CLOSING
        && frame.acceleration.abs() < STEADY_MAX_ACCELERATION
}

/// Free acceleration: speeding up (above this, m/s²) …
const FREE_MIN_ACCELERATION: f64 = 0.2;
/// … with no leader within this headway (s).
const FREE_MIN_HEADWAY_S: f64 = 4.0;

/// Whether the frame speeds up well below the limit with no leader close
/// ahead: the acceleration its driver chooses, not one the traffic imposes.
pub fn is_free_acceleration(frame: &StyleFrame) -> bool {
    let leader_close = frame.leader.is_some_and(|(gap, _)| gap < FREE_MIN_HEADWAY_S * frame.speed.max(1.0));
    !leader_close
        && frame.acceleration > FREE_MIN_ACCELERATION
        && frame.speed < STEADY_MAX_SHARE_OF_LIMIT * frame.speed_limit
}

/// Free cruising: no leader within this headway (s) …
const CRUISING_MIN_HEADWAY_S: f64 = 6.0;
/// … hardly accelerating (m/s²) …
const CRUISING_MAX_ACCELERATION: f64 = 0.1;
/// … and in a lane, not crawling (m/s).
const CRUISING_MIN_SPEED: f64 = 5.0;

/// Whether the frame cruises at a steady speed with no leader near: the
/// speed its driver wants.
pub fn is_free_cruising(frame: &StyleFrame) -> bool {
    let leader_near = frame.leader.is_some_and(|(gap, _)| gap < CRUISING_MIN_HEADWAY_S * frame.speed.max(1.0));
    !leader_near
        && frame.lane.is_some()
        && frame.speed > CRUISING_MIN_SPEED
        && frame.acceleration.abs() < CRUISING_MAX_ACCELERATION
}

/// IDM (Treiber, Hennecke & Helbing 2000) with its textbook constants: the
/// desired speed is the limit, jam gap s0, acceleration a and comfortable
/// deceleration b. Inverting a = a·(1 − (v/v0)⁴ − (s*/s)²) for the desired
/// gap s* = s0 + v·T + v·Δv / (2√(a·b)) gives the time gap T a frame shows.
const IDM_JAM_GAP: f64 = 2.0;
const IDM_ACCELERATION: f64 = 1.5;
const IDM_COMFORT_DECELERATION: f64 = 2.0;
/// Below this, (s*/s)² is too small for the inversion to be well-posed:
/// the gap matters little to the driver any more, and the unknown desired
/// speed (taken as the limit) dominates the estimate. 0.45 recovered the
/// styles best (EXPERIMENTS.md, "Driver classifier").
const IDM_MIN_INTERACTION: f64 = 0.45;
/// Largest closing speed (m/s) and |acceleration| (m/s²) of a frame whose
/// time gap is implied: far from equilibrium the constants' errors dominate.
const IMPLIED_MAX_CLOSING: f64 = 2.0;
const IMPLIED_MAX_ACCELERATION: f64 = 1.0;

/// The IDM time gap (s) that `frame` implies, if it follows a leader close
/// and near equilibrium.
pub fn implied_time_gap(frame: &StyleFrame) -> Option<f64> {
    let (gap, leader_speed) = frame.leader?;
    let v = frame.speed;
    let closing = v - leader_speed;
    if v < STEADY_MIN_SPEED
        || gap <= 0.0
        || gap / v > STEADY_MAX_HEADWAY_S
        || closing.abs() > IMPLIED_MAX_CLOSING
        || frame.acceleration.abs() > IMPLIED_MAX_ACCELERATION
    {
        return None;
    }
    let free = (v / frame.speed_limit.max(1.0)).powi(4);
    let interaction = 1.0 - free - frame.acceleration / IDM_ACCELERATION;
    if interaction < IDM_MIN_INTERACTION {
        return None;
    }
    let desired_gap = gap * interaction.sqrt();
    let dynamic = v * closing / (2.0 * (IDM_ACCELERATION * IDM_COMFORT_DECELERATION).sqrt());
    let time_gap = (desired_gap - IDM_JAM_GAP - dynamic) / v;
    (time_gap > 0.0).then_some(time_gap)
}

/// Below this share of the limit the free-road term 1 − (v/v0)⁴ is large
/// enough to divide by.
const IMPLIED_MAX_SHARE_OF_LIMIT: f64 = 0.8;

/// The IDM maximum acceleration (m/s²) a free-accelerating frame implies:
/// a / (1 − (v/v0)⁴), the desired speed taken as the limit.
pub fn implied_max_acceleration(frame: &StyleFrame) -> Option<f64> {
    let share = frame.speed / frame.speed_limit.max(1.0);
    (is_free_acceleration(frame) && share < IMPLIED_MAX_SHARE_OF_LIMIT)
        .then(|| frame.acceleration / (1.0 - share.powi(4)))
}

/// Mean and (population) variance; NaN for fewer than `min` values.
fn mean_variance(values: impl Iterator<Item = f64>, min: usize) -> (f64, f64) {
    let (mut n, mut sum, mut squares) = (0usize, 0.0, 0.0);
    for v in values {
        n += 1;
        sum += v;
        squares += v * v;
    }
    if n < min.max(1) {
        return (f64::NAN, f64::NAN);
    }
    let mean = sum / n as f64;
    (mean, (squares / n as f64 - mean * mean).max(0.0))
}

/// The features of the moment `window` (oldest frame first), in
/// [`StyleFeature::ALL`] order; NaN where the window does not define one.
/// The calibrated ones come from `calibration`, the caller's
/// [`crate::calibration::calibrate`] of this window (NaN without one: the
/// calibration costs a few hundred passes over the frames, so only callers
/// whose classifier uses it pay for it).
pub fn moment_features(
    window: &[StyleFrame],
    calibration: Option<&crate::calibration::Calibration>,
) -> [f64; StyleFeature::ALL.len()] {
    let n = window.len();
    if n == 0 {
        return [f64::NAN; StyleFeature::ALL.len()];
    }
    let mean = |f: &dyn Fn(&StyleFrame) -> f64| window.iter().map(f).sum::<f64>() / n as f64;
    let (acceleration_mean, acceleration_variance) = mean_variance(window.iter().map(|f| f.acceleration), 1);
    let (lateral_mean, lateral_variance) = mean_variance(window.iter().map(|f| f.speed * f.yaw_rate), 1);
    let (headway_mean, headway_variance) = mean_variance(window.iter().filter_map(headway), MIN_DEFINING_FRAMES);
    let steady = window.iter().filter(|f| is_steady_following(f)).filter_map(headway);
    let (steady_mean, _) = mean_variance(steady, MIN_DEFINING_FRAMES);
    let free = window.iter().filter(|f| is_free_acceleration(f)).map(|f| f.acceleration);
    let (free_mean, _) = mean_variance(free, MIN_DEFINING_FRAMES);
    let (time_gap_mean, _) = mean_variance(window.iter().filter_map(implied_time_gap), MIN_DEFINING_FRAMES);
    let (max_acceleration_mean, _) =
        mean_variance(window.iter().filter_map(implied_max_acceleration), MIN_DEFINING_FRAMES);
    let cruising = window.iter().filter(|f| is_free_cruising(f)).map(|f| f.speed / f.speed_limit.max(1.0));
    let (cruising_mean, _) = mean_variance(cruising, MIN_DEFINING_FRAMES);
    let lane_changes = window.windows(2).filter(|pair| pair[0].lane != pair[1].lane).count();
    let minutes = n as f64 * crate::traffic::DT / 60.0;
    let calibrated = |value: Option<f64>| value.map_or(f64::NAN, f64::ln);
    let calibrated_time_gap = calibrated(calibration.and_then(|c| c.determined_time_gap()));
    let calibrated_max_acceleration = calibrated(calibration.and_then(|c| c.determined_max_accel()));
    let calibrated_speed_factor = calibrated(calibration.and_then(|c| c.determined_speed_factor()));
    [
        acceleration_mean,
        acceleration_variance,
        lateral_mean,
        lateral_variance,
        headway_mean,
        headway_variance,
        mean(&|f| f.yaw_rate.abs()),
        mean(&|f| (f.heading_to_lane * f.speed).abs()),
        mean(&|f| f.speed / f.speed_limit.max(1.0)),
        lane_changes as f64 / minutes,
        steady_mean.ln(),
        free_mean.ln(),
        time_gap_mean.ln(),
        max_acceleration_mean.ln(),
        cruising_mean.ln(),
        calibrated_time_gap,
        calibrated_max_acceleration,
        calibrated_speed_factor,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn following(speed: f64, gap: f64, leader_speed: f64) -> StyleFrame {
        StyleFrame {
            speed,
            acceleration: 0.0,
            yaw_rate: 0.0,
            heading_to_lane: 0.0,
            lane: Some(1),
            leader: Some((gap, leader_speed)),
            speed_limit: 30.0,
        }
    }

    #[test]
    fn steady_following_gives_the_log_headway_and_free_driving_none() {
        let window = vec![following(20.0, 30.0, 20.0); 30];
        let f = moment_features(&window, None);
        let at = |feature: StyleFeature| f[StyleFeature::ALL.iter().position(|&x| x == feature).unwrap()];
        assert!((at(StyleFeature::SteadyTimeHeadway) - 1.5f64.ln()).abs() < 1e-12);
        assert!((at(StyleFeature::TimeHeadwayMean) - 1.5).abs() < 1e-12);
        assert_eq!(at(StyleFeature::TimeHeadwayVariance), 0.0);
        assert!((at(StyleFeature::SpeedOverLimit) - 2.0 / 3.0).abs() < 1e-12);
        // Closing fast on the leader is not steady; no leader defines no headway.
        let closing = vec![following(20.0, 30.0, 15.0); 30];
        assert!(moment_features(&closing, None)[10].is_nan());
        let free = vec![StyleFrame { leader: None, ..following(20.0, 0.0, 0.0) }; 30];
        let f = moment_features(&free, None);
        assert!(f[4].is_nan() && f[5].is_nan() && f[10].is_nan());
        assert!(f[..4].iter().all(|x| x.is_finite()));
    }

    #[test]
    fn idm_inversion_recovers_the_time_gap_and_maximum_acceleration_of_an_idm_driver() {
        // An IDM driver with the textbook constants but its own T and a_max.
        let idm = crate::driver::DriverParams {
            speed_factor: 1.0,
            time_gap: 1.2,
            min_gap: IDM_JAM_GAP,
            max_accel: 2.2,
            comfort_decel: IDM_COMFORT_DECELERATION,
            ..crate::driver::DriverParams::of_style(crate::driver::Style::Normal)
        };
        // In equilibrium behind a leader at 15 m/s (limit 30): a = 0.
        let gap = (IDM_JAM_GAP + 15.0 * 1.2) / (1.0 - 0.5f64.powi(4)).sqrt();
        assert!(idm.idm(15.0, 30.0, gap, 0.0).abs() < 1e-9);
        let frame = following(15.0, gap, 15.0);
        assert!((implied_time_gap(&frame).unwrap() - 1.2).abs() < 1e-9);
        // The raw headway overstates it by the pull of the desired speed and the jam gap.
        assert!(headway(&frame).unwrap() > 1.3);
        // Speeding up freely at 10 m/s: a_max (1 − (v/v0)⁴), for a_max 2.2.
        let free =
            StyleFrame { speed: 10.0, leader: None, acceleration: idm.idm(10.0, 30.0, f64::INFINITY, 0.0), ..frame };
        assert!((implied_max_acceleration(&free).unwrap() - 2.2).abs() < 1e-9);
        // Near the limit the inversion is ill-posed and refused.
        assert!(implied_max_acceleration(&StyleFrame { speed: 27.0, ..free }).is_none());
        assert!(implied_time_gap(&StyleFrame { speed: 29.5, leader: Some((100.0, 29.5)), ..frame }).is_none());
    }

    #[test]
    fn free_cruising_shows_the_desired_speed_as_a_share_of_the_limit() {
        // A driver cruising at 33 m/s on a 30 m/s road, nobody within 6 s.
        let cruising = StyleFrame { leader: Some((300.0, 33.0)), ..following(33.0, 300.0, 33.0) };
        assert!(is_free_cruising(&cruising));
        let f = moment_features(&vec![cruising; 10], None);
        let column = StyleFeature::ALL.iter().position(|&x| x == StyleFeature::FreeSpeedRatio).unwrap();
        assert!((f[column] - 1.1f64.ln()).abs() < 1e-9);
        // Held back by a leader 40 m ahead, or speeding up: not free cruising.
        assert!(!is_free_cruising(&following(20.0, 40.0, 20.0)));
        assert!(!is_free_cruising(&StyleFrame { acceleration: 0.5, ..cruising }));
    }

    #[test]
    fn accelerations_lane_changes_and_names() {
        let mut window: Vec<StyleFrame> = (0..30)
            .map(|k| StyleFrame { acceleration: if k % 2 == 0 { 1.0 } else { -1.0 }, ..following(10.0, 20.0, 10.0) })
            .collect();
        window[15].lane = Some(2);
        let f = moment_features(&window, None);
        assert!(f[0].abs() < 1e-12 && (f[1] - 1.0).abs() < 1e-12);
        // Two changes (onto lane 2 and back) in 3 s.
        assert!((f[9] - 40.0).abs() < 1e-9);
        for feature in StyleFeature::ALL {
            assert_eq!(StyleFeature::from_name(feature.name()), Some(feature));
        }
    }
}
