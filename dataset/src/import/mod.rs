//! Importing recorded trajectories — real data and other simulators'
//! output — into a data set of the same contract as the generated ones.
//!
//! Each format's parser ([`ngsim`], [`highd`], [`sumo_fcd`]) turns its
//! files into [`Track`]s: one
//! vehicle's positions over time in world metres, at the centre of its box
//! (our reference point; a format that records a bumper or a corner is
//! converted by its parser). [`build`] then does the same for every format:
//!
//! 1. splits a track where its samples are more than [`MAX_GAP_S`] apart
//!    (a source that reuses an id, or a vehicle lost for a while),
//! 2. resamples it onto the data set's grid (t = k·dt, 10 Hz) by linear
//!    interpolation,
//! 3. derives speeds, headings and actions by `sim::kinematics::derive`,
//!    after `smoothing_passes` of its [1 2 1]/4 position filter,
//! 4. maps the smoothed positions (those the actions come from, so that the
//!    two agree) onto the road frame (`ReferenceLine::to_road`) and its
//!    lanes, and labels manoeuvres from what the track does (below),
//! 5. drops the tracks that cannot be expert data, counted by reason: too
//!    short, off the road (the road does not fit them; reported by id), or
//!    actions beyond the simulation's bounds in more than
//!    [`MAX_CLIPPED_SHARE`] of their samples (fewer are clipped to them),
//! 6. finds every vehicle's leader and gap on each frame's scene as the
//!    simulation sees it, and assembles frames and vehicles.
//!
//! Manoeuvre labels of imported tracks: a change of lane index labels the
//! [`LANE_CHANGE_HALF_FRAMES`] frames on either side of it as a lane change
//! left or right; a restricted lane labels restricted-area driving; a
//! heading against the reference line labels wrong-way driving; crossing a
//! signal's stop line on red labels red-light running (with the road's
//! signal timing, which must match the source's to mean anything).
//! Overtaking and cutting in are intentions the positions alone do not
//! show: imported tracks never carry them (DSD finds hard braking from the
//! kinematics, as it does for generated data).

mod csv_table;
mod fit;
pub mod highd;
pub mod ngsim;
pub mod sumo_fcd;
mod xml_blocks;

use crate::samples::{FrameVehicle, frame_on_scene};
use crate::{Dataset, FORMAT_VERSION};
use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::kinematics;
use cusgail_sim::road::{LaneKind, Road, SignalState};
use cusgail_sim::scenario::Scenario;
use cusgail_sim::traffic::{DT, Simulation};
use cusgail_sim::vehicle::{MAX_ACCELERATION, MAX_DECELERATION, MAX_YAW_RATE, Motion};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// Samples of one track further apart than this split it in two.
pub const MAX_GAP_S: f64 = 1.0;
/// Shorter tracks (after resampling) are dropped.
pub const MIN_TRACK_S: f64 = 1.0;
/// A track with more of its samples beyond the action bounds is dropped;
/// one with fewer has them clipped to the bounds.
pub const MAX_CLIPPED_SHARE: f64 = 0.05;
/// A track with more of its samples off every drivable area is dropped.
pub const MAX_OFF_ROAD_SHARE: f64 = 0.5;
/// A track that ends this close to the road's end reached it (a source
/// stops recording a vehicle as its bumper, not its centre, leaves).
pub const REACHED_END_M: f64 = 10.0;
/// Frames on either side of a change of lane labelled as the lane change
/// (1.5 s: about half the time a lane change takes).
pub const LANE_CHANGE_HALF_FRAMES: usize = 15;

/// A source file that cannot be imported: which, where and what is wrong.
/// Nothing is written when a parser fails.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("{file}: {message}")]
    File { file: String, message: String },
    #[error("{file}: line {line}: {message}")]
    At { file: String, line: u64, message: String },
}

impl ImportError {
    fn io(path: &Path, message: impl std::fmt::Display) -> Self {
        Self::File { file: path.display().to_string(), message: message.to_string() }
    }

    /// The problem at byte `offset` of `path`, reported by its line.
    fn at(path: &Path, offset: u64, message: String) -> Self {
        Self::At { file: path.display().to_string(), line: line_of(path, offset), message }
    }
}

/// The 1-based line holding byte `offset` of the file (read again: only
/// errors need it, and a stream parser knows only its byte offset).
fn line_of(path: &Path, offset: u64) -> u64 {
    use std::io::Read;
    let Ok(file) = std::fs::File::open(path) else { return 0 };
    let mut prefix = Vec::new();
    if std::io::BufReader::new(file).take(offset).read_to_end(&mut prefix).is_err() {
        return 0;
    }
    1 + prefix.iter().filter(|&&b| b == b'\n').count() as u64
}

/// What the exports (NGSIM CSV, SUMO FCD) need of every vehicle-frame of a
/// data set: its label, its size (5 × 1.8 m without a label) and the
/// middle of its front bumper, where both formats place a vehicle.
pub(super) struct ExportedVehicles<'a> {
    labels: std::collections::HashMap<u32, &'a pb::VehicleInfo>,
}

impl<'a> ExportedVehicles<'a> {
    pub(super) fn new(data: &'a Dataset) -> Self {
        Self { labels: data.vehicles.iter().map(|v| (v.id, v)).collect() }
    }

    pub(super) fn label(&self, id: u32) -> Option<&'a pb::VehicleInfo> {
        self.labels.get(&id).copied()
    }

    /// (length, width), m.
    pub(super) fn size(&self, id: u32) -> (f64, f64) {
        self.label(id).map_or((5.0, 1.8), |l| (l.length as f64, l.width as f64))
    }

    /// The front bumper's middle of vehicle `k` of `frame`, m.
    pub(super) fn front_bumper(&self, frame: &pb::Frame, k: usize) -> (f64, f64) {
        let (length, _) = self.size(frame.vehicle_id[k]);
        let heading = frame.heading[k] as f64;
        (frame.x[k] + length / 2.0 * heading.cos(), frame.y[k] + length / 2.0 * heading.sin())
    }
}

/// The longest recording an import takes: a day. Every frame between the
/// first sample and the last is built, so a wrong time or frame number
/// (a year's worth of frames between two vehicles) must be refused before
/// anything is allocated for them.
pub const MAX_RECORDING_S: f64 = 86_400.0;

/// `paths` as one name: `a.csv, b.csv`.
pub(super) fn file_names(paths: &[&Path]) -> String {
    paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
}

/// A sample's time and the track it belongs to.
type TimeOf<'a> = (f64, &'a Track);

/// The earliest and the latest sample of `tracks`, each with its track.
fn recording_ends(tracks: &[Track]) -> Option<(TimeOf<'_>, TimeOf<'_>)> {
    let ends = || tracks.iter().flat_map(|t| t.points.iter().map(move |p| (p.time, t)));
    Some((ends().min_by(|a, b| a.0.total_cmp(&b.0))?, ends().max_by(|a, b| a.0.total_cmp(&b.0))?))
}

/// `tracks` (read from `paths`) within [`MAX_RECORDING_S`], or the error
/// naming the two vehicles at its ends.
pub(super) fn check_recording_span(tracks: &[Track], paths: &[&Path]) -> Result<(), ImportError> {
    let Some(((low, first), (high, last))) = recording_ends(tracks) else { return Ok(()) };
    if high - low <= MAX_RECORDING_S {
        return Ok(());
    }
    Err(ImportError::File {
        file: file_names(paths),
        message: format!(
            "its samples span {:.1} h, from vehicle {} at t = {low} s to vehicle {} at t = {high} s; \
             an import takes at most {} h: a time or frame number is likely wrong",
            (high - low) / 3600.0,
            first.source_id,
            last.source_id,
            MAX_RECORDING_S / 3600.0
        ),
    })
}

/// Seconds from the first sample of `tracks` to the last (at least 1).
pub(super) fn time_span(tracks: &[Track]) -> f64 {
    recording_ends(tracks).map_or(0.0, |((low, _), (high, _))| high - low).max(1.0)
}

/// One vehicle's recorded positions, as a parser hands them over.
#[derive(Clone, Debug, PartialEq)]
pub struct Track {
    /// The vehicle's id in the source.
    pub source_id: String,
    /// The source's class of the vehicle (SUMO vType, NGSIM v_Class, ...).
    pub class: String,
    pub length: f64,
    pub width: f64,
    /// In time order.
    pub points: Vec<Point>,
}

/// The centre of a vehicle's box at one time: s, world m.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    pub time: f64,
    pub x: f64,
    pub y: f64,
}

/// A parser's output.
#[derive(Clone, Debug, Default)]
pub struct Parsed {
    pub tracks: Vec<Track>,
    /// Rows (or elements) read.
    pub rows: usize,
    /// The source's own sample period, s.
    pub source_dt: f64,
}

/// How [`build`] treats the tracks.
#[derive(Clone, Debug)]
pub struct ImportOptions {
    /// Passes of kinematics' [1 2 1]/4 filter over positions before
    /// differencing (noisy sources need more).
    pub smoothing_passes: usize,
    /// Below this speed (m/s) a track's heading is held
    /// (`kinematics::derive_noisy`): noisy sources need more.
    pub standing_speed: f64,
    /// The style a source class stands for, if the source's classes are
    /// driving styles (e.g. SUMO vTypes made so): written as the vehicles'
    /// ground truth, which only scores the driver classifier
    /// (`cusgail data styles`); training uses the classifier's labels.
    pub class_styles: BTreeMap<String, pb::DriverStyle>,
}

/// Smoothing passes for sources whose positions are already smooth (SUMO's
/// FCD, highD's, our own export): none, so that their positions are kept
/// as they are (NGSIM's noisy ones have `ngsim::DEFAULT_SMOOTHING_PASSES`).
pub const DEFAULT_SMOOTHING_PASSES: usize = 0;

impl Default for ImportOptions {
    fn default() -> Self {
        Self {
            smoothing_passes: DEFAULT_SMOOTHING_PASSES,
            standing_speed: kinematics::STANDING_SPEED,
            class_styles: BTreeMap::new(),
        }
    }
}

/// What an import kept and dropped.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct ImportReport {
    pub rows: usize,
    /// Tracks after splitting at gaps.
    pub tracks: usize,
    /// Tracks kept as vehicles of the data set.
    pub vehicles: usize,
    pub frames: usize,
    pub duration_s: f64,
    /// Tracks dropped, by reason.
    pub dropped: BTreeMap<String, usize>,
    /// Samples of kept tracks whose actions were clipped to the bounds.
    pub clipped_samples: usize,
    /// Source ids of the tracks dropped because the road does not fit them.
    pub off_road: Vec<String>,
}

impl std::fmt::Display for ImportReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{} rows, {} tracks (split at gaps over {MAX_GAP_S} s): {} vehicles kept, {} frames ({:.1} s)",
            self.rows, self.tracks, self.vehicles, self.frames, self.duration_s
        )?;
        for (reason, count) in &self.dropped {
            writeln!(f, "  dropped {count}: {reason}")?;
        }
        if self.clipped_samples > 0 {
            writeln!(f, "  {} samples of kept tracks had their actions clipped to the bounds", self.clipped_samples)?;
        }
        if !self.off_road.is_empty() {
            let shown: Vec<&str> = self.off_road.iter().take(20).map(String::as_str).collect();
            let more = self.off_road.len() - shown.len();
            let more = if more > 0 { format!(" and {more} more") } else { String::new() };
            writeln!(f, "  off the road (the road does not fit them): {}{more}", shown.join(", "))?;
        }
        Ok(())
    }
}

/// Why a track is not imported.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Dropped {
    TooShort,
    OffRoad,
    InfeasibleActions,
}

impl Dropped {
    fn name(self) -> &'static str {
        match self {
            Dropped::TooShort => "shorter than 1 s",
            Dropped::OffRoad => "off the road",
            Dropped::InfeasibleActions => "actions beyond the bounds",
        }
    }
}

/// One vehicle-frame of an imported track.
#[derive(Clone, Copy, Debug)]
struct Row {
    s: f64,
    d: f64,
    x: f64,
    y: f64,
    heading: f64,
    heading_to_lane: f64,
    speed: f64,
    acceleration: f64,
    yaw_rate: f64,
    lane: i32,
    manoeuvre: pb::Manoeuvre,
}

/// A kept track: its first grid index and its rows from there on.
struct Vehicle {
    track: Track,
    first: i64,
    rows: Vec<Row>,
}

/// The data set of `parsed` on `scenario`'s road (see the module's steps),
/// with `import` recorded in its info.
pub fn build(
    scenario: &Scenario,
    parsed: Parsed,
    import: pb::Import,
    options: &ImportOptions,
) -> (Dataset, ImportReport) {
    let road = &scenario.road;
    let mut report = ImportReport { rows: parsed.rows, ..Default::default() };
    let mut vehicles = Vec::new();
    let pieces: Vec<Track> = parsed.tracks.into_iter().flat_map(split_at_gaps).collect();
    report.tracks = pieces.len();
    let built: Vec<_> = pieces.into_par_iter().map(|track| vehicle_of(road, track, options)).collect();
    for result in built {
        match result {
            Ok((vehicle, clipped)) => {
                report.clipped_samples += clipped;
                vehicles.push(vehicle);
            }
            Err((reason, track)) => {
                if reason == Dropped::OffRoad {
                    report.off_road.push(track.source_id);
                }
                *report.dropped.entry(reason.name().to_string()).or_default() += 1;
            }
        }
    }
    vehicles.sort_by(|a, b| a.first.cmp(&b.first).then_with(|| a.track.source_id.cmp(&b.track.source_id)));
    let infos: Vec<pb::VehicleInfo> = (vehicles.iter().enumerate())
        .map(|(i, v)| vehicle_info(i as u32 + 1, v, road, &options.class_styles))
        .collect();
    let frames = frames_of(scenario, &vehicles, &infos);
    report.vehicles = vehicles.len();
    report.frames = frames.len();
    report.duration_s = frames.len() as f64 * DT;
    let info = pb::DatasetInfo {
        format_version: FORMAT_VERSION,
        scenario_name: scenario.name.clone(),
        scenario_toml: scenario.source.clone(),
        scenario_hash: scenario.source_hash(),
        seed: 0,
        dt: DT,
        duration: report.duration_s,
        generator: format!("cusgail-dataset {} import of {}", env!("CARGO_PKG_VERSION"), import.format),
        observation: Some(crate::observation_schema()),
        synthesis: None,
        import: Some(import),
    };
    (Dataset { info, frames, vehicles: infos, styles: None }, report)
}

/// `track` cut where consecutive samples are more than [`MAX_GAP_S`] apart;
/// pieces after the first get "#2", "#3", ... after the source id.
fn split_at_gaps(track: Track) -> Vec<Track> {
    let mut pieces: Vec<Track> = Vec::new();
    let mut start = 0;
    let points = &track.points;
    for i in 1..=points.len() {
        if i == points.len() || points[i].time - points[i - 1].time > MAX_GAP_S {
            let source_id = if pieces.is_empty() {
                track.source_id.clone()
            } else {
                format!("{}#{}", track.source_id, pieces.len() + 1)
            };
            pieces.push(Track { source_id, points: points[start..i].to_vec(), ..track.clone() });
            start = i;
        }
    }
    pieces
}

/// Linear interpolation of `points` at the grid times k·DT within them:
/// the first grid index and the positions.
fn resample(points: &[Point]) -> (i64, Vec<[f64; 2]>) {
    let (Some(first), Some(last)) = (points.first(), points.last()) else { return (0, Vec::new()) };
    // Grid times within a microsecond of a sample count as on it.
    let k0 = (first.time / DT - 1e-5).ceil() as i64;
    let k1 = (last.time / DT + 1e-5).floor() as i64;
    let mut xy = Vec::with_capacity((k1 - k0 + 1).max(0) as usize);
    let mut i = 0;
    for k in k0..=k1 {
        let t = k as f64 * DT;
        while i + 2 < points.len() && points[i + 1].time <= t {
            i += 1;
        }
        let (a, b) = (points[i], points[(i + 1).min(points.len() - 1)]);
        let w = if b.time > a.time { ((t - a.time) / (b.time - a.time)).clamp(0.0, 1.0) } else { 0.0 };
        xy.push([a.x + w * (b.x - a.x), a.y + w * (b.y - a.y)]);
    }
    (k0, xy)
}

/// A track resampled, derived and mapped onto `road`, with the number of
/// samples whose actions were clipped; or why it is dropped.
fn vehicle_of(road: &Road, track: Track, options: &ImportOptions) -> Result<(Vehicle, usize), (Dropped, Track)> {
    let (first, xy) = resample(&track.points);
    if (xy.len() as f64) < MIN_TRACK_S / DT + 1.0 {
        return Err((Dropped::TooShort, track));
    }
    let motion = kinematics::derive_noisy(&xy, DT, options.smoothing_passes, options.standing_speed);
    let beyond = |a: f64, w: f64| !(-MAX_DECELERATION..=MAX_ACCELERATION).contains(&a) || w.abs() > MAX_YAW_RATE;
    let clipped = (motion.acceleration.iter().zip(&motion.yaw_rate)).filter(|&(&a, &w)| beyond(a, w)).count();
    if clipped as f64 > MAX_CLIPPED_SHARE * xy.len() as f64 {
        return Err((Dropped::InfeasibleActions, track));
    }
    let mut rows: Vec<Row> = (0..xy.len())
        .map(|k| {
            // Smoothed, as the actions are: the data set's positions and actions agree.
            let [x, y] = motion.position[k];
            let (s, d) = road.reference.to_road(x, y);
            let heading = motion.heading[k];
            Row {
                s,
                d,
                x,
                y,
                heading,
                heading_to_lane: kinematics::wrap_angle(heading - road.reference.pose_at(s).heading),
                speed: motion.speed[k],
                acceleration: motion.acceleration[k].clamp(-MAX_DECELERATION, MAX_ACCELERATION),
                yaw_rate: motion.yaw_rate[k].clamp(-MAX_YAW_RATE, MAX_YAW_RATE),
                lane: road.lane_at(s, d).map_or(-1, |l| l as i32),
                manoeuvre: pb::Manoeuvre::LaneKeeping,
            }
        })
        .collect();
    let off_road = rows.iter().filter(|r| road.footprint_off_road(r.s, r.d, track.width / 2.0)).count();
    if off_road as f64 > MAX_OFF_ROAD_SHARE * rows.len() as f64 {
        return Err((Dropped::OffRoad, track));
    }
    label_manoeuvres(road, first, &mut rows);
    Ok((Vehicle { track, first, rows }, clipped))
}

/// The lane changes of a track: (the first row on the new lane, whether it
/// lies left of the old), the old lane being the last one the track was on
/// (rows between lanes, on none, are passed over).
fn lane_changes(road: &Road, rows: &[Row]) -> Vec<(usize, bool)> {
    let mut changes = Vec::new();
    let mut previous: Option<usize> = None;
    for (k, row) in rows.iter().enumerate() {
        let Ok(lane) = usize::try_from(row.lane) else { continue };
        if let Some(from) = previous
            && from != lane
        {
            changes.push((k, road.lanes[lane].center > road.lanes[from].center));
        }
        previous = Some(lane);
    }
    changes
}

/// The manoeuvre of every row, as the module's documentation says; the
/// first that applies of wrong way, red light, restricted area, lane change.
fn label_manoeuvres(road: &Road, first: i64, rows: &mut [Row]) {
    for (k, left) in lane_changes(road, rows) {
        let label = if left { pb::Manoeuvre::LaneChangeLeft } else { pb::Manoeuvre::LaneChangeRight };
        let span = k.saturating_sub(LANE_CHANGE_HALF_FRAMES)..(k + LANE_CHANGE_HALF_FRAMES).min(rows.len());
        for row in &mut rows[span] {
            row.manoeuvre = label;
        }
    }
    for k in 0..rows.len() {
        let time = (first + k as i64) as f64 * DT;
        let row = rows[k];
        let restricted = usize::try_from(row.lane).is_ok_and(|l| road.lanes[l].kind == LaneKind::Restricted);
        let red_light = k > 0
            && road.signals.iter().any(|signal| {
                rows[k - 1].s < signal.s && row.s >= signal.s && signal.state_at(time) == SignalState::Red
            });
        let label = if row.heading_to_lane.cos() < 0.0 {
            pb::Manoeuvre::WrongWay
        } else if red_light {
            pb::Manoeuvre::RunningRedLight
        } else if restricted {
            pb::Manoeuvre::RestrictedArea
        } else {
            continue;
        };
        rows[k].manoeuvre = label;
    }
}

fn vehicle_info(
    id: u32,
    vehicle: &Vehicle,
    road: &Road,
    class_styles: &BTreeMap<String, pb::DriverStyle>,
) -> pb::VehicleInfo {
    let last = vehicle.rows.last().expect("a kept track has rows");
    let departure = if last.s >= road.length() - REACHED_END_M {
        pb::DepartureReason::ReachedEnd
    } else if usize::try_from(last.lane).is_ok_and(|l| road.lanes[l].kind == LaneKind::Exit) {
        pb::DepartureReason::TookExit
    } else {
        // Gone from the recorded area, or still there when it ended.
        pb::DepartureReason::RecordingEnded
    };
    let events = lane_changes(road, &vehicle.rows).len();
    pb::VehicleInfo {
        id,
        style: class_styles.get(&vehicle.track.class).copied().unwrap_or(pb::DriverStyle::Unspecified) as i32,
        length: vehicle.track.length as f32,
        width: vehicle.track.width as f32,
        entered_at: vehicle.first as f64 * DT,
        departed_at: (vehicle.first + vehicle.rows.len() as i64 - 1) as f64 * DT,
        departure: departure as i32,
        events: Some(pb::BehaviourCounts { lane_changes: events as u32, ..Default::default() }),
        exit_lane: -1,
        source_id: vehicle.track.source_id.clone(),
        source_class: vehicle.track.class.clone(),
        ..Default::default()
    }
}

/// Frames one parallel job builds at least (each job makes a simulation).
const FRAMES_PER_JOB: usize = 200;

/// Every frame from the first sample of any vehicle to the last, with the
/// leaders and gaps the simulation finds on its scene.
fn frames_of(scenario: &Scenario, vehicles: &[Vehicle], infos: &[pb::VehicleInfo]) -> Vec<pb::Frame> {
    let Some(start) = vehicles.iter().map(|v| v.first).min() else { return Vec::new() };
    let end = vehicles.iter().map(|v| v.first + v.rows.len() as i64).max().expect("vehicles exist");
    let mut present: Vec<Vec<(usize, usize)>> = vec![Vec::new(); (end - start) as usize];
    for (v, vehicle) in vehicles.iter().enumerate() {
        for r in 0..vehicle.rows.len() {
            present[(vehicle.first - start) as usize + r].push((v, r));
        }
    }
    let lanes = scenario.road.lanes.len();
    // A frame's scene depends on that frame alone: frames are built in
    // parallel, a simulation per thread's run of frames.
    let frame = |sim: &mut Simulation, (f, here): (usize, &Vec<(usize, usize)>)| {
        let time = (start + f as i64) as f64 * DT;
        let rows: Vec<FrameVehicle<'_>> = (here.iter())
            .map(|&(v, r)| {
                let row = &vehicles[v].rows[r];
                FrameVehicle {
                    id: infos[v].id,
                    label: &infos[v],
                    x: row.x,
                    y: row.y,
                    heading: row.heading,
                    motion: Motion {
                        s: row.s,
                        d: row.d,
                        heading: row.heading_to_lane,
                        speed: row.speed,
                        acceleration: row.acceleration,
                        yaw_rate: row.yaw_rate,
                    },
                    lane: row.lane,
                    manoeuvre: row.manoeuvre as i32,
                }
            })
            .collect();
        frame_on_scene(sim, f as u64, time, &rows, lanes)
    };
    (present.par_iter().enumerate().with_min_len(FRAMES_PER_JOB))
        .map_init(|| Simulation::new(scenario, 0), frame)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn track(id: &str, points: impl IntoIterator<Item = (f64, f64, f64)>) -> Track {
        Track {
            source_id: id.into(),
            class: "car".into(),
            length: 4.5,
            width: 1.8,
            points: points.into_iter().map(|(time, x, y)| Point { time, x, y }).collect(),
        }
    }

    #[test]
    fn a_track_is_split_where_its_samples_stop_for_more_than_a_second() {
        let times = [0.0, 0.04, 0.08, 2.0, 2.04, 5.0];
        let pieces = split_at_gaps(track("7", times.iter().map(|&t| (t, t, 0.0))));
        let ids: Vec<&str> = pieces.iter().map(|p| p.source_id.as_str()).collect();
        assert_eq!(ids, ["7", "7#2", "7#3"]);
        assert_eq!(pieces.iter().map(|p| p.points.len()).collect::<Vec<_>>(), [3, 2, 1]);
    }

    #[test]
    fn resampling_interpolates_onto_the_ten_hertz_grid() {
        // 25 Hz samples of x = 3t from t = 0.02 s: the grid starts at 0.1 s.
        let points: Vec<Point> = (0..50)
            .map(|i| Point { time: 0.02 + i as f64 * 0.04, x: 3.0 * (0.02 + i as f64 * 0.04), y: 1.0 })
            .collect();
        let (first, xy) = resample(&points);
        assert_eq!(first, 1);
        assert_eq!(xy.len(), 19, "0.1 s to 1.9 s");
        for (k, [x, y]) in xy.iter().enumerate() {
            let t = (first + k as i64) as f64 * DT;
            assert!((x - 3.0 * t).abs() < 1e-9 && *y == 1.0, "t={t}: {x}");
        }
    }

    /// A straight road (merge's first 700 m run along +x).
    fn merge() -> Scenario {
        Scenario::load("merge").unwrap()
    }

    #[test]
    fn tracks_that_cannot_be_expert_data_are_dropped_by_reason() {
        let drive = |id: &str, y: f64, seconds: f64| {
            track(id, (0..=(seconds * 10.0) as usize).map(move |i| (i as f64 * 0.1, 50.0 + 25.0 * i as f64 * 0.1, y)))
        };
        let mut teleporting = drive("teleports", 5.6, 10.0);
        teleporting.points[50].x += 30.0;
        for point in &mut teleporting.points[51..] {
            point.x += 30.0;
        }
        // Weaving 1 m either way at 2.5 Hz: far beyond any yaw rate.
        let mut shaky = drive("shaky", 5.6, 10.0);
        for (i, point) in shaky.points.iter_mut().enumerate() {
            point.y += [0.0, 1.0, 0.0, -1.0][i % 4];
        }
        let parsed = Parsed {
            tracks: vec![
                drive("fine", 5.6, 10.0),
                drive("short", 1.9, 0.5),
                drive("in a field", 80.0, 10.0),
                teleporting,
                shaky,
            ],
            rows: 0,
            source_dt: 0.1,
        };
        let (data, report) = build(&merge(), parsed, pb::Import::default(), &ImportOptions::default());
        // One jump of 30 m is a few samples beyond the bounds: clipped, kept.
        assert_eq!(report.vehicles, 2, "{report}");
        assert_eq!(data.vehicles.iter().map(|v| v.source_id.as_str()).collect::<Vec<_>>(), ["fine", "teleports"]);
        assert!(report.clipped_samples >= 2, "{report}");
        assert_eq!(report.dropped["shorter than 1 s"], 1, "{report}");
        assert_eq!(report.dropped["off the road"], 1, "{report}");
        assert_eq!(report.dropped["actions beyond the bounds"], 1, "{report}");
        assert_eq!(report.off_road, ["in a field"]);
        // The kept vehicle: 25 m/s along lane main_1 (centre 5.625 m), no action.
        let frame = &data.frames[20];
        assert_eq!(frame.lane[0], 3, "main_1 is the fourth lane of merge");
        assert!((frame.speed[0] - 25.0).abs() < 1e-4 && frame.acceleration[0].abs() < 1e-3, "{frame:?}");
        assert!((frame.s[0] - frame.x[0]).abs() < 1e-9 && (frame.d[0] as f64 - 5.6).abs() < 1e-6);
    }

    #[test]
    fn a_track_that_stops_at_the_end_of_the_road_reached_it() {
        let scenario = merge();
        let end = scenario.road.length();
        let driving_to = |id: &str, last_s: f64| {
            let reference = &scenario.road.reference;
            track(
                id,
                (0..=30).map(|i| {
                    let (x, y) = reference.to_world(last_s - 75.0 + 2.5 * i as f64, 5.625);
                    (i as f64 * 0.1, x, y)
                }),
            )
        };
        let parsed = Parsed {
            tracks: vec![driving_to("out", end - 2.25), driving_to("gone", end - 300.0)],
            rows: 0,
            source_dt: 0.1,
        };
        let (data, _) = build(&scenario, parsed, pb::Import::default(), &ImportOptions::default());
        let departure = |id: &str| data.vehicles.iter().find(|v| v.source_id == id).unwrap().departure;
        assert_eq!(departure("out"), pb::DepartureReason::ReachedEnd as i32);
        assert_eq!(departure("gone"), pb::DepartureReason::RecordingEnded as i32);
    }

    #[test]
    fn lane_changes_restricted_driving_and_wrong_way_are_labelled_from_the_track() {
        // From main_0 (1.875 m) to main_1 (5.625 m) over 3 s around t = 5 s.
        let change = track(
            "changer",
            (0..=100).map(|i| {
                let t = i as f64 * 0.1;
                let y = 1.875 + 3.75 * ((t - 3.5) / 3.0).clamp(0.0, 1.0);
                (t, 50.0 + 25.0 * t, y)
            }),
        );
        let wrong_way = track("ghost", (0..=30).map(|i| (i as f64 * 0.1, 600.0 - 20.0 * i as f64 * 0.1, 9.375)));
        let parsed = Parsed { tracks: vec![change, wrong_way], rows: 0, source_dt: 0.1 };
        let (data, report) = build(&merge(), parsed, pb::Import::default(), &ImportOptions::default());
        assert_eq!(report.vehicles, 2, "{report}");
        let manoeuvres_of = |source: &str| -> Vec<i32> {
            let id = data.vehicles.iter().find(|v| v.source_id == source).unwrap().id;
            data.frames
                .iter()
                .filter_map(|f| f.vehicle_id.iter().position(|&v| v == id).map(|k| f.manoeuvre[k]))
                .collect()
        };
        let changer = manoeuvres_of("changer");
        let left = changer.iter().filter(|&&m| m == pb::Manoeuvre::LaneChangeLeft as i32).count();
        assert_eq!(left, 2 * LANE_CHANGE_HALF_FRAMES, "{changer:?}");
        assert_eq!(changer[0], pb::Manoeuvre::LaneKeeping as i32);
        assert!(manoeuvres_of("ghost").iter().all(|&m| m == pb::Manoeuvre::WrongWay as i32));
        let info = data.vehicles.iter().find(|v| v.source_id == "changer").unwrap();
        assert_eq!(info.events.unwrap().lane_changes, 1);
    }
}
