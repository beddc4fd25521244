//! SUMO floating car data (`sumo --fcd-output`):
//! `<fcd-export><timestep time="T"><vehicle id x y angle type speed .../>`.
//!
//! Streamed: the file is read in blocks of a few MB cut after a
//! `</timestep>` (`super::xml_blocks`), a few blocks at a time parsed in
//! parallel and joined in order, so a file of hundreds of MB never sits in
//! memory whole (only the tracks it holds do). SUMO's x, y
//! are the middle of the front bumper and its angle is in navigation
//! degrees (0 north, clockwise): the centre of the box, our reference point,
//! is half a length behind the bumper along the heading 90° − angle.
//! Lengths and widths come from the `length` and `width` attributes where
//! the output has them (`--fcd-output.attributes`), else from
//! [`FcdOptions`]. The `type` attribute (the vType) is the vehicle's class.
//! Several files are read as consecutive parts of one output: time must go
//! on increasing from one to the next. `person` and `container` elements
//! are skipped.
//!
//! Without `--road`, [`FcdData::fitted_road`] fits one in the file's own
//! coordinates: a reference line along the longest track, from its first
//! position, turning as the traffic around it turns (the median recorded
//! angle near each of its points, `super::fit::traffic_headings`: the
//! vehicle's own path and angle follow its lane changes), and the lanes from
//! the `lane` attributes (`super::fit::fit_lanes`; SUMO's lanes of
//! consecutive edges at the same lateral place become one lane). One
//! carriageway: vehicles of an opposite one would fit as lanes driven the
//! wrong way, so split such a file by direction first.

use super::fit::{
    RecordedLane, fit_lanes, median_d, quantile, reference_along, road_length, road_tracks, traffic_headings,
    write_entry, write_lanes, write_reference, write_vehicle_sizes,
};
use super::xml_blocks::{Block, Blocks};
use super::{ImportError, Parsed, Point, Track, check_recording_span, file_names, time_span};
use crate::Dataset;
use crate::atomic::AtomicFile;
use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::road::{Piece, ReferenceLine};
use quick_xml::Reader;
use quick_xml::events::{BytesStart, Event};
use std::borrow::Cow;
use std::collections::HashMap;
use std::fmt::Write as _;
use std::io::{BufWriter, Write};
use std::path::Path;

/// Vehicle sizes where the file gives none.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FcdOptions {
    pub default_length: f64,
    pub default_width: f64,
}

impl Default for FcdOptions {
    /// SUMO's default passenger car: 5 m × 1.8 m.
    fn default() -> Self {
        Self { default_length: 5.0, default_width: 1.8 }
    }
}

/// What FCD files hold beyond the tracks: per track point, the heading
/// SUMO recorded and the lane it named, which fit a road to the tracks.
#[derive(Debug)]
pub struct FcdData {
    pub parsed: Parsed,
    /// Per track, per point: the recorded heading, rad (counterclockwise from +x).
    headings: Vec<Vec<f64>>,
    /// Per track, per point: the index of its lane in `lane_names` ([`NO_LANE`] without one).
    lanes: Vec<Vec<u32>>,
    lane_names: Vec<String>,
}

/// A point whose `<vehicle>` has no `lane` attribute.
const NO_LANE: u32 = u32::MAX;
/// Lanes alone are as wide as SUMO's default lane (m).
const SUMO_LANE_WIDTH: f64 = 3.2;
/// Recorded lanes one after another whose median lateral positions are
/// closer than this (m) are one lane of the road.
const SAME_LANE_M: f64 = 1.0;

/// The tracks of the FCD files `paths`, in that order.
pub fn parse(paths: &[&Path], options: &FcdOptions) -> Result<FcdData, ImportError> {
    let mut state = State::default();
    for path in paths {
        state.file(path, options)?;
    }
    let State { tracks, rows, first_times, headings, lanes, lane_names, .. } = state;
    check_recording_span(&tracks, paths)?;
    let source_dt = match first_times.as_slice() {
        [a, b] => b - a,
        _ => 0.0,
    };
    Ok(FcdData { parsed: Parsed { tracks, rows, source_dt }, headings, lanes, lane_names })
}

impl FcdData {
    /// A road fitted to the tracks of `paths` (the module's documentation
    /// says how), as a scenario TOML in the file's coordinates.
    pub fn fitted_road(&self, paths: &[&Path]) -> Result<String, ImportError> {
        use rayon::prelude::*;
        let tracks = &self.parsed.tracks;
        let no_road = |why: &str| ImportError::io(paths[0], format!("cannot fit a road: {why}; give --road"));
        if self.lanes.iter().flatten().all(|&lane| lane == NO_LANE) {
            return Err(no_road("no <vehicle> has a lane attribute"));
        }
        let travelled = |t: &Track| t.points.windows(2).map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y)).sum::<f64>();
        let (longest, _) = (tracks.iter().map(travelled).enumerate())
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .ok_or_else(|| no_road("the file holds no vehicle"))?;
        let points_of = |track: usize| {
            tracks[track].points.iter().zip(&self.headings[track]).map(|(p, &heading)| (p.x, p.y, heading))
        };
        let mut path: Vec<(f64, f64, f64)> = points_of(longest).collect();
        let road_headings = traffic_headings(&path, (0..tracks.len()).flat_map(points_of));
        path.iter_mut().zip(road_headings).for_each(|(point, heading)| point.2 = heading);
        let mut reference = reference_along(&path).ok_or_else(|| no_road("no vehicle travels 25 m"))?;
        let line = ReferenceLine::starting_at(reference.start, &reference.pieces);
        let mut on_road: Vec<Vec<(f64, f64)>> =
            tracks.par_iter().map(|t| t.points.iter().map(|p| line.to_road(p.x, p.y)).collect()).collect();
        // Vehicles seen before the longest track's start: the line begins
        // straight behind it, where the first of them was.
        let before = on_road.iter().flatten().map(|p| p.0).fold(0.0f64, f64::min);
        if before < -1.0 {
            reference.start = line.pose_at(before);
            reference.pieces.insert(0, Piece { length: -before, curvature: 0.0 });
            on_road.iter_mut().flatten().for_each(|p| p.0 -= before);
        }
        let length = road_length(on_road.iter().flatten().map(|p| p.0).fold(0.0f64, f64::max));
        // On to the road's end, past the farthest vehicle, straight.
        let laid: f64 = reference.pieces.iter().map(|piece| piece.length).sum();
        if length > laid {
            reference.pieces.push(Piece { length: length - laid, curvature: 0.0 });
        }
        let mut recorded: Vec<RecordedLane> =
            self.lane_names.iter().map(|name| RecordedLane { name: name.clone(), points: Vec::new() }).collect();
        for (points, lanes) in on_road.iter().zip(&self.lanes) {
            for (&point, &lane) in points.iter().zip(lanes).filter(|(_, lane)| **lane != NO_LANE) {
                recorded[lane as usize].points.push(point);
            }
        }
        let recorded = self.join_continuing(recorded);
        let (lanes, entering) = fit_lanes(recorded, &road_tracks(tracks, on_road), length, SUMO_LANE_WIDTH);
        let mut toml = String::new();
        let _ = writeln!(
            toml,
            "# Road fitted to the SUMO FCD {} by `cusgail data import --format sumo-fcd`:",
            file_names(paths)
        );
        let _ = writeln!(
            toml,
            "# the reference line along vehicle {:?} (its longest track) in the file's coordinates, lanes from",
            tracks[longest].source_id
        );
        let _ = writeln!(toml, "# its lane attributes (named after SUMO's lane, the first of those joined into one).");
        let _ = writeln!(toml, "# The speed limit is the 99th percentile of the recorded speeds: FCD holds no limits.");
        let _ = writeln!(
            toml,
            "name = \"sumo-fcd\"\ndescription = \"SUMO FCD, {} lanes, {length:.0} m\"\nspeed_limit = {:.2}",
            lanes.len(),
            speed_quantile(tracks, 0.99).max(1.0)
        );
        write_reference(&mut toml, &reference);
        write_lanes(&mut toml, &lanes);
        let duration = time_span(tracks);
        for (lane, &count) in lanes.iter().zip(&entering).filter(|(_, count)| **count > 0) {
            write_entry(&mut toml, &lane.id, count, duration);
        }
        write_vehicle_sizes(&mut toml, tracks);
        Ok(toml)
    }

    /// `recorded` (one per name in `lane_names`) with SUMO's lanes joined
    /// into the road's: SUMO names a lane anew on every edge, so a recorded
    /// lane that most vehicles leaving another enter next (past any
    /// junction-internal lane) at the same lateral place (within
    /// [`SAME_LANE_M`]) is the same lane, named after the first seen.
    /// Internal lanes (inside junctions, ':'-named) are no lanes of the road.
    fn join_continuing(&self, recorded: Vec<RecordedLane>) -> Vec<RecordedLane> {
        let internal: Vec<bool> = self.lane_names.iter().map(|name| name.starts_with(':')).collect();
        let mut leaving = vec![0usize; recorded.len()];
        let mut next: HashMap<(u32, u32), usize> = HashMap::new();
        for lanes in &self.lanes {
            let mut on = lanes.iter().copied().filter(|&lane| lane != NO_LANE && !internal[lane as usize]);
            let Some(mut previous) = on.next() else { continue };
            for lane in on {
                if lane != previous {
                    leaving[previous as usize] += 1;
                    *next.entry((previous, lane)).or_default() += 1;
                    previous = lane;
                }
            }
        }
        let centres: Vec<f64> = recorded.iter().map(|lane| median_d(&lane.points)).collect();
        // Each lane's representative: the first-seen lane of its group.
        let mut root: Vec<usize> = (0..recorded.len()).collect();
        let find = |root: &[usize], mut lane: usize| {
            while root[lane] != lane {
                lane = root[lane];
            }
            lane
        };
        let mut continuing: Vec<(&(u32, u32), &usize)> = next.iter().collect();
        continuing.sort();
        for (&(from, to), &count) in continuing {
            let (from, to) = (from as usize, to as usize);
            if 2 * count > leaving[from] && (centres[from] - centres[to]).abs() < SAME_LANE_M {
                let (a, b) = (find(&root, from), find(&root, to));
                root[a.max(b)] = a.min(b);
            }
        }
        let mut joined: Vec<Option<RecordedLane>> = Vec::with_capacity(recorded.len());
        for (lane, lane_samples) in recorded.into_iter().enumerate() {
            let into = find(&root, lane);
            if into == lane {
                joined.push(Some(lane_samples));
            } else {
                joined.push(None);
                if let Some(first) = joined[into].as_mut() {
                    first.points.extend(lane_samples.points);
                }
            }
        }
        joined.into_iter().zip(internal).filter_map(|(lane, internal)| lane.filter(|_| !internal)).collect()
    }
}

/// The `q`-quantile of the speeds between consecutive points of `tracks`, m/s.
fn speed_quantile(tracks: &[Track], q: f64) -> f64 {
    let speeds: Vec<f64> = (tracks.iter())
        .flat_map(|t| t.points.windows(2))
        .filter(|w| w[1].time > w[0].time)
        .map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y) / (w[1].time - w[0].time))
        .collect();
    quantile(speeds, q)
}

#[derive(Default)]
struct State {
    tracks: Vec<Track>,
    headings: Vec<Vec<f64>>,
    lanes: Vec<Vec<u32>>,
    lane_names: Vec<String>,
    lane_index: HashMap<String, u32>,
    by_id: HashMap<String, usize>,
    /// Per track, the number of the timestep it was last seen in.
    last_step: Vec<u64>,
    /// Timesteps read (the current one's number).
    steps: u64,
    rows: usize,
    /// Times of the first two timesteps (the source's sample period).
    first_times: Vec<f64>,
    last_time: Option<f64>,
    /// The elements open where the blocks joined so far end, outermost first.
    open: Vec<String>,
    /// Whether the file being read had its `<fcd-export>`.
    root: bool,
}

/// What one block of an FCD file holds, parsed on its own
/// ([`parse_block`]); [`State::join`] adds blocks to the tracks in order.
#[derive(Default)]
struct BlockRows {
    /// The timesteps begun in the block, in order.
    steps: Vec<StepRow>,
    /// Its vehicles, in order: those of `steps[k]` from its `first_vehicle`
    /// to the next one's.
    vehicles: Vec<VehicleRow>,
    /// The vehicles' ids, types and lanes, one after another.
    text: String,
    /// End tags of elements opened before the block, in order, and where.
    closes: Vec<(String, u64)>,
    /// Elements the block leaves open, outermost first.
    opens: Vec<String>,
    root: bool,
    /// The block's first error. Its rows up to there are kept: an earlier
    /// problem that only the whole file shows (time going backwards, a
    /// vehicle twice in a timestep) is found first.
    error: Option<ImportError>,
}

struct StepRow {
    time: f64,
    offset: u64,
    first_vehicle: usize,
}

/// A `<vehicle>`: its box centre and heading, its texts as ranges of [`BlockRows::text`].
struct VehicleRow {
    id: std::ops::Range<usize>,
    class: std::ops::Range<usize>,
    lane: Option<std::ops::Range<usize>>,
    x: f64,
    y: f64,
    heading: f64,
    length: f64,
    width: f64,
    offset: u64,
}

impl State {
    /// Reads `path` as blocks cut after `</timestep>` (`super::xml_blocks`),
    /// parsed on all cores a few at a time while the blocks before them are
    /// joined to the tracks.
    fn file(&mut self, path: &Path, options: &FcdOptions) -> Result<(), ImportError> {
        use rayon::prelude::*;
        (self.open, self.root) = (Vec::new(), false);
        let mut blocks = Blocks::open(path, b"</timestep>")?;
        let batch = 2 * rayon::current_num_threads();
        let mut parsed: Vec<BlockRows> = Vec::new();
        loop {
            let mut next = Vec::with_capacity(batch);
            while next.len() < batch
                && let Some(block) = blocks.next_block()?
            {
                next.push(block);
            }
            let last = next.is_empty();
            let (joined, now) = rayon::join(
                || parsed.drain(..).try_for_each(|rows| self.join(path, rows)),
                || next.par_iter().map(|block| parse_block(path, block, options)).collect::<Vec<_>>(),
            );
            joined?;
            next.into_iter().for_each(|block| blocks.recycle(block));
            if last {
                break;
            }
            parsed = now;
        }
        if !self.root {
            return Err(ImportError::io(path, "no <fcd-export> element: not a SUMO FCD file"));
        }
        Ok(())
    }

    /// Adds a block's rows to the tracks, checking what spans blocks: time
    /// goes forwards, a vehicle is once in a timestep, end tags match.
    fn join(&mut self, path: &Path, rows: BlockRows) -> Result<(), ImportError> {
        let BlockRows { steps, vehicles, text, closes, opens, root, error } = rows;
        for (k, step) in steps.iter().enumerate() {
            let here = |message: String| ImportError::at(path, step.offset, message);
            if let Some(previous) = self.last_time
                && step.time <= previous
            {
                return Err(here(format!(
                    "<timestep time=\"{}\"> does not come after the previous one (time {previous}): time goes backwards",
                    step.time
                )));
            }
            self.last_time = Some(step.time);
            if self.first_times.len() < 2 {
                self.first_times.push(step.time);
            }
            self.steps += 1;
            let end = steps.get(k + 1).map_or(vehicles.len(), |next| next.first_vehicle);
            for vehicle in &vehicles[step.first_vehicle..end] {
                self.vehicle(vehicle, &text, step.time).map_err(|m| ImportError::at(path, vehicle.offset, m))?;
            }
        }
        for (name, at) in closes {
            match self.open.pop() {
                Some(open) if open == name => {}
                open => {
                    let expected = open.map_or("no end tag".to_string(), |open| format!("</{open}>"));
                    return Err(ImportError::at(
                        path,
                        at,
                        format!("not well-formed XML: </{name}> where {expected} was expected"),
                    ));
                }
            }
        }
        self.open.extend(opens);
        self.root |= root;
        error.map_or(Ok(()), Err)
    }

    fn vehicle(&mut self, row: &VehicleRow, text: &str, time: f64) -> Result<(), String> {
        let id = &text[row.id.clone()];
        let track = match self.by_id.get(id) {
            Some(&track) => track,
            None => {
                self.tracks.push(Track {
                    source_id: id.to_string(),
                    class: text[row.class.clone()].to_string(),
                    length: row.length,
                    width: row.width,
                    points: Vec::new(),
                });
                self.last_step.push(0);
                self.headings.push(Vec::new());
                self.lanes.push(Vec::new());
                self.by_id.insert(id.to_string(), self.tracks.len() - 1);
                self.tracks.len() - 1
            }
        };
        if self.last_step[track] == self.steps {
            return Err(format!("vehicle {id:?} appears twice in the timestep at time {time}"));
        }
        self.last_step[track] = self.steps;
        self.tracks[track].points.push(Point { time, x: row.x, y: row.y });
        self.headings[track].push(row.heading);
        let lane = match &row.lane {
            None => NO_LANE,
            Some(name) => {
                let name = &text[name.clone()];
                match self.lane_index.get(name) {
                    Some(&lane) => lane,
                    None => {
                        let lane = self.lane_names.len() as u32;
                        self.lane_names.push(name.to_string());
                        self.lane_index.insert(name.to_string(), lane);
                        lane
                    }
                }
            }
        };
        self.lanes[track].push(lane);
        self.rows += 1;
        Ok(())
    }
}

/// The rows of one block of the FCD file `path` (a stretch that begins and
/// ends outside every element but those enclosing the timesteps).
fn parse_block(path: &Path, block: &Block, options: &FcdOptions) -> BlockRows {
    let mut rows = BlockRows::default();
    let mut reader = Reader::from_reader(block.bytes.as_slice());
    // End tags are matched here across blocks ([`State::join`]), not by the reader.
    (reader.config_mut().check_end_names, reader.config_mut().allow_unmatched_ends) = (false, true);
    let mut open: Vec<String> = Vec::new();
    // The time of the open timestep, if any.
    let mut step: Option<f64> = None;
    loop {
        let at = block.offset + reader.buffer_position();
        let fail = |message: String| Some(ImportError::at(path, at, message));
        let event = match reader.read_event() {
            Ok(event) => event,
            Err(e) => {
                let at = block.offset + reader.error_position();
                rows.error = Some(ImportError::at(path, at, format!("not well-formed XML: {e}")));
                break;
            }
        };
        match event {
            Event::Eof => break,
            Event::Start(ref element) | Event::Empty(ref element) => {
                let name = element.name().into_inner();
                match name {
                    "fcd-export" => rows.root = true,
                    "timestep" => match number_of(element, "time") {
                        Ok(time) => {
                            rows.steps.push(StepRow { time, offset: at, first_vehicle: rows.vehicles.len() });
                            step = matches!(event, Event::Start(_)).then_some(time);
                        }
                        Err(message) => {
                            rows.error = fail(message);
                            break;
                        }
                    },
                    "vehicle" => {
                        let row = match step {
                            None => Err("<vehicle> outside a <timestep>".to_string()),
                            Some(_) => vehicle_row(element, at, options, &mut rows.text),
                        };
                        match row {
                            Ok(row) => rows.vehicles.push(row),
                            Err(message) => {
                                rows.error = fail(message);
                                break;
                            }
                        }
                    }
                    _ => {}
                }
                if matches!(event, Event::Start(_)) {
                    open.push(name.to_string());
                }
            }
            Event::End(ref element) => {
                let name = element.name().into_inner();
                if name == "timestep" {
                    step = None;
                }
                match open.pop() {
                    Some(opened) if opened == name => {}
                    Some(opened) => {
                        rows.error = fail(format!("not well-formed XML: </{name}> where </{opened}> was expected"));
                        break;
                    }
                    None => rows.closes.push((name.to_string(), at)),
                }
            }
            _ => {}
        }
    }
    rows.opens = open;
    rows
}

/// An attribute's value, normalised as XML says (entities replaced, line
/// ends and tabs made spaces): borrowed where nothing needs it, the rule
/// for numbers and ids.
fn value_of<'a>(attribute: &quick_xml::events::attributes::Attribute<'a>) -> Result<Cow<'a, str>, quick_xml::Error> {
    let raw = &attribute.value;
    if raw.bytes().any(|b| matches!(b, b'&' | b'\t' | b'\n' | b'\r')) {
        attribute.normalized_value(quick_xml::XmlVersion::Implicit1_0)
    } else {
        Ok(raw.clone())
    }
}

/// Attribute `key` of `element` as a finite number (every attribute read,
/// so that a repeated or malformed one is refused).
fn number_of(element: &BytesStart<'_>, key: &str) -> Result<f64, String> {
    let name = element.name().into_inner();
    let mut found = None;
    for attribute in element.attributes() {
        let attribute = attribute.map_err(|e| format!("<{name}>: bad attribute: {e}"))?;
        if attribute.key.into_inner() == key {
            let value = value_of(&attribute).map_err(|e| format!("<{name}> attribute {key}: {e}"))?;
            found = Some(number(key, &value)?);
        }
    }
    found.ok_or_else(|| format!("<{name}> without its {key} attribute"))
}

fn number(key: &str, value: &str) -> Result<f64, String> {
    match value.trim().parse::<f64>() {
        Ok(number) if number.is_finite() => Ok(number),
        _ => Err(format!("attribute {key}=\"{value}\" is not a finite number")),
    }
}

/// A `<vehicle>` element at byte `offset`, its texts appended to `text`:
/// the box centre half a length behind SUMO's front bumper, the heading
/// counterclockwise from +x.
fn vehicle_row(
    element: &BytesStart<'_>,
    offset: u64,
    options: &FcdOptions,
    text: &mut String,
) -> Result<VehicleRow, String> {
    let mut keep = |value: &str| {
        text.push_str(value);
        text.len() - value.len()..text.len()
    };
    let (mut id, mut class, mut lane) = (None, None, None);
    let (mut x, mut y, mut angle, mut length, mut width) = (None, None, None, None, None);
    // The attributes read, one bit each: a vehicle's elements are many and
    // short, so these are checked for repeats, not all of them (quick-xml's
    // check allocates per element).
    let mut seen = 0u8;
    for attribute in element.attributes().with_checks(false) {
        let attribute = attribute.map_err(|e| format!("<vehicle>: bad attribute: {e}"))?;
        let key = attribute.key.into_inner();
        let Some(bit) = ["id", "type", "lane", "x", "y", "angle", "length", "width"].iter().position(|k| *k == key)
        else {
            continue;
        };
        if seen & 1 << bit != 0 {
            return Err(format!("<vehicle> attribute {key} given twice"));
        }
        seen |= 1 << bit;
        let value = value_of(&attribute).map_err(|e| format!("<vehicle> attribute {key}: {e}"))?;
        match key {
            "id" => id = Some(keep(&value)),
            "type" => class = Some(keep(&value)),
            "lane" => lane = Some(keep(&value)),
            "x" => x = Some(number(key, &value)?),
            "y" => y = Some(number(key, &value)?),
            "angle" => angle = Some(number(key, &value)?),
            "length" => length = Some(number(key, &value)?),
            _ => width = Some(number(key, &value)?),
        }
    }
    let id = id.ok_or("<vehicle> without an id")?;
    let needed = |value: Option<f64>, key: &str| value.ok_or_else(|| format!("<vehicle> without its {key} attribute"));
    let (x, y, angle) = (needed(x, "x")?, needed(y, "y")?, needed(angle, "angle")?);
    let length = length.unwrap_or(options.default_length);
    let width = width.unwrap_or(options.default_width);
    if !(length > 0.0 && width > 0.0) {
        return Err(format!("vehicle {:?}: length {length} and width {width} must be above 0 m", &text[id]));
    }
    let heading = (90.0 - angle).to_radians();
    let (x, y) = (x - length / 2.0 * heading.cos(), y - length / 2.0 * heading.sin());
    let class = class.unwrap_or(0..0);
    Ok(VehicleRow { id, class, lane, x, y, heading, length, width, offset })
}

/// Writes `data`'s frames as SUMO FCD XML at `out` (atomically): every
/// vehicle's front bumper, navigation angle, speed, size, class (its
/// source class, else its recorded style's name) and lane (SUMO's
/// `edge_index` form: `road_` and the lane's index, right to left; none
/// off every lane), positions to 1 µm (actions derived again at low speed
/// are that sensitive).
pub fn export(data: &Dataset, out: &Path) -> std::io::Result<()> {
    let vehicles = super::ExportedVehicles::new(data);
    let mut xml = BufWriter::new(AtomicFile::create(out)?);
    writeln!(xml, r#"<?xml version="1.0" encoding="UTF-8"?>"#)?;
    writeln!(xml, r#"<fcd-export>"#)?;
    for frame in &data.frames {
        writeln!(xml, r#"    <timestep time="{:.3}">"#, frame.time)?;
        for k in 0..frame.vehicle_id.len() {
            let id = frame.vehicle_id[k];
            let (length, width) = vehicles.size(id);
            let class = vehicles.label(id).map_or(String::new(), class_of);
            let class = quick_xml::escape::escape(class.as_str());
            let (x, y) = vehicles.front_bumper(frame, k);
            let angle = (90.0 - (frame.heading[k] as f64).to_degrees()).rem_euclid(360.0);
            let lane = frame
                .lane
                .get(k)
                .filter(|&&lane| lane >= 0)
                .map_or(String::new(), |lane| format!(r#" lane="road_{lane}""#));
            writeln!(
                xml,
                r#"        <vehicle id="{id}" x="{x:.6}" y="{y:.6}" angle="{angle:.6}" type="{class}" speed="{:.4}" length="{length:.3}" width="{width:.3}"{lane}/>"#,
                frame.speed[k]
            )?;
        }
        writeln!(xml, r#"    </timestep>"#)?;
    }
    writeln!(xml, r#"</fcd-export>"#)?;
    xml.into_inner().map_err(|e| e.into_error())?.commit()
}

/// A vehicle's class in an export: the source's, else its recorded style.
fn class_of(label: &pb::VehicleInfo) -> String {
    if !label.source_class.is_empty() {
        return label.source_class.clone();
    }
    crate::samples::recorded_style(label).map_or(String::new(), |style| style.name().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::import::{DEFAULT_SMOOTHING_PASSES, ImportOptions, build};
    use crate::{GenerateOptions, generate, read};
    use cusgail_sim::kinematics;
    use cusgail_sim::road::LaneKind;
    use cusgail_sim::scenario::Scenario;

    fn fcd(text: &str) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fcd.xml");
        std::fs::write(&path, text).unwrap();
        (dir, path)
    }

    #[test]
    fn the_front_bumper_and_navigation_angle_become_the_centre_and_heading() {
        let (_dir, path) = fcd(r#"<fcd-export>
<timestep time="0.00">
  <vehicle id="east" x="10" y="0" angle="90" type="car" speed="1"/>
  <vehicle id="north" x="0" y="10" angle="0" type="truck" speed="1" length="12" width="2.5"/>
  <person id="p" x="0" y="0" angle="0"/>
</timestep>
</fcd-export>"#);
        let parsed = parse(&[&path], &FcdOptions::default()).unwrap().parsed;
        assert_eq!(parsed.rows, 2);
        let [east, north] = &parsed.tracks[..] else { panic!("{:?}", parsed.tracks) };
        assert!((east.points[0].x - 7.5).abs() < 1e-12 && east.points[0].y.abs() < 1e-12);
        assert!(north.points[0].x.abs() < 1e-12 && (north.points[0].y - 4.0).abs() < 1e-12);
        assert_eq!((east.class.as_str(), east.length, east.width), ("car", 5.0, 1.8));
        assert_eq!((north.class.as_str(), north.length, north.width), ("truck", 12.0, 2.5));
    }

    #[test]
    fn bad_files_are_refused_naming_the_file_the_line_and_the_problem() {
        let cases = [
            (
                "<fcd-export>\n<timestep time=\"0\">\n<vehicle id=\"a\" x=\"abc\" y=\"0\" angle=\"0\"/>",
                "line 3",
                "x=\"abc\" is not a finite number",
            ),
            (
                "<fcd-export>\n<timestep time=\"1\">\n</timestep>\n<timestep time=\"0.5\">",
                "line 4",
                "time goes backwards",
            ),
            (
                "<fcd-export>\n<timestep time=\"0\">\n<vehicle id=\"a\" x=\"0\" y=\"0\" angle=\"0\"/>\n<vehicle id=\"a\" x=\"1\" y=\"0\" angle=\"0\"/>",
                "line 4",
                "appears twice",
            ),
            ("<fcd-export>\n<vehicle id=\"a\" x=\"0\" y=\"0\" angle=\"0\"/>", "line 2", "outside a <timestep>"),
            (
                "<fcd-export>\n<timestep time=\"0\">\n<vehicle id=\"a\" x=\"0\" angle=\"0\"/>",
                "line 3",
                "without its y attribute",
            ),
            ("<fcd-export>\n<timestep time=\"0\">\n</vehicle>", "line 3", "not well-formed XML"),
            ("<routes>\n</routes>", "fcd.xml", "not a SUMO FCD file"),
        ];
        for (text, place, problem) in cases {
            let (_dir, path) = fcd(text);
            let error = parse(&[&path], &FcdOptions::default()).unwrap_err().to_string();
            assert!(error.contains("fcd.xml") && error.contains(place) && error.contains(problem), "{text:?}: {error}");
        }
        let missing = parse(&[Path::new("/nonexistent/fcd.xml")], &FcdOptions::default()).unwrap_err().to_string();
        assert!(missing.contains("/nonexistent/fcd.xml"), "{missing}");
    }

    #[test]
    fn a_file_of_many_blocks_names_the_line_of_a_problem_in_a_later_block() {
        // About 15 MB: several blocks of `xml_blocks`.
        let mut text = String::from("<?xml version=\"1.0\"?>\n<fcd-export>\n");
        for step in 0..15_000 {
            let _ = writeln!(text, "  <timestep time=\"{:.1}\">", step as f64 * 0.1);
            for v in 0..10 {
                let _ = writeln!(
                    text,
                    r#"    <vehicle id="v{v}" x="{}.5" y="{v}" angle="90" speed="10" lane="e_{v}"/>"#,
                    step
                );
            }
            text.push_str("  </timestep>\n");
        }
        text.push_str("</fcd-export>\n");
        let lines = text.lines().count();
        let (_dir, path) = fcd(&text);
        let data = parse(&[&path], &FcdOptions::default()).unwrap();
        assert_eq!((data.parsed.rows, data.parsed.tracks.len()), (150_000, 10));
        assert!(
            data.parsed
                .tracks
                .iter()
                .all(|t| t.points.len() == 15_000 && t.points.windows(2).all(|w| w[1].time > w[0].time))
        );
        let line_of = |text: &str, needle: &str| text.lines().position(|l| l.contains(needle)).unwrap() + 1;
        let cases = [
            (
                text.replacen(r#"<vehicle id="v3" x="14000.5""#, r#"<vehicle id="v3" x="abc""#, 1),
                r#"id="v3" x="abc""#,
                "is not a finite number",
            ),
            (
                text.replacen(r#"<timestep time="1300.0">"#, r#"<timestep time="1.05">"#, 1),
                r#"time="1.05">"#,
                "time goes backwards",
            ),
            (
                text.replacen("</fcd-export>", "</timestep>\n</fcd-export>", 1),
                "</timestep>\n</fcd-export>",
                "not well-formed XML",
            ),
        ];
        for (bad, needle, problem) in cases {
            let (_dir, path) = fcd(&bad);
            let line = if needle.contains('\n') { lines } else { line_of(&bad, needle) };
            let error = parse(&[&path], &FcdOptions::default()).unwrap_err().to_string();
            assert!(error.contains(&format!("line {line}")) && error.contains(problem), "{problem}: {error}");
        }
    }

    /// Two lanes on two edges joined by a junction, as SUMO writes them:
    /// each vehicle goes from `e1_k` through `:j_k` to `e2_k`, the vehicles
    /// of lane 0 change to lane 1 for a while on `e2`.
    fn two_edges() -> String {
        let mut xml = String::from("<fcd-export>\n");
        for step in 0..120 {
            let time = step as f64;
            let _ = writeln!(xml, r#"<timestep time="{time:.1}">"#);
            for vehicle in 0..12 {
                let x = 20.0 * (time - 5.0 * vehicle as f64);
                if !(0.0..=1000.0).contains(&x) {
                    continue;
                }
                let mut index = vehicle % 2;
                if index == 0 && (700.0..800.0).contains(&x) {
                    index = 1;
                }
                let lane = match x {
                    x if x < 500.0 => format!("e1_{index}"),
                    x if x < 510.0 => format!(":j_{index}"),
                    _ => format!("e2_{index}"),
                };
                let y = 3.2 * index as f64;
                let _ = writeln!(
                    xml,
                    r#"<vehicle id="v{vehicle}" x="{:.2}" y="{y:.2}" angle="90.00" type="car" speed="20" lane="{lane}"/>"#,
                    x + 2.5
                );
            }
            xml.push_str("</timestep>\n");
        }
        xml.push_str("</fcd-export>\n");
        xml
    }

    #[test]
    fn a_road_is_fitted_to_the_lanes_sumo_names_on_every_edge() {
        let (_dir, path) = fcd(&two_edges());
        let data = parse(&[&path], &FcdOptions::default()).unwrap();
        let toml = data.fitted_road(&[&path]).unwrap();
        let road = Scenario::from_toml(&toml, "fitted").unwrap_or_else(|e| panic!("{e}\n{toml}")).road;
        let lanes: Vec<(&str, f64)> = road.lanes.iter().map(|l| (l.id.as_str(), l.center)).collect();
        let [(right, d0), (left, d1)] = lanes[..] else { panic!("{lanes:?}\n{toml}") };
        assert_eq!((right, left), ("e1_0", "e1_1"), "{toml}");
        assert!(((d1 - d0) - 3.2).abs() < 0.05, "{lanes:?}");
        assert!(road.lanes.iter().all(|l| l.from == 0.0 && l.to == road.length()), "{toml}");
        // The reference line runs along the road: a point of the right lane
        // 900 m along is 900 m along (the longest track started at x = 2.5,
        // its centre at 0).
        let (s, d) = road.reference.to_road(900.0, 0.0);
        assert!((s - 900.0).abs() < 0.1 && (d - d0).abs() < 0.05, "({s}, {d})");
        assert!(toml.contains("[start]") && (20.0..20.5).contains(&road.default_speed_limit), "{toml}");
    }

    #[test]
    fn a_road_is_not_fitted_without_lanes() {
        let (_dir, path) = fcd(&two_edges().replace(r#" lane=""#, r#" edge=""#));
        let data = parse(&[&path], &FcdOptions::default()).unwrap();
        let error = data.fitted_road(&[&path]).unwrap_err().to_string();
        assert!(error.contains("fcd.xml") && error.contains("no <vehicle> has a lane attribute"), "{error}");
    }

    /// Our own traffic on the curved `merge` road, exported as FCD: the
    /// road fitted to it has the three through lanes 3.75 m apart and the
    /// on-ramp as an acceleration lane where it is, and holds the traffic
    /// as the scenario's own road does.
    #[test]
    fn the_road_fitted_to_exported_traffic_is_the_road_it_drove_on() {
        let dir = tempfile::tempdir().unwrap();
        let (recorded, xml) = (dir.path().join("merge.mcap"), dir.path().join("merge.fcd.xml"));
        let scenario = Scenario::load("merge").unwrap();
        let options = GenerateOptions { minutes: 2.0, seed: 3, warmup_s: 60.0, scene: false };
        generate(&scenario, &options, &recorded, &mut |_| {}).unwrap();
        export(&read(&recorded).unwrap(), &xml).unwrap();
        let data = parse(&[&xml], &FcdOptions::default()).unwrap();
        let toml = data.fitted_road(&[&xml]).unwrap();
        let fitted = Scenario::from_toml(&toml, "fitted").unwrap_or_else(|e| panic!("{e}\n{toml}"));
        // The through lanes: those from the road's start (the shoulder,
        // from 900 m, is restricted, which the traffic does not show).
        let driving: Vec<f64> = (fitted.road.lanes.iter())
            .filter(|l| l.kind == LaneKind::Driving && l.from == 0.0)
            .map(|l| l.center)
            .collect();
        assert_eq!(driving.len(), 3, "{toml}");
        assert!(driving.windows(2).all(|w| (w[1] - w[0] - 3.75).abs() < 0.1), "{driving:?}");
        let ramp = fitted.road.lanes.iter().find(|l| l.kind == LaneKind::Acceleration).expect("the on-ramp");
        assert!((driving[0] - ramp.center - 3.75).abs() < 0.1, "{toml}");
        // The ramp ends 600 m after it starts (its vehicles thin out before
        // its end: they have merged).
        assert!(((ramp.to - ramp.from) - 600.0).abs() < 60.0, "{toml}");
        let kept = |scenario: &Scenario| {
            build(scenario, data.parsed.clone(), pb::Import::default(), &ImportOptions::default()).1
        };
        let (on_fitted, on_own) = (kept(&fitted), kept(&scenario));
        assert!(on_fitted.off_road.is_empty(), "{on_fitted}");
        assert!(on_fitted.vehicles as f64 >= 0.98 * on_own.vehicles as f64, "{on_fitted}\n{on_own}");
    }

    /// Our own traffic written as FCD and read back is the same traffic:
    /// positions within 1 cm, the same lanes and leaders, and the actions
    /// its positions give (the importer, by default, does not smooth exact
    /// positions, where the generator smooths once: those differ by up to
    /// 0.1 m/s² where a vehicle brakes hard).
    #[test]
    fn generated_traffic_exported_as_fcd_and_imported_again_keeps_its_trajectories() {
        let dir = tempfile::tempdir().unwrap();
        let (recorded, xml) = (dir.path().join("merge.mcap"), dir.path().join("merge.fcd.xml"));
        let scenario = Scenario::load("merge").unwrap();
        let options = GenerateOptions { minutes: 1.0, seed: 3, warmup_s: 60.0, scene: false };
        generate(&scenario, &options, &recorded, &mut |_| {}).unwrap();
        let original = read(&recorded).unwrap();
        export(&original, &xml).unwrap();
        let parsed = parse(&[&xml], &FcdOptions::default()).unwrap().parsed;
        assert!((parsed.source_dt - 0.1).abs() < 1e-9);
        let (imported, report) = build(&scenario, parsed, pb::Import::default(), &ImportOptions::default());
        // Only vehicles seen for under a second (entering or leaving as the
        // recording starts or ends) may be dropped.
        assert!(report.dropped.keys().all(|reason| reason == "shorter than 1 s"), "{report}");
        assert!(report.vehicles as f64 >= 0.95 * original.vehicles.len() as f64, "{report}");

        let source_of: HashMap<u32, u32> =
            imported.vehicles.iter().map(|v| (v.id, v.source_id.parse::<u32>().unwrap())).collect();
        // The actions of the recorded positions, derived without smoothing as the import does.
        let mut tracks: HashMap<u32, Vec<[f64; 2]>> = HashMap::new();
        for frame in &original.frames {
            for k in 0..frame.vehicle_id.len() {
                tracks.entry(frame.vehicle_id[k]).or_default().push([frame.x[k], frame.y[k]]);
            }
        }
        let derived: HashMap<u32, kinematics::DerivedMotion> =
            tracks.iter().map(|(&id, xy)| (id, kinematics::derive(xy, 0.1, DEFAULT_SMOOTHING_PASSES))).collect();
        let mut sample_of_track: HashMap<u32, usize> = HashMap::new();
        let frame_at: HashMap<i64, &pb::Frame> =
            imported.frames.iter().map(|f| ((f.time / 0.1).round() as i64, f)).collect();
        let (mut compared, mut same_leader) = (0, 0);
        for frame in &original.frames {
            let Some(again) = frame_at.get(&((frame.time / 0.1).round() as i64)) else { continue };
            let rows: HashMap<u32, usize> =
                (0..again.vehicle_id.len()).map(|k| (source_of[&again.vehicle_id[k]], k)).collect();
            for k in 0..frame.vehicle_id.len() {
                let sample = sample_of_track.entry(frame.vehicle_id[k]).or_default();
                let (recorded, own) = (&derived[&frame.vehicle_id[k]], *sample);
                *sample += 1;
                let Some(&j) = rows.get(&frame.vehicle_id[k]) else { continue };
                compared += 1;
                let moved = (frame.x[k] - again.x[j]).hypot(frame.y[k] - again.y[j]);
                assert!(moved < 0.01, "vehicle {} at {}: {moved} m away", frame.vehicle_id[k], frame.time);
                assert!((frame.s[k] - again.s[j]).abs() < 0.01 && (frame.d[k] - again.d[j]).abs() < 0.01);
                assert_eq!(frame.lane[k], again.lane[j]);
                // (Speeds are not compared: the recorded one is the simulation's
                // own, the imported one derived from the positions.)
                let (acceleration, yaw_rate) = (recorded.acceleration[own] as f32, recorded.yaw_rate[own] as f32);
                assert!(
                    (acceleration - again.acceleration[j]).abs() < 0.05,
                    "{acceleration} vs {}",
                    again.acceleration[j]
                );
                assert!(
                    (yaw_rate - again.yaw_rate[j]).abs() < 0.01,
                    "yaw {yaw_rate} vs {} at {} of {}: speed {}",
                    again.yaw_rate[j],
                    frame.time,
                    frame.vehicle_id[k],
                    frame.speed[k]
                );
                let leader = |id: u32| if id == 0 { 0 } else { source_of[&id] };
                same_leader += usize::from(frame.leader_id[k] == leader(again.leader_id[j]));
            }
        }
        assert!(compared > 10_000, "{compared} vehicle-frames compared");
        assert!(same_leader as f64 >= 0.99 * compared as f64, "{same_leader} of {compared} with the same leader");
    }
}
