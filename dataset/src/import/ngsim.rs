//! NGSIM trajectory CSVs (US-101, I-80, Lankershim, Peachtree): the
//! 18-column layout (Vehicle_ID, Frame_ID, Total_Frames, Global_Time,
//! Local_X, Local_Y, Global_X, Global_Y, v_Length, v_Width, v_Class, v_Vel,
//! v_Acc, Lane_ID, Preceding, Following, Space_Headway, Time_Headway) and
//! the extended 25-column one (with Location, O_Zone, D_Zone, Int_ID,
//! Section_ID, Direction, Movement). Columns are found by header name, in
//! any case; only Vehicle_ID, Frame_ID, Local_X, Local_Y, v_Length, v_Width
//! and v_Class are read (and Lane_ID and Location where present).
//!
//! - Units: feet converted to metres; time = Frame_ID × 0.1 s (10 Hz).
//! - Frame: the study area's local coordinates, Local_Y along the road and
//!   Local_X to the right of the left edge: x = Local_Y, y = −Local_X, so
//!   traffic drives along +x with the left positive, and lanes sit at
//!   negative d of a reference line on the left edge.
//! - Local_Y is the front bumper: the centre is half a length behind it
//!   along the track's own heading (from its positions 0.5 s either side).
//! - Rows may come in any order: each vehicle's are sorted by frame. Rows
//!   repeated exactly are dropped (counted); the same vehicle twice in a
//!   frame at different places is an error. An id reused by a later
//!   vehicle splits at the time gap ([`super::MAX_GAP_S`]).
//! - A file holding several locations (the combined download) needs
//!   `location` to pick one.
//! - The raw positions are noisy: their accelerations are unusable.
//!   [`DEFAULT_SMOOTHING_PASSES`] passes of kinematics' [1 2 1]/4 filter
//!   (a Gaussian of σ ≈ 0.45 s, about ±1.3 s of support) precede the actions
//!   and give the data set's positions.

use super::csv_table::{CsvTable, Record};
use super::fit::{RecordedLane, fit_lanes, road_length, road_tracks, write_entry, write_lanes};
use super::{ImportError, Parsed, Point, Track, check_recording_span, file_names, time_span};
use std::collections::{BTreeMap, HashMap};
use std::fmt::Write;
use std::path::Path;

const FOOT: f64 = 0.3048;
const FRAME_S: f64 = 0.1;
/// Passes of the [1 2 1]/4 filter for NGSIM positions (σ = √(40/2) frames):
/// on traffic with known actions and 0.5–2 ft of position noise, 40 passes
/// derive accelerations 2× closer to the truth than 20 and positions as close
/// (EXPERIMENTS.md, "NGSIM's smoothing", `python/smoothing_study.py`).
pub const DEFAULT_SMOOTHING_PASSES: usize = 40;
/// Below this speed (m/s) an NGSIM track's heading is held: the smoothed
/// noise of a vehicle standing in a queue still moves it by ~0.2 m/s in
/// random directions, which would make its yaw rate noise beyond the
/// action bounds (the tracks that queue were all dropped).
pub const STANDING_SPEED: f64 = 1.0;
/// Frames either side of a position whose difference gives its heading.
const HEADING_SPAN: usize = 5;
/// Least travel (m) over those frames that gives a heading: NGSIM's
/// positions err by about a foot, so a vehicle standing still seems to move
/// by up to a metre in any direction over them (2 m: once in 50 000 frames
/// at 1 ft of noise).
const HEADING_MIN_TRAVEL: f64 = 2.0;
/// Speed limit of the fitted road: 65 mph on the freeways (US-101, I-80),
/// 35 mph on the arterials (Lankershim, Peachtree).
const FREEWAY_LIMIT: f64 = 65.0 * 0.44704;
const ARTERIAL_LIMIT: f64 = 35.0 * 0.44704;

/// What an NGSIM file holds beyond its tracks.
pub struct NgsimData {
    pub parsed: Parsed,
    /// Exactly repeated rows that were dropped.
    pub duplicate_rows: usize,
    /// Per Lane_ID, the box centres recorded on it ([`Self::fitted_road`]).
    lanes: BTreeMap<i32, Vec<(f64, f64)>>,
    /// The fitted road's speed limit, m/s (freeway or arterial by location).
    limit: f64,
}

impl NgsimData {
    /// A straight road fitted to the recorded lanes (`super::fit::fit_lanes`:
    /// each Lane_ID a lane, 12 ft wide alone), the reference line on the left
    /// edge (Local_X = 0), so the local frame is the road frame: a scenario
    /// TOML. Only imports without `--road` need it.
    pub fn fitted_road(&self, paths: &[&Path]) -> String {
        fitted_road(paths, &self.lanes, &self.parsed.tracks, self.limit)
    }
}

struct Sample {
    frame: u64,
    x: f64,
    y: f64,
    lane: i32,
    /// Where its row is: the file's index in the paths, the byte offset.
    file: usize,
    offset: u64,
}

/// One vehicle's rows as read, in file order.
struct VehicleRows {
    id: String,
    class: String,
    length: f64,
    width: f64,
    samples: Vec<Sample>,
}

/// What a part of a file held.
#[derive(Default)]
struct PartRows {
    /// In order of their first row.
    vehicles: Vec<VehicleRows>,
    rows: usize,
    /// The first location it named, at which byte (files with a Location
    /// column read without `location`).
    location: Option<(String, u64)>,
}

/// Reads the NGSIM files `paths`, keeping only `location` where the file
/// names its locations. Each file is read in parts on all cores.
pub fn parse(paths: &[&Path], location: Option<&str>) -> Result<NgsimData, ImportError> {
    use rayon::prelude::*;
    let mut vehicles: BTreeMap<String, VehicleRows> = BTreeMap::new();
    let (mut rows, mut seen_location) = (0, None::<String>);
    for (file, path) in paths.iter().enumerate() {
        // Each part's rows (or its error) and whether it needs the csv crate.
        let read_in = |parts: Vec<CsvTable>| -> Vec<(Result<PartRows, ImportError>, bool)> {
            (parts.into_par_iter())
                .map(|mut table| {
                    let rows = read_part(&mut table, file, location);
                    (rows, table.needs_csv_crate())
                })
                .collect()
        };
        let tables = CsvTable::parts(path, rayon::current_num_threads())?;
        if let Some(wanted) = location
            && Columns::of(&tables[0])?.location.is_none()
        {
            return Err(ImportError::io(path, format!("--location {wanted}: the file has no Location column")));
        }
        let mut read = read_in(tables);
        if read.iter().any(|(_, needs_csv_crate)| *needs_csv_crate) {
            // A part stops at a quote (a quoted field may hold a comma or a
            // line end) or a lone `\r`: its rows and errors may be wrong.
            read = read_in(vec![CsvTable::open(path)?]);
        }
        // The first error in the file, whichever thread met it first.
        let parts: Vec<PartRows> = read.into_iter().map(|(rows, _)| rows).collect::<Result<_, _>>()?;
        for part in parts {
            rows += part.rows;
            if let Some((here, offset)) = part.location {
                match &seen_location {
                    Some(first) if !first.eq_ignore_ascii_case(&here) => {
                        return Err(ImportError::at(path, offset, two_locations(first, &here)));
                    }
                    Some(_) => {}
                    None => seen_location = Some(here.to_ascii_lowercase()),
                }
            }
            for vehicle in part.vehicles {
                match vehicles.get_mut(&vehicle.id) {
                    Some(known) => known.samples.extend(vehicle.samples),
                    None => {
                        vehicles.insert(vehicle.id.clone(), vehicle);
                    }
                }
            }
        }
    }
    // Each vehicle's track, its samples' Lane_IDs and its repeated rows.
    let read: Vec<_> =
        vehicles.into_values().collect::<Vec<_>>().into_par_iter().map(|vehicle| track_of(paths, vehicle)).collect();
    let read: Vec<(Track, Vec<i32>, usize)> = read.into_iter().collect::<Result<_, _>>()?;
    let duplicate_rows = read.iter().map(|(.., duplicates)| duplicates).sum();
    let mut lanes: BTreeMap<i32, Vec<(f64, f64)>> = BTreeMap::new();
    for (track, lane_ids, _) in &read {
        for (centre, &lane) in track.points.iter().zip(lane_ids) {
            if lane > 0 {
                lanes.entry(lane).or_default().push((centre.x, centre.y));
            }
        }
    }
    let tracks: Vec<Track> = read.into_iter().map(|(track, ..)| track).collect();
    check_recording_span(&tracks, paths)?;
    let limit = match seen_location.as_deref().or(location) {
        Some(place) if ["lankershim", "peachtree"].iter().any(|a| place.to_ascii_lowercase().contains(a)) => {
            ARTERIAL_LIMIT
        }
        _ => FREEWAY_LIMIT,
    };
    Ok(NgsimData { parsed: Parsed { tracks, rows, source_dt: FRAME_S }, duplicate_rows, lanes, limit })
}

/// The error of a file holding locations `first` and then `here`.
fn two_locations(first: &str, here: &str) -> String {
    format!("the file holds more than one location ({first}, {}): pick one with --location", here.to_ascii_lowercase())
}

/// The rows of one part of file number `file` (`table`), keeping only
/// `location` where the file names its locations.
fn read_part(table: &mut CsvTable, file: usize, location: Option<&str>) -> Result<PartRows, ImportError> {
    let columns = Columns::of(table)?;
    let mut part = PartRows::default();
    // Looked up on every row whose vehicle is not the last one's (every
    // row of a file in frame order): a fast hash.
    let mut index: rustc_hash::FxHashMap<String, usize> = Default::default();
    // Rows of one vehicle often come together: the last one's slot.
    let mut last: Option<usize> = None;
    // Per slot, the v_Length and v_Width fields of its first row.
    let mut sizes_read: Vec<[Vec<u8>; 2]> = Vec::new();
    let mut record = Record::new();
    while table.next(&mut record)? {
        part.rows += 1;
        if let Some(column) = columns.location {
            let here = table.text(&record, column)?;
            match (location, &part.location) {
                (Some(wanted), _) if !here.eq_ignore_ascii_case(wanted) => continue,
                (Some(_), _) => {}
                (None, Some((first, _))) if !first.eq_ignore_ascii_case(here) => {
                    return Err(table.bad(&record, two_locations(first, here)));
                }
                (None, Some(_)) => {}
                (None, None) => part.location = Some((here.to_ascii_lowercase(), table.offset(&record))),
            }
        }
        let number = |column: usize| table.number(&record, column);
        let frame = table.whole_number(&record, columns.frame)?;
        if frame < 0.0 || frame.fract() != 0.0 {
            return Err(table.bad(&record, format!("Frame_ID {frame} is not a frame number")));
        }
        let id = table.text(&record, columns.vehicle)?;
        let size = || -> Result<(f64, f64), ImportError> {
            let (length, width) = (number(columns.length)? * FOOT, number(columns.width)? * FOOT);
            if !(length > 0.0 && width > 0.0) {
                return Err(
                    table.bad(&record, format!("vehicle {id}: size {length:.2} × {width:.2} m must be above 0"))
                );
            }
            Ok((length, width))
        };
        let known = match last {
            Some(slot) if part.vehicles[slot].id == id => Some(slot),
            _ => index.get(id).copied(),
        };
        let size_fields = [table.field(&record, columns.length), table.field(&record, columns.width)];
        let slot = match known {
            Some(slot) => {
                // A vehicle's size is its first row's: a row that writes
                // another is checked, not used (most repeat the first).
                if size_fields != [&sizes_read[slot][0][..], &sizes_read[slot][1][..]] {
                    size()?;
                }
                slot
            }
            None => {
                let (length, width) = size()?;
                let class = match table.text(&record, columns.class)? {
                    "1" => "motorcycle".to_string(),
                    "2" => "auto".to_string(),
                    "3" => "truck".to_string(),
                    other => other.to_string(),
                };
                part.vehicles.push(VehicleRows { id: id.to_string(), class, length, width, samples: Vec::new() });
                sizes_read.push(size_fields.map(<[u8]>::to_vec));
                index.insert(id.to_string(), part.vehicles.len() - 1);
                part.vehicles.len() - 1
            }
        };
        last = Some(slot);
        let lane = match columns.lane {
            Some(column) => table.whole_number(&record, column)? as i32,
            None => 0,
        };
        let sample = Sample {
            frame: frame as u64,
            x: number(columns.local_y)? * FOOT,
            y: -number(columns.local_x)? * FOOT,
            lane,
            file,
            offset: table.offset(&record),
        };
        part.vehicles[slot].samples.push(sample);
    }
    Ok(part)
}

/// One vehicle's track (box centres in frame order, exactly repeated rows
/// dropped), the Lane_ID of each of its points and how many rows were
/// dropped; an error where it is in one frame twice at different places.
fn track_of(paths: &[&Path], vehicle: VehicleRows) -> Result<(Track, Vec<i32>, usize), ImportError> {
    let VehicleRows { id, class, length, width, mut samples } = vehicle;
    samples.sort_by_key(|s| s.frame);
    let mut kept: Vec<Sample> = Vec::with_capacity(samples.len());
    let mut duplicates = 0;
    for sample in samples {
        match kept.last() {
            Some(last) if last.frame == sample.frame => {
                if (last.x, last.y) != (sample.x, sample.y) {
                    let other = paths[last.file];
                    return Err(ImportError::at(
                        paths[sample.file],
                        sample.offset,
                        format!(
                            "vehicle {id} twice in frame {} at different places (also at line {} of {}): a duplicate id in a frame",
                            sample.frame,
                            super::line_of(other, last.offset),
                            other.display()
                        ),
                    ));
                }
                duplicates += 1;
            }
            _ => kept.push(sample),
        }
    }
    let points = centres_behind_bumper(&kept, length);
    let lanes = kept.iter().map(|s| s.lane).collect();
    Ok((Track { source_id: id, class, length, width, points }, lanes, duplicates))
}

struct Columns {
    vehicle: usize,
    frame: usize,
    local_x: usize,
    local_y: usize,
    length: usize,
    width: usize,
    class: usize,
    lane: Option<usize>,
    location: Option<usize>,
}

impl Columns {
    fn of(table: &CsvTable) -> Result<Self, ImportError> {
        Ok(Self {
            vehicle: table.column(&["Vehicle_ID"])?,
            frame: table.column(&["Frame_ID"])?,
            local_x: table.column(&["Local_X"])?,
            local_y: table.column(&["Local_Y"])?,
            length: table.column(&["v_Length"])?,
            width: table.column(&["v_Width"])?,
            class: table.column(&["v_Class"])?,
            lane: table.optional_column(&["Lane_ID"]),
            location: table.optional_column(&["Location"]),
        })
    }
}

/// The box centres of a front-bumper track: half a length back along the
/// heading of the positions [`HEADING_SPAN`] frames either side. Where the
/// vehicle moves less than [`HEADING_MIN_TRAVEL`] over that span (standing
/// in a queue, where the positions' noise would point anywhere), the heading
/// it last moved with is held (the next one before it first moves; along the
/// road, +x, if it never does).
fn centres_behind_bumper(samples: &[Sample], length: f64) -> Vec<Point> {
    let n = samples.len();
    let moving: Vec<Option<f64>> = (0..n)
        .map(|i| {
            let (a, b) = (&samples[i.saturating_sub(HEADING_SPAN)], &samples[(i + HEADING_SPAN).min(n - 1)]);
            let (dx, dy) = (b.x - a.x, b.y - a.y);
            (dx.hypot(dy) > HEADING_MIN_TRAVEL).then(|| dy.atan2(dx))
        })
        .collect();
    let mut held = moving.iter().flatten().next().copied().unwrap_or(0.0);
    (0..n)
        .map(|i| {
            if let Some(heading) = moving[i] {
                held = heading;
            }
            let s = &samples[i];
            Point {
                time: s.frame as f64 * FRAME_S,
                x: s.x - length / 2.0 * held.cos(),
                y: s.y - length / 2.0 * held.sin(),
            }
        })
        .collect()
}

/// [`NgsimData::fitted_road`] of `lanes` and `tracks`.
fn fitted_road(paths: &[&Path], lanes: &BTreeMap<i32, Vec<(f64, f64)>>, tracks: &[Track], limit: f64) -> String {
    let stretch = tracks.iter().flat_map(|t| t.points.iter().map(|p| p.x)).fold(0.0f64, f64::max);
    let length = road_length(stretch);
    let recorded = (lanes.iter())
        .map(|(id, points)| RecordedLane { name: format!("lane_{id}"), points: points.clone() })
        .collect();
    let on_road = tracks.iter().map(|t| t.points.iter().map(|p| (p.x, p.y)).collect()).collect();
    let (fitted, entering) = fit_lanes(recorded, &road_tracks(tracks, on_road), length, 12.0 * FOOT);
    let mut toml = String::new();
    let _ = writeln!(
        toml,
        "# Road fitted to the NGSIM lanes of {} by `cusgail data import --format ngsim`:",
        file_names(paths)
    );
    let _ = writeln!(toml, "# straight, the reference line on the left edge (Local_X = 0), lanes to its right.");
    let _ = writeln!(
        toml,
        "name = \"ngsim\"\ndescription = \"NGSIM, {} lanes, {length:.0} m\"\nspeed_limit = {limit:.2}",
        fitted.len()
    );
    let _ = writeln!(toml, "\n[[reference]]\nlength = {length:.1}");
    write_lanes(&mut toml, &fitted);
    let duration = time_span(tracks);
    for (lane, &count) in fitted.iter().zip(&entering).filter(|(_, count)| **count > 0) {
        write_entry(&mut toml, &lane.id, count, duration);
    }
    toml
}

/// Writes `data`'s frames as an NGSIM trajectory CSV (the 18-column
/// layout) at `out`, atomically: feet, front bumpers, Local_X to the right
/// of the reference line, Lane_ID = lane + 1 (0 off every lane), the leader
/// as Preceding, its gap as Space_Headway (and over the speed,
/// Time_Headway; 9999.99 with no leader or standing, as NGSIM writes).
pub fn export(data: &crate::Dataset, out: &Path) -> std::io::Result<()> {
    use std::io::Write as _;
    let vehicles = super::ExportedVehicles::new(data);
    let mut frames_of: HashMap<u32, usize> = HashMap::new();
    for frame in &data.frames {
        for &id in &frame.vehicle_id {
            *frames_of.entry(id).or_default() += 1;
        }
    }
    let mut csv = std::io::BufWriter::new(crate::atomic::AtomicFile::create(out)?);
    writeln!(csv, "{HEADER}")?;
    for frame in &data.frames {
        let frame_id = (frame.time / FRAME_S).round() as u64;
        for k in 0..frame.vehicle_id.len() {
            let id = frame.vehicle_id[k];
            let (length, width) = vehicles.size(id);
            let bumper = vehicles.front_bumper(frame, k);
            let speed = frame.speed[k] as f64;
            let (leader, gap) = (frame.leader_id[k], frame.gap[k] as f64);
            let time_headway = if leader != 0 && speed > 0.1 { gap / speed } else { 9999.99 };
            writeln!(
                csv,
                "{id},{frame_id},{},{},{:.4},{:.4},{:.4},{:.4},{:.3},{:.3},2,{:.4},{:.4},{},{leader},0,{:.3},{time_headway:.2}",
                frames_of[&id],
                (frame.time * 1000.0).round() as u64,
                -bumper.1 / FOOT,
                bumper.0 / FOOT,
                bumper.0 / FOOT,
                bumper.1 / FOOT,
                length / FOOT,
                width / FOOT,
                speed / FOOT,
                frame.acceleration[k] as f64 / FOOT,
                frame.lane[k] + 1,
                if leader != 0 { gap / FOOT } else { 0.0 },
            )?;
        }
    }
    csv.into_inner().map_err(|e| e.into_error())?.commit()
}

/// The header [`export`] writes: NGSIM's 18 columns.
const HEADER: &str = "Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y,Global_X,Global_Y,v_Length,v_Width,v_Class,v_Vel,v_Acc,Lane_ID,Preceding,Following,Space_Headway,Time_Headway";

#[cfg(test)]
mod tests {
    use super::*;
    use crate::import::{ImportOptions, build};
    use crate::{GenerateOptions, generate, read};
    use cusgail_proto::cusgail::v1 as pb;
    use cusgail_sim::scenario::Scenario;

    /// A lane that ends where its vehicles move over is an acceleration lane;
    /// one that ends where they leave the recording, an exit.
    #[test]
    fn a_fitted_lane_that_ends_is_an_acceleration_lane_or_an_exit_by_where_its_tracks_go() {
        let (through, merging, leaving) = (-1.875, -5.625, -9.375);
        let track = |id: usize, path: &dyn Fn(f64) -> Option<f64>| Track {
            source_id: id.to_string(),
            class: "2".into(),
            length: 4.5,
            width: 1.8,
            points: (0..=50)
                .filter_map(|i| {
                    let x = 10.0 * i as f64;
                    path(x).map(|y| Point { time: id as f64 + 0.5 * i as f64, x, y })
                })
                .collect(),
        };
        let mut tracks = Vec::new();
        for k in 0..10 {
            tracks.push(track(3 * k, &|_| Some(through)));
            tracks.push(track(3 * k + 1, &|x| Some(if x <= 280.0 { merging } else { through })));
            tracks.push(track(3 * k + 2, &|x| (x <= 300.0).then_some(leaving)));
        }
        let mut lanes: BTreeMap<i32, Vec<(f64, f64)>> = BTreeMap::new();
        for p in tracks.iter().flat_map(|t| &t.points) {
            let id = [(1, through), (2, merging), (3, leaving)].iter().find(|l| l.1 == p.y).unwrap().0;
            lanes.entry(id).or_default().push((p.x, p.y));
        }
        let toml = fitted_road(&[Path::new("t.csv")], &lanes, &tracks, 25.0);
        let road = Scenario::from_toml(&toml, "fitted").unwrap_or_else(|e| panic!("{e}\n{toml}")).road;
        let kind = |centre: f64| road.lanes.iter().find(|l| (l.center - centre).abs() < 0.1).unwrap().kind;
        use cusgail_sim::road::LaneKind;
        assert_eq!(kind(through), LaneKind::Driving, "{toml}");
        assert_eq!(kind(merging), LaneKind::Acceleration, "{toml}");
        assert_eq!(kind(leaving), LaneKind::Exit, "{toml}");
    }

    /// `data`'s straight first 650 m as NGSIM rows (by [`export`]),
    /// shuffled, with every 50th row repeated.
    fn as_ngsim(data: &crate::Dataset, dir: &Path) -> String {
        let exported = dir.join("exported.csv");
        export(data, &exported).unwrap();
        let text = std::fs::read_to_string(&exported).unwrap();
        let mut lines = text.lines();
        let header = lines.next().unwrap().to_string();
        // Local_Y (column 6) in feet: the bumper within 650 m.
        let mut rows: Vec<String> = lines
            .filter(|l| l.split(',').nth(5).unwrap().parse::<f64>().unwrap() * FOOT <= 650.0)
            .map(str::to_string)
            .collect();
        let repeated: Vec<String> = rows.iter().step_by(50).cloned().collect();
        rows.extend(repeated);
        // A fixed shuffle: rows in any order.
        let n = rows.len();
        for i in 0..n {
            rows.swap(i, (i * 7919 + 13) % n);
        }
        format!("{header}\n{}\n", rows.join("\n"))
    }

    #[test]
    fn a_recording_over_a_day_long_is_refused_before_its_frames_are_built() {
        // Two vehicles of 10 s each, the second 10⁸ frames (116 days) after
        // the first: building every frame in between would take 2.4 GB for
        // the frames' index alone.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("far.csv");
        let mut text = format!("{HEADER}\n");
        for (id, first) in [(1u64, 1u64), (2, 100_000_001)] {
            for k in 0..100 {
                let (frame, y) = (first + k, 100.0 + 4.0 * k as f64);
                text.push_str(&format!("{id},{frame},100,{},6,{y},6,{y},15,6,2,0,0,1,0,0,0,0\n", frame * 100));
            }
        }
        std::fs::write(&path, text).unwrap();
        let error = parse(&[&path], None).err().expect("refused").to_string();
        assert!(
            error.contains("far.csv") && error.contains("vehicle 1 at") && error.contains("vehicle 2 at"),
            "{error}"
        );
        assert!(error.contains("at most 24 h"), "{error}");
    }

    #[test]
    fn a_vehicle_standing_in_a_queue_under_a_foot_of_noise_is_kept_and_stands_still() {
        // Two lanes, 60 s: a car standing at Local_Y 500 ft in lane 1, a car
        // driving by at 40 ft/s in lane 2, both measured with ~1 ft of noise.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("queue.csv");
        let noise = |k: u64, axis: u64| ((k * 7919 + axis * 104_729) % 1000) as f64 / 1000.0 * 3.4 - 1.7;
        let mut text = format!("{HEADER}\n");
        for k in 0..600u64 {
            let frame = k + 1;
            for (id, lane, x, y) in [(1, 1, 6.0, 500.0), (2, 2, 18.0, 100.0 + 4.0 * k as f64)] {
                let (x, y) = (x + noise(k + id, 0), y + noise(k + id, 1));
                text.push_str(&format!(
                    "{id},{frame},600,{},{x:.3},{y:.3},{x:.3},{y:.3},15,6,2,0,0,{lane},0,0,0,0\n",
                    frame * 100
                ));
            }
        }
        std::fs::write(&path, text).unwrap();
        let ngsim = parse(&[&path], None).unwrap();
        let road = Scenario::from_toml(&ngsim.fitted_road(&[&path]), "fitted").unwrap();
        let options = ImportOptions {
            smoothing_passes: DEFAULT_SMOOTHING_PASSES,
            standing_speed: STANDING_SPEED,
            ..ImportOptions::default()
        };
        let (imported, report) = build(&road, ngsim.parsed, pb::Import::default(), &options);
        assert!(report.dropped.is_empty(), "{report}");
        let standing = imported.vehicles.iter().find(|v| v.source_id == "1").expect("the standing car").id;
        let column = |f: &pb::Frame| f.vehicle_id.iter().position(|&id| id == standing).unwrap();
        for frame in &imported.frames {
            let k = column(frame);
            // Before: its noisy bumper turned the box centre every which way.
            assert_eq!(frame.yaw_rate[k], 0.0, "at {}", frame.time);
            assert!(
                frame.acceleration[k].abs() < 1.5 && frame.speed[k] < STANDING_SPEED as f32,
                "at {}: {} m/s, {} m/s²",
                frame.time,
                frame.speed[k],
                frame.acceleration[k]
            );
        }
    }

    #[test]
    fn ngsim_rows_in_any_order_come_back_as_the_traffic_they_recorded_on_a_fitted_road() {
        let dir = tempfile::tempdir().unwrap();
        let (recorded, csv) = (dir.path().join("merge.mcap"), dir.path().join("trajectories.csv"));
        let options = GenerateOptions { minutes: 1.0, seed: 3, warmup_s: 60.0, scene: false };
        generate(&Scenario::load("merge").unwrap(), &options, &recorded, &mut |_| {}).unwrap();
        let original = read(&recorded).unwrap();
        std::fs::write(&csv, as_ngsim(&original, dir.path())).unwrap();

        let ngsim = parse(&[&csv], None).unwrap();
        assert!(ngsim.duplicate_rows > 100, "{}", ngsim.duplicate_rows);
        let road_toml = ngsim.fitted_road(&[&csv]);
        let road = Scenario::from_toml(&road_toml, "fitted").unwrap_or_else(|e| panic!("{e}\n{road_toml}"));
        // merge's ramp (from 300 m) and its three main lanes.
        let mut centres: Vec<f64> = road.road.lanes.iter().map(|l| l.center).collect();
        centres.sort_by(f64::total_cmp);
        for (fitted, true_centre) in centres.iter().zip([-1.875, 1.875, 5.625, 9.375]) {
            assert!((fitted - true_centre).abs() < 0.3, "{centres:?}\n{road_toml}");
        }
        let ramp = road.road.lanes.iter().find(|l| (l.center + 1.875).abs() < 0.3).unwrap();
        assert!((ramp.from - 300.0).abs() < 20.0, "ramp from {}", ramp.from);
        // The carriageway's edges are solid, the lines between lanes dashed.
        let style = |lane: &cusgail_sim::road::Lane, left: bool| lane.line_at(left, 400.0).map(|l| l.style);
        let leftmost = road.road.lanes.iter().max_by(|a, b| a.center.total_cmp(&b.center)).unwrap();
        use cusgail_sim::road::LineStyle::{Dashed, Solid};
        assert_eq!((style(ramp, false), style(ramp, true)), (Some(Solid), Some(Dashed)), "{road_toml}");
        assert_eq!((style(leftmost, false), style(leftmost, true)), (Some(Dashed), Some(Solid)), "{road_toml}");

        // Unsmoothed: the conversion alone (the smoothing of noisy NGSIM
        // positions would round off these exact ones by up to ~0.5 m where
        // vehicles brake hard: python/smoothing_study.py measures it on noisy copies).
        let options = ImportOptions { smoothing_passes: 0, ..ImportOptions::default() };
        let (imported, report) = build(&road, ngsim.parsed, pb::Import::default(), &options);
        assert!(report.dropped.keys().all(|reason| reason == "shorter than 1 s"), "{report}");
        let source_of: HashMap<u32, u32> =
            imported.vehicles.iter().map(|v| (v.id, v.source_id.parse::<u32>().unwrap())).collect();
        let at: HashMap<(i64, u32), (f64, f64)> = (imported.frames.iter())
            .flat_map(|f| {
                let k = (f.time / 0.1).round() as i64;
                (0..f.vehicle_id.len()).map(move |j| ((k, f.vehicle_id[j]), (f.x[j], f.y[j])))
            })
            .map(|((k, id), xy)| ((k, source_of[&id]), xy))
            .collect();
        let mut offs = Vec::new();
        for frame in &original.frames {
            let k = (frame.time / 0.1).round() as i64;
            for j in 0..frame.vehicle_id.len() {
                let Some(&(x, y)) = at.get(&(k, frame.vehicle_id[j])) else { continue };
                offs.push((frame.x[j] - x).hypot(frame.y[j] - y));
            }
        }
        assert!(offs.len() > 5_000, "{} compared", offs.len());
        offs.sort_by(f64::total_cmp);
        // The centre comes from the bumper along the heading of the track over
        // ±0.5 s, a few cm off in lane changes.
        let (p99, max) = (offs[offs.len() * 99 / 100], offs[offs.len() - 1]);
        assert!(p99 < 0.03 && max < 0.08, "positions off by {p99} m (99th percentile), {max} m at most");
    }

    /// A cut between parts that falls inside a quoted field holding a line
    /// end makes the file be read whole, not refused.
    #[test]
    fn a_quoted_line_end_where_the_file_is_cut_is_read_as_part_of_its_field() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("quoted.csv");
        // Rows of one length; an odd count puts the two-part cut's search
        // in the middle row, whose class is quoted and holds a line end in
        // its second half.
        let row = |id: usize, class: &str| {
            format!("{id:06},{},0,0,5,{:08.1},0,0,15,6,{class},0,0,1,0,0,0,0\n", id % 7 + 1, id as f64)
        };
        let rows = 150_001;
        let mut text = format!("{HEADER}\n");
        for i in 0..rows {
            text.push_str(&row(i, if i == rows / 2 { "\"2\n22222222222222\"" } else { "222222222222222222" }));
        }
        assert!(text.len() > 9 << 20, "two parts");
        std::fs::write(&path, &text).unwrap();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let data = pool.install(|| parse(&[path.as_path()], None)).unwrap();
        assert_eq!(data.parsed.rows, rows);
        let quoted = data.parsed.tracks.iter().find(|t| t.source_id == format!("{:06}", rows / 2)).unwrap();
        assert_eq!(quoted.class, "2\n22222222222222");
    }

    #[test]
    fn bad_ngsim_files_are_refused_naming_the_file_the_line_and_the_problem() {
        let row = |id: u32, frame: u32, x: &str| format!("{id},{frame},0,0,{x},100,0,0,15,6,2,0,0,1,0,0,0,0");
        let cases = [
            (format!("{HEADER}\n{}\n1,2,3\n", row(1, 1, "5")), "line 3", "wrong column count"),
            (
                format!("{HEADER}\n{}\n{}\n", row(1, 1, "5"), row(1, 2, "five")),
                "line 3",
                "column `Local_X`: \"five\" is not a finite number",
            ),
            (format!("{HEADER}\n{}\n{}\n", row(1, 1, "5"), row(1, 1, "6")), "line 3", "twice in frame 1"),
            ("Vehicle_ID,Frame_ID\n1,1\n".to_string(), "line 1", "no column `Local_X`"),
            (String::new(), "trajectories.csv", "no header row"),
        ];
        for (text, place, problem) in cases {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("trajectories.csv");
            std::fs::write(&path, &text).unwrap();
            let error = parse(&[&path], None).err().expect("refused").to_string();
            assert!(
                error.contains("trajectories.csv") && error.contains(place) && error.contains(problem),
                "{text:?}: {error}"
            );
        }
    }

    #[test]
    fn a_file_of_several_locations_needs_one_picked() {
        let header = format!("{HEADER},Location");
        let row = |id: u32, place: &str| format!("{id},1,0,0,5,100,0,0,15,6,2,0,0,1,0,0,0,0,{place}");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("all.csv");
        std::fs::write(&path, format!("{header}\n{}\n{}\n", row(1, "us-101"), row(2, "i-80"))).unwrap();
        let error = parse(&[&path], None).err().expect("refused").to_string();
        assert!(error.contains("line 3") && error.contains("--location"), "{error}");
        let picked = parse(&[&path], Some("I-80")).unwrap();
        assert_eq!(picked.parsed.tracks.iter().map(|t| t.source_id.as_str()).collect::<Vec<_>>(), ["2"]);
    }
}
