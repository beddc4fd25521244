//! DSD, small-sample driving data synthesis (seed 000 §3.1.3, design §4):
//! more samples of the rare behaviours a data set holds few of.
//!
//! For every rare event ([`rare`]) a window of the scene around it is
//! synthesized again, several times:
//!
//! - **longitudinal**: the sample vehicle's speed, acceleration and heading
//!   at the window's start are perturbed within bounds and what follows is
//!   re-simulated ([`resimulate`]) toward the recorded manoeuvre; the rest of
//!   the scene is replayed as recorded;
//! - **lateral**: the sample vehicle's track is kept and the vehicles around
//!   it (within `neighbour_range` at the start) are moved along their lanes
//!   and re-simulated from other speeds, changing the gaps and speeds the
//!   sample vehicle sees.
//!
//! A candidate is kept only if it is valid: every re-simulated track
//! kinematically feasible (actions re-derived by `sim::kinematics::derive`
//! within the action bounds and `max_jerk`), on the road, colliding with
//! nothing, and of the same type (the same lanes in the same order; an
//! overtaking still passes the vehicle it overtook; a red-light run still
//! crosses on red; a hard braking still brakes that hard). Rejections are
//! counted by reason in the [`SynthesisReport`].
//!
//! The output is a data set whose frames are the kept windows one after
//! another (at their recorded times, so signals show what they showed),
//! every vehicle under a fresh id; the sample vehicles are marked with how
//! they were made, the rest are scene context, which expert samples skip.

mod rare;
mod report;
mod resimulate;
mod tracks;

pub use rare::RareClass;
pub use report::{ClassReport, SynthesisReport};

use crate::DatasetError;
use crate::read::Dataset;
use crate::samples::{FrameVehicle, frame_on_scene};
use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::kinematics::{self, DEFAULT_SMOOTHING_PASSES};
use cusgail_sim::rng::Rng;
use cusgail_sim::road::{Road, SignalState};
use cusgail_sim::scenario::Scenario;
use cusgail_sim::traffic::Simulation;
use cusgail_sim::vehicle::{MAX_ACCELERATION, MAX_DECELERATION, MAX_YAW_RATE, Motion, OrientedBox};
use rare::{RareEvent, Thresholds};
use report::{Rejection, Tally};
use resimulate::{Perturbation, Recovery, resimulate};
use std::collections::{BTreeMap, HashMap};
use tracks::{Row, Tracks};

/// The synthesis settings (`cusgail data synthesize --config`, top-level
/// keys of a TOML file); every key has a default.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SynthesisConfig {
    /// Seeds the perturbations: the same seed and data give the same file.
    pub seed: u64,
    /// The rare classes to synthesize.
    pub classes: Vec<RareClass>,
    /// Longitudinal candidates per rare event.
    pub longitudinal_per_event: u32,
    /// Lateral candidates per rare event.
    pub lateral_per_event: u32,
    /// Bound of the sample vehicle's speed change, m/s (uniform in ±).
    pub speed_perturbation: f64,
    /// Bound of its acceleration change, m/s².
    pub acceleration_perturbation: f64,
    /// Bound of its heading change, rad.
    pub heading_perturbation: f64,
    /// Vehicles within this distance along the road of the sample vehicle
    /// at the window's start are its neighbours (lateral synthesis), m.
    pub neighbour_range: f64,
    /// Bound of a neighbour's move along its lane, m.
    pub neighbour_shift: f64,
    /// Bound of a neighbour's speed change, m/s.
    pub neighbour_speed_perturbation: f64,
    /// Time constant of a re-simulated vehicle's return to the recorded
    /// speed, s.
    pub recovery_time: f64,
    /// Time constant of its return to the recorded lateral path, s.
    pub lateral_recovery_time: f64,
    /// The window starts this long before the event, s.
    pub window_before: f64,
    /// and ends this long after it, s,
    pub window_after: f64,
    /// but lasts at most this long, s.
    pub max_window: f64,
    /// Lane changes at most this far apart are continuous, s.
    pub continuous_lane_change: f64,
    /// Braking at least this hard (m/s²) toward a leader slower than
    /// `queue_speed` (m/s) is hard braking into a queue.
    pub hard_brake: f64,
    pub queue_speed: f64,
    /// Largest feasible jerk of a re-simulated track, m/s³.
    pub max_jerk: f64,
}

impl Default for SynthesisConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            classes: RareClass::ALL.to_vec(),
            longitudinal_per_event: 8,
            lateral_per_event: 8,
            speed_perturbation: 2.0,
            acceleration_perturbation: 1.0,
            heading_perturbation: 0.03,
            neighbour_range: 60.0,
            neighbour_shift: 8.0,
            neighbour_speed_perturbation: 2.0,
            recovery_time: 3.0,
            lateral_recovery_time: 1.0,
            window_before: 2.0,
            window_after: 2.0,
            max_window: 20.0,
            continuous_lane_change: 8.0,
            hard_brake: 3.0,
            queue_speed: 2.0,
            max_jerk: 20.0,
        }
    }
}

impl SynthesisConfig {
    /// Parses and validates a config file's text; errors name `origin` and the key.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, String> {
        let config: Self = toml::from_str(text).map_err(|e| format!("{origin}: {e}"))?;
        config.validate().map_err(|e| format!("{origin}: {e}"))?;
        Ok(config)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the config serialises")
    }

    /// Checks every key's range; the error names the key (`dsd.<key>`).
    pub fn validate(&self) -> Result<(), String> {
        let in_range = |key: &str, value: f64, lo: f64, hi: f64, unit: &str| {
            if value.is_finite() && (lo..=hi).contains(&value) {
                Ok(())
            } else {
                Err(format!("dsd.{key} must be in [{lo}, {hi}] {unit} (got {value})"))
            }
        };
        if self.classes.is_empty() {
            return Err("dsd.classes must name at least one rare class".into());
        }
        for (key, count) in
            [("longitudinal_per_event", self.longitudinal_per_event), ("lateral_per_event", self.lateral_per_event)]
        {
            if count > 1000 {
                return Err(format!("dsd.{key} must be at most 1000 (got {count})"));
            }
        }
        if self.longitudinal_per_event + self.lateral_per_event == 0 {
            return Err("dsd.longitudinal_per_event and dsd.lateral_per_event are both 0: nothing to synthesize".into());
        }
        in_range("speed_perturbation", self.speed_perturbation, 0.0, 10.0, "m/s")?;
        in_range("acceleration_perturbation", self.acceleration_perturbation, 0.0, 4.0, "m/s²")?;
        in_range("heading_perturbation", self.heading_perturbation, 0.0, 0.3, "rad")?;
        in_range("neighbour_range", self.neighbour_range, 0.0, 300.0, "m")?;
        in_range("neighbour_shift", self.neighbour_shift, 0.0, 50.0, "m")?;
        in_range("neighbour_speed_perturbation", self.neighbour_speed_perturbation, 0.0, 10.0, "m/s")?;
        in_range("recovery_time", self.recovery_time, 0.2, 60.0, "s")?;
        in_range("lateral_recovery_time", self.lateral_recovery_time, 0.2, 60.0, "s")?;
        in_range("window_before", self.window_before, 0.0, 30.0, "s")?;
        in_range("window_after", self.window_after, 0.0, 30.0, "s")?;
        in_range("max_window", self.max_window, 1.0, 120.0, "s")?;
        in_range("continuous_lane_change", self.continuous_lane_change, 0.5, 60.0, "s")?;
        in_range("hard_brake", self.hard_brake, 0.5, MAX_DECELERATION, "m/s²")?;
        in_range("queue_speed", self.queue_speed, 0.0, 10.0, "m/s")?;
        in_range("max_jerk", self.max_jerk, 1.0, 1000.0, "m/s³")?;
        Ok(())
    }
}

/// A synthesized data set and its report.
#[derive(Debug)]
pub struct Synthesized {
    pub dataset: Dataset,
    pub report: SynthesisReport,
}

/// One candidate: the window's frames and the re-simulated tracks (by
/// source id, one row per window frame the vehicle is in).
struct Candidate {
    frames: std::ops::RangeInclusive<usize>,
    replaced: BTreeMap<u32, Vec<Row>>,
}

impl Candidate {
    /// The row of `id` in frame `f` as the candidate has it, if it replaced it.
    fn replaced_row(&self, id: u32, f: usize) -> Option<Row> {
        let rows = self.replaced.get(&id)?;
        let first = rows.first()?.frame;
        rows.get(f.checked_sub(first)?).copied()
    }

    /// Vehicle `k` of frame `f` of `data` in the candidate's scene.
    fn row(&self, data: &Dataset, f: usize, k: usize) -> Row {
        let frame = &data.frames[f];
        self.replaced_row(frame.vehicle_id[k], f).unwrap_or_else(|| Row::of(frame, f, k))
    }
}

/// What every candidate is made from and checked against.
struct Source<'a> {
    road: &'a Road,
    data: &'a Dataset,
    tracks: Tracks,
    labels: HashMap<u32, &'a pb::VehicleInfo>,
    config: &'a SynthesisConfig,
    dt: f64,
}

/// How far from the sample vehicle (m, in the plane) a synthesized scene
/// keeps the traffic around it: twice the observation's sensing range, so
/// every vehicle the sample can observe (within `SENSING_RANGE_M` along the
/// road) is there, and for frames before it comes into range too. The rest
/// of the road would only fill the file (ten times over on `merge`).
const CONTEXT_RADIUS_M: f64 = 2.0 * cusgail_sim::observation::SENSING_RANGE_M;

/// Synthesizes rare samples of `data` (read from `origin`, named in errors).
pub fn synthesize(data: &Dataset, origin: &str, config: &SynthesisConfig) -> Result<Synthesized, DatasetError> {
    synthesize_within(data, origin, config, CONTEXT_RADIUS_M)
}

/// [`synthesize`], keeping the traffic within `context_radius` m of the sample.
fn synthesize_within(
    data: &Dataset,
    origin: &str,
    config: &SynthesisConfig,
    context_radius: f64,
) -> Result<Synthesized, DatasetError> {
    let bad = |message: String| DatasetError::Format { path: origin.to_string(), message };
    config.validate().map_err(bad)?;
    if data.info.synthesis.is_some() {
        return Err(bad("is itself a synthesized data set; synthesize from recorded data".into()));
    }
    let scenario = Scenario::from_toml(&data.info.scenario_toml, &format!("embedded in {origin}"))
        .map_err(|e| bad(e.to_string()))?;
    let dt = data.info.dt;
    let source = Source {
        road: &scenario.road,
        data,
        tracks: Tracks::of(&data.frames),
        labels: data.vehicles.iter().map(|v| (v.id, v)).collect(),
        config,
        dt,
    };
    let thresholds = Thresholds {
        continuous_lane_change_s: config.continuous_lane_change,
        hard_brake: config.hard_brake,
        queue_speed: config.queue_speed,
    };
    let events = rare::find_events(&source.tracks, &config.classes, &thresholds, dt);
    let mut out = Output::new(&scenario, data, context_radius);
    let mut tally = Tally::new(&config.classes, &source.tracks, &events);
    let mut rng = Rng::new(config.seed);
    let frames_of = |seconds: f64| (seconds / dt).round() as usize;
    // An event longer than a window is synthesized piece by piece.
    let (before, after) = (frames_of(config.window_before), frames_of(config.window_after));
    let piece = frames_of(config.max_window).saturating_sub(before + after).max(1);
    let pieces = events.iter().flat_map(|e| {
        (e.first..=e.last).step_by(piece).map(move |first| RareEvent {
            first,
            last: (first + piece - 1).min(e.last),
            ..*e
        })
    });
    for event in pieces {
        let event = &event;
        let rows = source.tracks.get(event.vehicle).expect("events come from tracks");
        let start = event.first.saturating_sub(before);
        let end = (event.last + after).min(rows.len() - 1);
        if end == start {
            continue;
        }
        let window = &rows[start..=end];
        let span = (event.first - start)..=(event.last - start);
        let kinds = std::iter::repeat_n(pb::SynthesisKind::Longitudinal, config.longitudinal_per_event as usize)
            .chain(std::iter::repeat_n(pb::SynthesisKind::Lateral, config.lateral_per_event as usize));
        for kind in kinds {
            let candidate = match kind {
                pb::SynthesisKind::Longitudinal => source.longitudinal(event, window, &mut rng),
                _ => source.lateral(event, window, &mut rng),
            };
            match source.check(event, window, span.clone(), &candidate) {
                Ok(()) => {
                    let sample = out.window(&source, &candidate, event, kind);
                    tally.kept(event.class, &sample[span.clone()]);
                }
                Err(reason) => tally.rejected(event.class, reason),
            }
        }
    }
    let dataset = out.finish(data, config);
    Ok(Synthesized { dataset, report: tally.report() })
}

/// How a synthesized data set names the recorded one it came from
/// (`Synthesis.source`): its scenario and seed.
pub fn source_of(info: &pb::DatasetInfo) -> String {
    format!("{} (seed {})", info.scenario_name, info.seed)
}

/// A symmetric draw in ±`bound`.
fn draw(rng: &mut Rng, bound: f64) -> f64 {
    (2.0 * rng.uniform() - 1.0) * bound
}

impl Source<'_> {
    fn recovery(&self) -> Recovery {
        Recovery { speed_s: self.config.recovery_time, lateral_s: self.config.lateral_recovery_time }
    }

    fn longitudinal(&self, event: &RareEvent, window: &[Row], rng: &mut Rng) -> Candidate {
        let perturbation = Perturbation {
            speed: draw(rng, self.config.speed_perturbation),
            acceleration: draw(rng, self.config.acceleration_perturbation),
            heading: draw(rng, self.config.heading_perturbation),
            s: 0.0,
        };
        let motions = resimulate(self.road, window, perturbation, self.recovery(), self.dt);
        let frames = window[0].frame..=window[window.len() - 1].frame;
        Candidate { frames, replaced: BTreeMap::from([(event.vehicle, self.rows_of(window, &motions))]) }
    }

    fn lateral(&self, event: &RareEvent, window: &[Row], rng: &mut Rng) -> Candidate {
        let frames = window[0].frame..=window[window.len() - 1].frame;
        let first = &self.data.frames[*frames.start()];
        let mut replaced = BTreeMap::new();
        for (k, &id) in first.vehicle_id.iter().enumerate() {
            if id == event.vehicle || (first.s[k] - window[0].s).abs() > self.config.neighbour_range {
                continue;
            }
            let rows = self.tracks.get(id).expect("every recorded vehicle has a track");
            let inside: Vec<Row> = rows.iter().filter(|r| frames.contains(&r.frame)).copied().collect();
            let perturbation = Perturbation {
                speed: draw(rng, self.config.neighbour_speed_perturbation),
                s: draw(rng, self.config.neighbour_shift),
                ..Perturbation::default()
            };
            let motions = resimulate(self.road, &inside, perturbation, self.recovery(), self.dt);
            replaced.insert(id, self.rows_of(&inside, &motions));
        }
        Candidate { frames, replaced }
    }

    /// Rows of a re-simulated track: positions from `motions`, actions
    /// derived from those positions as for any track, labels kept from
    /// `recorded`.
    fn rows_of(&self, recorded: &[Row], motions: &[Motion]) -> Vec<Row> {
        let road = self.road;
        let xy: Vec<[f64; 2]> = motions.iter().map(|m| road.reference.to_world(m.s, m.d).into()).collect();
        let derived = kinematics::derive(&xy, self.dt, DEFAULT_SMOOTHING_PASSES);
        recorded
            .iter()
            .zip(motions)
            .enumerate()
            .map(|(k, (r, m))| Row {
                s: m.s,
                d: m.d,
                x: xy[k][0],
                y: xy[k][1],
                heading: road.reference.pose_at(m.s).heading + m.heading,
                heading_to_lane: m.heading,
                speed: m.speed,
                acceleration: derived.acceleration[k],
                yaw_rate: derived.yaw_rate[k],
                lane: road.lane_at(m.s, m.d).map_or(-1, |l| l as i32),
                leader: 0,
                gap: 0.0,
                leader_speed: None,
                ..*r
            })
            .collect()
    }

    /// Why a candidate is not kept, or Ok to keep it. `span` is the event's
    /// rows within `window`, the sample vehicle's recorded rows.
    fn check(
        &self,
        event: &RareEvent,
        window: &[Row],
        span: std::ops::RangeInclusive<usize>,
        candidate: &Candidate,
    ) -> Result<(), Rejection> {
        let (road, config, dt) = (self.road, self.config, self.dt);
        let size = |id: &u32| self.labels.get(id).map_or((4.5, 1.8), |l| (l.length as f64, l.width as f64));
        let footprint = |row: &Row, (length, width): (f64, f64)| OrientedBox {
            s: row.s,
            d: row.d,
            heading: row.heading_to_lane,
            half_length: 0.5 * length,
            half_width: 0.5 * width,
        };
        for (id, rows) in &candidate.replaced {
            const SLACK: f64 = 0.05;
            let infeasible =
                rows.iter().any(|r| {
                    r.acceleration > MAX_ACCELERATION + SLACK
                        || r.acceleration < -MAX_DECELERATION - SLACK
                        || r.yaw_rate.abs() > MAX_YAW_RATE + SLACK
                }) || rows.windows(2).any(|w| ((w[1].acceleration - w[0].acceleration) / dt).abs() > config.max_jerk);
            if infeasible {
                return Err(Rejection::Infeasible);
            }
            if rows.iter().any(|r| road.footprint_off_road(r.s, r.d, footprint(r, size(id)).lateral_half_extent())) {
                return Err(Rejection::OffRoad);
            }
        }
        // Collisions of a re-simulated vehicle with anyone, frame by frame.
        for f in candidate.frames.clone() {
            let ids = &self.data.frames[f].vehicle_id;
            let scene: Vec<(u32, OrientedBox)> =
                (0..ids.len()).map(|k| (ids[k], footprint(&candidate.row(self.data, f, k), size(&ids[k])))).collect();
            for (id, a) in scene.iter().filter(|(id, _)| candidate.replaced.contains_key(id)) {
                if scene.iter().any(|(other, b)| other != id && (a.s - b.s).abs() < 15.0 && a.overlaps(b)) {
                    return Err(Rejection::Collision);
                }
            }
        }
        let sample = candidate.replaced.get(&event.vehicle).map_or(window, Vec::as_slice);
        if lanes_in_order(sample) != lanes_in_order(window) {
            return Err(Rejection::TypeChanged);
        }
        let kept = match event.class {
            RareClass::Overtaking => self.still_passes(candidate, event, window, sample),
            RareClass::RunningRedLight => road.signals.iter().any(|signal| {
                sample
                    .windows(2)
                    .any(|w| w[0].s < signal.s && signal.s <= w[1].s && signal.state_at(w[1].time) == SignalState::Red)
            }),
            RareClass::HardBrakingIntoQueue => sample[span].iter().any(|r| r.acceleration <= -config.hard_brake),
            _ => true,
        };
        if kept { Ok(()) } else { Err(Rejection::TypeChanged) }
    }

    /// An overtaking still ends on the same side of the vehicle it overtook
    /// (its leader when the overtaking began) as recorded.
    fn still_passes(&self, candidate: &Candidate, event: &RareEvent, window: &[Row], sample: &[Row]) -> bool {
        let Some(begin) = self.tracks.get(event.vehicle).map(|rows| rows[event.first]) else { return true };
        let overtaken = begin.leader;
        let last = window[window.len() - 1];
        let recorded_other =
            self.tracks.get(overtaken).and_then(|rows| rows.iter().find(|r| r.frame == last.frame).copied());
        let Some(recorded_other) = recorded_other else { return true };
        let other = candidate.replaced_row(overtaken, last.frame).unwrap_or(recorded_other);
        let ahead_recorded = last.s > recorded_other.s;
        let ahead_now = sample[sample.len() - 1].s > other.s;
        ahead_recorded == ahead_now
    }
}

/// The lanes a track drives through, in order (consecutive repeats and
/// positions outside every lane left out).
fn lanes_in_order(rows: &[Row]) -> Vec<i32> {
    let mut lanes: Vec<i32> = rows.iter().map(|r| r.lane).filter(|&l| l >= 0).collect();
    lanes.dedup();
    lanes
}

/// The synthesized data set being built: kept windows under fresh ids.
struct Output {
    lanes: usize,
    styles: Option<HashMap<u32, u32>>,
    sim: Simulation,
    frames: Vec<pb::Frame>,
    vehicles: Vec<pb::VehicleInfo>,
    classified: Vec<(u32, u32)>,
    window_frames: Vec<u32>,
    next_id: u32,
    /// Vehicles farther than this from the sample vehicle are left out.
    context_radius: f64,
}

impl Output {
    fn new(scenario: &Scenario, data: &Dataset, context_radius: f64) -> Self {
        Self {
            context_radius,
            lanes: scenario.road.lanes.len(),
            styles: data.classified_styles(),
            sim: Simulation::new(scenario, 0),
            frames: Vec::new(),
            vehicles: Vec::new(),
            classified: Vec::new(),
            window_frames: Vec::new(),
            next_id: 1,
        }
    }

    /// Appends a kept candidate's frames, every vehicle under a fresh id,
    /// leaders and gaps found again on the synthesized scene; returns the
    /// sample vehicle's rows as written.
    fn window(
        &mut self,
        source: &Source<'_>,
        candidate: &Candidate,
        event: &RareEvent,
        kind: pb::SynthesisKind,
    ) -> Vec<Row> {
        let mut sample = Vec::new();
        let mut ids: BTreeMap<u32, u32> = BTreeMap::new();
        let mut seen: BTreeMap<u32, (f64, f64)> = BTreeMap::new();
        for f in candidate.frames.clone() {
            let frame = &source.data.frames[f];
            let all: Vec<(u32, Row)> =
                (0..frame.vehicle_id.len()).map(|k| (frame.vehicle_id[k], candidate.row(source.data, f, k))).collect();
            // The scene around the sample vehicle: what a reader of the file
            // sees (leaders and gaps are found again on it).
            let centre = all.iter().find(|(id, _)| *id == event.vehicle).map(|(_, r)| (r.x, r.y));
            let rows: Vec<(u32, Row)> = all
                .into_iter()
                .filter(|(_, r)| centre.is_none_or(|(x, y)| (r.x - x).hypot(r.y - y) <= self.context_radius))
                .collect();
            for (id, row) in &rows {
                let next = &mut self.next_id;
                ids.entry(*id).or_insert_with(|| std::mem::replace(next, *next + 1));
                seen.entry(*id).and_modify(|span| span.1 = row.time).or_insert((row.time, row.time));
            }
            let vehicles: Vec<FrameVehicle<'_>> = (rows.iter())
                .map(|(id, r)| FrameVehicle {
                    id: ids[id],
                    label: source.labels[id],
                    x: r.x,
                    y: r.y,
                    heading: r.heading,
                    motion: Motion {
                        s: r.s,
                        d: r.d,
                        heading: r.heading_to_lane,
                        speed: r.speed,
                        acceleration: r.acceleration,
                        yaw_rate: r.yaw_rate,
                    },
                    lane: r.lane,
                    manoeuvre: r.manoeuvre as i32,
                })
                .collect();
            let written = frame_on_scene(&mut self.sim, self.frames.len() as u64, frame.time, &vehicles, self.lanes);
            if let Some(k) = rows.iter().position(|(id, _)| *id == event.vehicle) {
                sample.push(Row { leader: written.leader_id[k], gap: written.gap[k] as f64, ..rows[k].1 });
            }
            self.frames.push(written);
        }
        self.window_frames.push(candidate.frames.clone().count() as u32);
        for (from, id) in ids {
            let is_sample = from == event.vehicle;
            let (entered, departed) = seen[&from];
            self.vehicles.push(pb::VehicleInfo {
                id,
                entered_at: entered,
                departed_at: departed,
                departure: pb::DepartureReason::RecordingEnded as i32,
                events: None,
                synthesis: if is_sample { kind as i32 } else { pb::SynthesisKind::Recorded as i32 },
                synthesized_from: if is_sample { from } else { 0 },
                rare_class: if is_sample { event.class.name().to_string() } else { String::new() },
                ..source.labels[&from].clone()
            });
            if let Some(style) = self.styles.as_ref().and_then(|s| s.get(&from)) {
                self.classified.push((id, *style));
            }
        }
        sample
    }

    fn finish(self, data: &Dataset, config: &SynthesisConfig) -> Dataset {
        let styles = data.styles.as_ref().map(|source| pb::StyleClassification {
            model: source.model.clone(),
            vehicle_id: self.classified.iter().map(|c| c.0).collect(),
            style: self.classified.iter().map(|c| c.1 as i32).collect(),
            moments: vec![0; self.classified.len()],
            agreeing_moments: vec![0; self.classified.len()],
        });
        let duration = self.frames.len() as f64 * data.info.dt;
        let info = pb::DatasetInfo {
            duration,
            generator: concat!("cusgail-dataset ", env!("CARGO_PKG_VERSION"), " DSD").into(),
            synthesis: Some(pb::Synthesis {
                source: source_of(&data.info),
                config_toml: config.to_toml(),
                window_frames: self.window_frames,
            }),
            ..data.info.clone()
        };
        Dataset { info, frames: self.frames, vehicles: self.vehicles, styles }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{GenerateOptions, expert_samples, generate, read};

    fn recorded(minutes: f64) -> Dataset {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.mcap");
        let options = GenerateOptions { minutes, seed: 3, warmup_s: 120.0, scene: false };
        generate(&Scenario::load("merge").unwrap(), &options, &path, &mut |_| {}).unwrap();
        read(&path).unwrap()
    }

    #[test]
    fn kept_samples_are_valid_flagged_and_the_same_for_the_same_seed() {
        let data = recorded(2.0);
        let config = SynthesisConfig::default();
        let synthesized = synthesize(&data, "d.mcap", &config).unwrap();
        let out = &synthesized.dataset;
        let report = &synthesized.report;
        assert_eq!(report.classes.len(), RareClass::ALL.len(), "every class has its row, found or not");
        let kept: usize = report.classes.iter().map(|c| c.generated_events).sum();
        assert!(kept > 20, "{report}");
        let windows = &out.info.synthesis.as_ref().unwrap().window_frames;
        assert_eq!(windows.len(), kept);
        assert_eq!(windows.iter().map(|&n| n as usize).sum::<usize>(), out.frames.len());

        // Every sample vehicle: feasible actions, on the road, touching no one.
        let scenario = Scenario::from_toml(&out.info.scenario_toml, "test").unwrap();
        let labels: HashMap<u32, &pb::VehicleInfo> = out.vehicles.iter().map(|v| (v.id, v)).collect();
        let is_sample = |id: &u32| labels[id].synthesis != pb::SynthesisKind::Recorded as i32;
        let footprint = |f: &pb::Frame, k: usize| {
            let l = labels[&f.vehicle_id[k]];
            OrientedBox {
                s: f.s[k],
                d: f.d[k] as f64,
                heading: f.heading_to_lane[k] as f64,
                half_length: 0.5 * l.length as f64,
                half_width: 0.5 * l.width as f64,
            }
        };
        let mut sample_frames = 0;
        for f in &out.frames {
            for k in (0..f.vehicle_id.len()).filter(|&k| is_sample(&f.vehicle_id[k])) {
                sample_frames += 1;
                assert!((-MAX_DECELERATION - 0.05..=MAX_ACCELERATION + 0.05).contains(&(f.acceleration[k] as f64)));
                assert!((f.yaw_rate[k] as f64).abs() <= MAX_YAW_RATE + 0.05);
                let b = footprint(f, k);
                assert!(!scenario.road.footprint_off_road(b.s, b.d, b.lateral_half_extent()));
                let touching = (0..f.vehicle_id.len()).filter(|&j| j != k).any(|j| b.overlaps(&footprint(f, j)));
                assert!(!touching, "a synthesized sample collides in frame {}", f.index);
            }
        }
        let samples = expert_samples(out, "out.mcap", 2).unwrap();
        let flags: Vec<bool> = samples.iter().flat_map(|c| c.synthesized.clone()).collect();
        assert_eq!(flags.len(), sample_frames, "only the samples, not their scene, become expert samples");
        assert!(flags.iter().all(|&f| f));
        assert!(expert_samples(&data, "d.mcap", 2).unwrap().iter().all(|c| c.synthesized.is_empty()));

        let again = synthesize(&data, "d.mcap", &config).unwrap();
        assert_eq!(again.dataset.frames, out.frames, "the same seed gives the same samples");
        // The scene around a sample holds all it observes: its samples are
        // those of the scene left whole, in a smaller file.
        let whole = synthesize_within(&data, "d.mcap", &config, f64::INFINITY).unwrap().dataset;
        // (Vehicle ids differ: fewer vehicles are numbered.)
        let anonymous = |d: &Dataset| {
            let mut chunks = expert_samples(d, "d.mcap", 4).unwrap();
            chunks.iter_mut().for_each(|c| (c.agent_id, c.episode_id) = (Vec::new(), Vec::new()));
            chunks
        };
        assert!(anonymous(&whole) == anonymous(out), "the samples differ once the far traffic is left out");
        let rows = |d: &Dataset| d.frames.iter().map(|f| f.vehicle_id.len()).sum::<usize>();
        assert!(rows(out) * 2 < rows(&whole), "{} of {} vehicle rows kept", rows(out), rows(&whole));
        assert!(synthesize(out, "out.mcap", &config).unwrap_err().to_string().contains("itself a synthesized"));
    }

    #[test]
    fn settings_out_of_range_are_refused_naming_the_key() {
        let err = SynthesisConfig::from_toml("speed_perturbation = 50.0", "dsd.toml").unwrap_err();
        assert!(err.starts_with("dsd.toml: dsd.speed_perturbation must be in [0, 10] m/s"), "{err}");
        let err = SynthesisConfig::from_toml("classes = []", "dsd.toml").unwrap_err();
        assert!(err.contains("dsd.classes"), "{err}");
        let err = SynthesisConfig::from_toml("classes = [\"drifting\"]", "dsd.toml").unwrap_err();
        assert!(err.contains("drifting"), "{err}");
        let err = SynthesisConfig::from_toml("longitudinal_per_event = 0\nlateral_per_event = 0", "x").unwrap_err();
        assert!(err.contains("nothing to synthesize"), "{err}");
        let parsed = SynthesisConfig::from_toml("seed = 4\nclasses = [\"overtaking\"]", "dsd.toml").unwrap();
        assert_eq!(parsed.classes, [RareClass::Overtaking]);
        assert_eq!(SynthesisConfig::from_toml(&parsed.to_toml(), "round trip").unwrap(), parsed);
    }
}
