//! The distributional realism score, after the Waymo Open Sim Agents
//! Challenge's meta-metric (Montali et al., 2023): how likely the logged
//! behaviour of each controlled vehicle is under the distribution of K
//! simulated rollouts of the same scene, feature by feature, combined with
//! fixed weights. RMSE against one logged future punishes every plausible
//! deviation; this asks whether the log looks like one of the rollouts.
//!
//! # Features (per controlled vehicle, per step, from [`VehicleState`]s)
//!
//! - kinematic: speed (m/s), acceleration (m/s², the change of speed per
//!   step), yaw rate (rad/s, the change of world heading per step) and yaw
//!   acceleration (rad/s², the change of yaw rate);
//! - interactive: distance to the nearest other vehicle (m, between their
//!   footprints, each a capsule: the segment along its heading of length
//!   L − W, widened by W/2), time to collision with the vehicle ahead that
//!   overlaps it laterally (s, bumper gap over closing speed, [`TTC_CAP_S`]
//!   where none closes within it) and whether it collided in the episode;
//! - map: distance to the edge of the drivable area (m, from the footprint;
//!   negative once over it) and whether it left the road in the episode.
//!
//! # Likelihoods
//!
//! A time-series feature's K rollouts give one histogram per vehicle over
//! every step of every rollout (steps pooled, WOSAC's "independent
//! timesteps"), of fixed range and bins per feature ([`FEATURES`]), values
//! outside the range counted in the end bins, each bin holding its count
//! plus [`PSEUDO_COUNT`]. The logged series' likelihood is
//! `exp(mean over its steps of ln p(bin of the logged value))`. An episode
//! indicator's likelihood is that of the logged outcome under the share of
//! rollouts with it, smoothed alike (`(n + 0.1) / (K + 0.2)`). A feature's
//! likelihood is the mean over vehicles; the score is
//! `Σ_f w_f · L_f` with the weights of [`FEATURES`]: kinematic 0.2,
//! interactive 0.45, map 0.35 in all, WOSAC 2024's split among the three
//! groups. Each likelihood lies in (0, 1]; so does the score, whose best
//! value for a given scene depends on how varied the traffic is — read it
//! beside its ceiling (logged against held-out logged vehicles) and its
//! floors (constant velocity; the IDM + MOBIL drivers).

use crate::road::Road;
use crate::vehicle::Motion;

/// One vehicle at one step: the road frame and world pose, speed and size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleState {
    pub s: f64,
    pub d: f64,
    pub x: f64,
    pub y: f64,
    /// World heading, rad.
    pub heading: f64,
    pub speed: f64,
    pub length: f64,
    pub width: f64,
}

impl VehicleState {
    /// A vehicle of `length` × `width` in `motion` on `road`.
    pub fn of(road: &Road, motion: &Motion, length: f64, width: f64) -> Self {
        let (x, y) = road.reference.to_world(motion.s, motion.d);
        let heading = road.reference.pose_at(motion.s).heading + motion.heading;
        Self { s: motion.s, d: motion.d, x, y, heading, speed: motion.speed, length, width }
    }
}

/// Time to collision reported where nothing ahead closes within it, s.
pub const TTC_CAP_S: f64 = 5.0;
/// Added to every histogram bin and outcome count.
pub const PSEUDO_COUNT: f64 = 0.1;

/// The features of the score, in [`Score::likelihoods`] order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Feature {
    Speed,
    Acceleration,
    YawRate,
    YawAcceleration,
    NearestDistance,
    TimeToCollision,
    Collision,
    RoadEdgeDistance,
    OffRoad,
}

/// The group a feature's weight counts to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Group {
    Kinematic,
    Interactive,
    Map,
}

/// A feature's histogram (range and bins; none for an episode indicator),
/// group and weight.
pub struct FeatureSpec {
    pub feature: Feature,
    pub name: &'static str,
    pub group: Group,
    pub weight: f64,
    pub histogram: Option<(f64, f64, usize)>,
}

/// Every feature with its histogram and weight (the weights sum to 1).
pub const FEATURES: [FeatureSpec; 9] = [
    spec(Feature::Speed, "speed", Group::Kinematic, 0.05, Some((0.0, 40.0, 20))),
    spec(Feature::Acceleration, "acceleration", Group::Kinematic, 0.05, Some((-8.0, 8.0, 16))),
    spec(Feature::YawRate, "yaw_rate", Group::Kinematic, 0.05, Some((-0.5, 0.5, 20))),
    spec(Feature::YawAcceleration, "yaw_acceleration", Group::Kinematic, 0.05, Some((-2.0, 2.0, 20))),
    spec(Feature::NearestDistance, "nearest_distance", Group::Interactive, 0.10, Some((0.0, 40.0, 20))),
    spec(Feature::TimeToCollision, "time_to_collision", Group::Interactive, 0.10, Some((0.0, TTC_CAP_S, 10))),
    spec(Feature::Collision, "collision", Group::Interactive, 0.25, None),
    spec(Feature::RoadEdgeDistance, "road_edge_distance", Group::Map, 0.10, Some((-2.0, 8.0, 20))),
    spec(Feature::OffRoad, "off_road", Group::Map, 0.25, None),
];

const fn spec(
    feature: Feature,
    name: &'static str,
    group: Group,
    weight: f64,
    histogram: Option<(f64, f64, usize)>,
) -> FeatureSpec {
    FeatureSpec { feature, name, group, weight, histogram }
}

/// Time-series features, in [`FEATURES`] order.
const SERIES: usize = 7;

/// One vehicle's features over one episode (logged or simulated).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Track {
    /// Per time-series feature, its values by step (acceleration and yaw
    /// rate from the second step, yaw acceleration from the third).
    pub series: [Vec<f64>; SERIES],
    pub collided: bool,
    pub off_road: bool,
}

/// The features of the vehicle at index `me` of each step in `steps`
/// (one entry per step: that step's vehicles and its index among them),
/// `dt` s apart, on `road`.
pub fn track<'a>(
    road: &Road,
    steps: impl IntoIterator<Item = (&'a [VehicleState], usize)>,
    dt: f64,
    collided: bool,
    off_road: bool,
) -> Track {
    let mut track = Track { collided, off_road, ..Default::default() };
    let mut previous: Option<(f64, f64)> = None; // speed, heading
    let mut previous_yaw_rate = None;
    for (vehicles, me) in steps {
        let v = &vehicles[me];
        let [speed, acceleration, yaw_rate, yaw_acceleration, nearest, ttc, edge] = &mut track.series;
        speed.push(v.speed);
        if let Some((last_speed, last_heading)) = previous {
            acceleration.push((v.speed - last_speed) / dt);
            let rate = wrap(v.heading - last_heading) / dt;
            yaw_rate.push(rate);
            if let Some(last_rate) = previous_yaw_rate {
                yaw_acceleration.push((rate - last_rate) / dt);
            }
            previous_yaw_rate = Some(rate);
        }
        previous = Some((v.speed, v.heading));
        let others = vehicles.iter().enumerate().filter(|&(k, _)| k != me).map(|(_, o)| o);
        nearest.push(others.clone().map(|o| footprint_distance(v, o)).fold(f64::INFINITY, f64::min).min(1e3));
        ttc.push(others.filter_map(|o| time_to_collision(v, o)).fold(TTC_CAP_S, f64::min));
        let half = 0.5 * v.width;
        edge.push(road.drivable_interval(v.s, v.d).map_or(-half, |(right, left)| (v.d - right).min(left - v.d) - half));
    }
    track
}

/// An angle in (−π, π].
fn wrap(angle: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let a = angle.rem_euclid(tau);
    if a > std::f64::consts::PI { a - tau } else { a }
}

/// The distance between two footprints (0 where they touch), each the
/// capsule around its centre line.
fn footprint_distance(a: &VehicleState, b: &VehicleState) -> f64 {
    let segment = |v: &VehicleState| {
        let half = 0.5 * (v.length - v.width).max(0.0);
        let (dx, dy) = (half * v.heading.cos(), half * v.heading.sin());
        ([v.x - dx, v.y - dy], [v.x + dx, v.y + dy])
    };
    let (p, q) = (segment(a), segment(b));
    (segment_distance(p, q) - 0.5 * (a.width + b.width)).max(0.0)
}

/// The shortest distance between two segments in the plane.
fn segment_distance((a0, a1): ([f64; 2], [f64; 2]), (b0, b1): ([f64; 2], [f64; 2])) -> f64 {
    let point_to_segment = |p: [f64; 2], s0: [f64; 2], s1: [f64; 2]| {
        let (ux, uy) = (s1[0] - s0[0], s1[1] - s0[1]);
        let length2 = ux * ux + uy * uy;
        let t =
            if length2 > 0.0 { (((p[0] - s0[0]) * ux + (p[1] - s0[1]) * uy) / length2).clamp(0.0, 1.0) } else { 0.0 };
        ((p[0] - s0[0] - t * ux).powi(2) + (p[1] - s0[1] - t * uy).powi(2)).sqrt()
    };
    let cross = |o: [f64; 2], p: [f64; 2], q: [f64; 2]| (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0]);
    // Properly crossing segments touch.
    let (d1, d2) = (cross(b0, b1, a0), cross(b0, b1, a1));
    let (d3, d4) = (cross(a0, a1, b0), cross(a0, a1, b1));
    if d1 * d2 < 0.0 && d3 * d4 < 0.0 {
        return 0.0;
    }
    [
        point_to_segment(a0, b0, b1),
        point_to_segment(a1, b0, b1),
        point_to_segment(b0, a0, a1),
        point_to_segment(b1, a0, a1),
    ]
    .into_iter()
    .fold(f64::INFINITY, f64::min)
}

/// Time until `me` reaches `other` where `other` is ahead along the road,
/// overlaps it laterally and is slower; None otherwise.
fn time_to_collision(me: &VehicleState, other: &VehicleState) -> Option<f64> {
    let overlapping = (other.d - me.d).abs() < 0.5 * (other.width + me.width);
    let gap = other.s - me.s - 0.5 * (other.length + me.length);
    let closing = me.speed - other.speed;
    (overlapping && other.s > me.s && closing > 0.0).then(|| (gap.max(0.0) / closing).min(TTC_CAP_S))
}

/// Each feature's likelihood (in [`FEATURES`] order), the group sums of
/// their weighted likelihoods over the group's weight, and the score.
#[derive(Clone, Debug, PartialEq)]
pub struct Score {
    pub likelihoods: [f64; 9],
    pub kinematic: f64,
    pub interactive: f64,
    pub map: f64,
    pub meta: f64,
    /// Vehicles scored.
    pub vehicles: usize,
}

/// Scores each logged track against its rollouts (`simulated[i]` holds
/// vehicle i's K rollouts). None without a vehicle that has a logged step
/// and at least one rollout.
pub fn score(logged: &[Track], simulated: &[Vec<Track>]) -> Option<Score> {
    let mut sums = [0.0; 9];
    let mut counts = [0usize; 9];
    for (log, rollouts) in logged.iter().zip(simulated) {
        if rollouts.is_empty() {
            continue;
        }
        let mut series = 0;
        for (f, spec) in FEATURES.iter().enumerate() {
            let likelihood = match spec.histogram {
                Some((low, high, bins)) => {
                    let k = series;
                    series += 1;
                    series_likelihood(
                        &log.series[k],
                        rollouts.iter().map(|r| r.series[k].as_slice()),
                        (low, high, bins),
                    )
                }
                None => {
                    let outcome = |t: &Track| if spec.feature == Feature::Collision { t.collided } else { t.off_road };
                    let with = rollouts.iter().filter(|r| outcome(r)).count() as f64;
                    let p = (with + PSEUDO_COUNT) / (rollouts.len() as f64 + 2.0 * PSEUDO_COUNT);
                    Some(if outcome(log) { p } else { 1.0 - p })
                }
            };
            if let Some(l) = likelihood {
                sums[f] += l;
                counts[f] += 1;
            }
        }
    }
    if counts.iter().all(|&n| n == 0) {
        return None;
    }
    let likelihoods: [f64; 9] =
        std::array::from_fn(|f| if counts[f] > 0 { sums[f] / counts[f] as f64 } else { f64::NAN });
    let group = |g: Group| {
        let (mut weighted, mut weight) = (0.0, 0.0);
        for (f, spec) in FEATURES.iter().enumerate().filter(|(f, s)| s.group == g && counts[*f] > 0) {
            weighted += spec.weight * likelihoods[f];
            weight += spec.weight;
        }
        if weight > 0.0 { weighted / weight } else { f64::NAN }
    };
    let meta = FEATURES.iter().zip(&likelihoods).filter(|(_, l)| l.is_finite()).map(|(s, l)| s.weight * l).sum();
    let vehicles = logged.len().min(simulated.len());
    Some(Score {
        likelihoods,
        kinematic: group(Group::Kinematic),
        interactive: group(Group::Interactive),
        map: group(Group::Map),
        meta,
        vehicles,
    })
}

/// `exp(mean ln p(logged value))` under the histogram of every rollout
/// value; None if the logged series or every rollout is empty.
fn series_likelihood<'a>(
    logged: &[f64],
    rollouts: impl Iterator<Item = &'a [f64]>,
    (low, high, bins): (f64, f64, usize),
) -> Option<f64> {
    let bin = |v: f64| (((v - low) / (high - low) * bins as f64).floor().max(0.0) as usize).min(bins - 1);
    let mut counts = vec![PSEUDO_COUNT; bins];
    let mut total = PSEUDO_COUNT * bins as f64;
    let mut any = false;
    for value in rollouts.flatten().filter(|v| v.is_finite()) {
        counts[bin(*value)] += 1.0;
        total += 1.0;
        any = true;
    }
    let logged: Vec<f64> = logged.iter().copied().filter(|v| v.is_finite()).collect();
    if !any || logged.is_empty() {
        return None;
    }
    let mean_log = logged.iter().map(|&v| (counts[bin(v)] / total).ln()).sum::<f64>() / logged.len() as f64;
    Some(mean_log.exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn road() -> Road {
        crate::scenario::Scenario::load("merge").unwrap().road
    }

    /// A vehicle at s along the first straight of `merge`'s reference line, lane centre `d`.
    fn at(road: &Road, s: f64, d: f64, speed: f64) -> VehicleState {
        let motion = Motion { s, d, heading: 0.0, speed, acceleration: 0.0, yaw_rate: 0.0 };
        VehicleState::of(road, &motion, 4.5, 1.8)
    }

    #[test]
    fn the_weights_split_as_wosacs_groups_and_sum_to_one() {
        let total: f64 = FEATURES.iter().map(|f| f.weight).sum();
        assert!((total - 1.0).abs() < 1e-12);
        let of = |g| FEATURES.iter().filter(|f| f.group == g).map(|f| f.weight).sum::<f64>();
        assert!((of(Group::Kinematic) - 0.2).abs() < 1e-12);
        assert!((of(Group::Interactive) - 0.45).abs() < 1e-12);
        assert!((of(Group::Map) - 0.35).abs() < 1e-12);
        assert_eq!(FEATURES.iter().filter(|f| f.histogram.is_some()).count(), SERIES);
    }

    #[test]
    fn footprints_touch_when_boxes_would_and_side_by_side_lanes_do_not() {
        let road = road();
        let lane = road.lanes.iter().find(|l| l.exists_at(500.0)).unwrap().center;
        let a = at(&road, 500.0, lane, 20.0);
        let behind = at(&road, 490.0, lane, 25.0);
        // 10 m between centres, 4.5 m long: 5.5 m bumper to bumper.
        assert!((footprint_distance(&a, &behind) - 5.5).abs() < 1e-6, "{}", footprint_distance(&a, &behind));
        let beside = at(&road, 500.0, lane + 3.5, 20.0);
        assert!((footprint_distance(&a, &beside) - 1.7).abs() < 1e-6, "3.5 m apart, 1.8 m wide");
        assert_eq!(footprint_distance(&a, &at(&road, 502.0, lane + 0.5, 20.0)), 0.0);
        // The one behind closes at 5 m/s over 5.5 m; the one ahead, slower, is not behind a.
        assert!((time_to_collision(&behind, &a).unwrap() - 1.1).abs() < 1e-9);
        assert_eq!(time_to_collision(&a, &behind), None);
        assert_eq!(time_to_collision(&behind, &beside), None, "no lateral overlap");
    }

    /// A vehicle driving along a lane at `speed` for `steps` steps, with another ahead.
    fn drive(road: &Road, speed: f64, steps: usize) -> Track {
        let lane = road.lanes.iter().find(|l| l.exists_at(500.0)).unwrap().center;
        let scenes: Vec<Vec<VehicleState>> = (0..steps)
            .map(|k| {
                let s = 400.0 + speed * 0.1 * k as f64;
                vec![at(road, s, lane, speed), at(road, 430.0 + 20.0 * 0.1 * k as f64, lane, 20.0)]
            })
            .collect();
        track(road, scenes.iter().map(|v| (v.as_slice(), 0)), 0.1, false, false)
    }

    #[test]
    fn a_track_holds_its_kinematics_and_its_surroundings() {
        let road = road();
        let t = drive(&road, 25.0, 20);
        let [speed, acceleration, yaw_rate, yaw_acceleration, nearest, ttc, edge] = &t.series;
        assert_eq!((speed.len(), acceleration.len(), yaw_rate.len(), yaw_acceleration.len()), (20, 19, 19, 18));
        assert!(speed.iter().all(|&v| v == 25.0) && acceleration.iter().all(|a| a.abs() < 1e-9));
        assert!(yaw_rate.iter().all(|r| r.abs() < 1e-6), "a straight reference line: {yaw_rate:?}");
        // 30 m ahead at the start, closing at 5 m/s: 25.5 m bumper to bumper, TTC capped at 5 s.
        assert!((nearest[0] - 25.5).abs() < 1e-6 && ttc[0] == TTC_CAP_S);
        assert!(ttc[19] < TTC_CAP_S, "closer at the end: {}", ttc[19]);
        assert!(edge.iter().all(|&e| e > 0.0), "inside the road: {edge:?}");
    }

    #[test]
    fn the_log_scores_best_under_rollouts_like_it_and_worse_under_others() {
        let road = road();
        let log = drive(&road, 25.0, 50);
        let like = vec![drive(&road, 25.0, 50), drive(&road, 24.0, 50)];
        let unlike = vec![drive(&road, 10.0, 50), drive(&road, 12.0, 50)];
        let good = score(std::slice::from_ref(&log), &[like]).unwrap();
        let bad = score(std::slice::from_ref(&log), &[unlike]).unwrap();
        assert!(good.meta > bad.meta, "{good:?} against {bad:?}");
        assert!(good.likelihoods[0] > 0.5 && bad.likelihoods[0] < 0.05, "speed: {good:?} {bad:?}");
        assert!(good.meta <= 1.0 && bad.meta > 0.0);
        // Rollouts that all crash make a log without a crash unlikely on that feature.
        let crashing: Vec<Track> = (0..4).map(|_| Track { collided: true, ..drive(&road, 25.0, 50) }).collect();
        let crashed = score(std::slice::from_ref(&log), &[crashing]).unwrap();
        let collision = FEATURES.iter().position(|f| f.feature == Feature::Collision).unwrap();
        assert!((crashed.likelihoods[collision] - 0.1 / 4.2).abs() < 1e-12);
        assert!((good.likelihoods[collision] - 2.1 / 2.2).abs() < 1e-12);
        assert_eq!(score(&[log], &[Vec::new()]), None);
    }

    #[test]
    fn angles_wrap_to_a_half_turn() {
        assert!((wrap(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap(-0.1) + 0.1).abs() < 1e-12);
        assert!((wrap(std::f64::consts::TAU + 0.2) - 0.2).abs() < 1e-12);
    }
}
