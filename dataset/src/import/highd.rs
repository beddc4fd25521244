//! highD recordings: `XX_tracks.csv` with its `XX_tracksMeta.csv` and
//! `XX_recordingMeta.csv` beside it.
//!
//! - Time: frame / `frameRate` of the recording's meta (25 Hz in the
//!   published recordings, never assumed); [`super::build`] resamples to 10 Hz.
//! - Boxes: highD's x, y are the upper-left corner of the bounding box in
//!   image coordinates (y downwards), its `width` the extent along x (the
//!   vehicle's length) and `height` along y (its width): the centre is
//!   (x + width/2, y + height/2).
//! - Directions: a recording holds two carriageways. One data set per
//!   direction ([`Direction`]): each is turned so its traffic drives along
//!   +x with the carriageway's right edge (its outermost lane marking) at
//!   y = 0 and the left positive, as our roads are laid out.
//! - The road: a straight reference line as long as the recorded stretch,
//!   one lane between each pair of neighbouring markings of the
//!   direction (`upperLaneMarkings` / `lowerLaneMarkings`; outer lines
//!   solid, inner dashed), the recording's `speedLimit` (where it is −1,
//!   none, 130 km/h, the German advisory speed), an entry per lane with the
//!   flow of vehicles that appear there in the first 50 m, and the range of
//!   recorded vehicle sizes: a scenario TOML a person can read and fix.

use super::csv_table::{CsvTable, Record};
use super::fit::{FittedLane, road_length, write_entry, write_lanes, write_vehicle_sizes};
use super::{ImportError, Parsed, Point, Track, check_recording_span, time_span};
use std::collections::HashMap;
use std::fmt::Write;
use std::path::{Path, PathBuf};

/// The carriageway of a recording to import.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    /// `drivingDirection` 1: the upper lanes, driving towards −x.
    Upper,
    /// `drivingDirection` 2: the lower lanes, driving towards +x.
    Lower,
}

impl Direction {
    fn code(self) -> u32 {
        match self {
            Direction::Upper => 1,
            Direction::Lower => 2,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Direction::Upper => "upper",
            Direction::Lower => "lower",
        }
    }
}

/// One direction of a recording: its tracks and the road built for them.
pub struct Recording {
    pub parsed: Parsed,
    /// The road as a scenario TOML.
    pub road_toml: String,
}

/// Vehicles first seen this close to the road's start count as its entries' flow.
const ENTRY_ZONE_M: f64 = 50.0;
/// The speed limit where a recording has none (`speedLimit` −1): 130 km/h.
const ADVISORY_SPEED: f64 = 130.0 / 3.6;

/// Reads `tracks` (an `XX_tracks.csv`) and the two meta files beside it.
pub fn parse(tracks: &Path, direction: Direction) -> Result<Recording, ImportError> {
    let (tracks_meta, recording_meta) = meta_files(tracks)?;
    let recording = RecordingMeta::read(&recording_meta)?;
    let classes = vehicle_classes(&tracks_meta, direction)?;
    let markings = match direction {
        Direction::Upper => &recording.upper_markings,
        Direction::Lower => &recording.lower_markings,
    };
    if markings.len() < 2 {
        return Err(ImportError::io(
            &recording_meta,
            format!("{} lane markings of the {} carriageway: a lane needs two", markings.len(), direction.name()),
        ));
    }

    // Centres in image coordinates first: turning the upper carriageway
    // needs the recorded stretch's far end.
    let mut table = CsvTable::open(tracks)?;
    let [frame, id, x, y, width, height] =
        ["frame", "id", "x", "y", "width", "height"].map(|name| table.column(&[name]));
    let (frame, id, x, y, width, height) = (frame?, id?, x?, y?, width?, height?);
    let mut record = Record::new();
    let mut tracks_by_id: HashMap<u32, usize> = HashMap::new();
    let mut found: Vec<Track> = Vec::new();
    let (mut rows, mut far_end) = (0, 0.0f64);
    let mut last: Option<(u32, f64)> = None;
    while table.next(&mut record)? {
        rows += 1;
        let vehicle = table.number(&record, id)? as u32;
        let time = (table.number(&record, frame)? - 1.0) / recording.frame_rate;
        if let Some((previous, at)) = last
            && previous == vehicle
            && time <= at
        {
            return Err(table.bad(&record, format!("vehicle {vehicle}: frame {} does not come after its previous frame (time goes backwards, or a duplicate frame)", table.number(&record, frame)?)));
        }
        last = Some((vehicle, time));
        let (left, top, length, breadth) = (
            table.number(&record, x)?,
            table.number(&record, y)?,
            table.number(&record, width)?,
            table.number(&record, height)?,
        );
        far_end = far_end.max(left + length);
        let Some(class) = classes.get(&vehicle) else { continue };
        let track = *tracks_by_id.entry(vehicle).or_insert_with(|| {
            found.push(Track {
                source_id: vehicle.to_string(),
                class: class.clone(),
                length,
                width: breadth,
                points: Vec::new(),
            });
            found.len() - 1
        });
        found[track].points.push(Point { time, x: left + length / 2.0, y: top + breadth / 2.0 });
    }
    let outer = match direction {
        Direction::Upper => markings[0],
        Direction::Lower => markings[markings.len() - 1],
    };
    for point in found.iter_mut().flat_map(|t| t.points.iter_mut()) {
        (point.x, point.y) = match direction {
            Direction::Lower => (point.x, outer - point.y),
            Direction::Upper => (far_end - point.x, point.y - outer),
        };
    }
    check_recording_span(&found, &[tracks])?;
    let road_toml = road_toml(tracks, &recording, direction, markings, far_end, &found);
    Ok(Recording { parsed: Parsed { tracks: found, rows, source_dt: 1.0 / recording.frame_rate }, road_toml })
}

/// `XX_tracksMeta.csv` and `XX_recordingMeta.csv` beside `XX_tracks.csv`.
fn meta_files(tracks: &Path) -> Result<(PathBuf, PathBuf), ImportError> {
    let name = tracks.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    let Some(prefix) = name.strip_suffix("_tracks.csv") else {
        return Err(ImportError::io(tracks, "a highD recording is read from its XX_tracks.csv"));
    };
    let beside = |suffix: &str| tracks.with_file_name(format!("{prefix}_{suffix}"));
    let (meta, recording) = (beside("tracksMeta.csv"), beside("recordingMeta.csv"));
    for file in [&meta, &recording] {
        if !file.exists() {
            return Err(ImportError::io(file, "missing: highD's meta files sit beside XX_tracks.csv"));
        }
    }
    Ok((meta, recording))
}

struct RecordingMeta {
    id: String,
    frame_rate: f64,
    speed_limit: f64,
    /// Lateral positions (image y, m), increasing.
    upper_markings: Vec<f64>,
    lower_markings: Vec<f64>,
    duration: Option<f64>,
}

impl RecordingMeta {
    fn read(path: &Path) -> Result<Self, ImportError> {
        let mut table = CsvTable::open(path)?;
        let columns = [
            table.column(&["frameRate"])?,
            table.column(&["speedLimit"])?,
            table.column(&["upperLaneMarkings"])?,
            table.column(&["lowerLaneMarkings"])?,
        ];
        let (id, duration) = (table.optional_column(&["id"]), table.optional_column(&["duration"]));
        let mut record = Record::new();
        if !table.next(&mut record)? {
            return Err(ImportError::io(path, "no recording row under the header"));
        }
        let frame_rate = table.number(&record, columns[0])?;
        if frame_rate.is_nan() || frame_rate <= 0.0 {
            return Err(table.bad(&record, format!("frameRate {frame_rate}: must be above 0")));
        }
        let speed_limit = match table.number(&record, columns[1])? {
            limit if limit > 0.0 => limit,
            _ => ADVISORY_SPEED,
        };
        let markings = |column: usize| -> Result<Vec<f64>, ImportError> {
            let text = table.text(&record, column)?;
            let mut values = (text.split(';').filter(|v| !v.trim().is_empty()))
                .map(|v| {
                    v.trim().parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| {
                        table.bad(&record, format!("lane marking {v:?} is not a number (markings are `y;y;...`)"))
                    })
                })
                .collect::<Result<Vec<f64>, _>>()?;
            values.sort_by(f64::total_cmp);
            Ok(values)
        };
        Ok(Self {
            id: id.map_or(Ok(String::new()), |c| table.text(&record, c).map(str::to_string))?,
            frame_rate,
            speed_limit,
            upper_markings: markings(columns[2])?,
            lower_markings: markings(columns[3])?,
            duration: duration.map(|c| table.number(&record, c)).transpose()?,
        })
    }
}

/// Class (`Car`, `Truck`) of every vehicle driving in `direction`.
fn vehicle_classes(path: &Path, direction: Direction) -> Result<HashMap<u32, String>, ImportError> {
    let mut table = CsvTable::open(path)?;
    let (id, class, driving) =
        (table.column(&["id"])?, table.column(&["class"])?, table.column(&["drivingDirection"])?);
    let mut record = Record::new();
    let mut classes = HashMap::new();
    while table.next(&mut record)? {
        let code = table.number(&record, driving)?;
        if code != 1.0 && code != 2.0 {
            return Err(table.bad(&record, format!("drivingDirection {code}: must be 1 or 2")));
        }
        if code as u32 == direction.code() {
            let vehicle = table.number(&record, id)? as u32;
            if classes.insert(vehicle, table.text(&record, class)?.to_string()).is_some() {
                return Err(table.bad(&record, format!("vehicle {vehicle} is listed twice")));
            }
        }
    }
    Ok(classes)
}

/// The scenario TOML of the carriageway (see the module's documentation).
fn road_toml(
    tracks: &Path,
    recording: &RecordingMeta,
    direction: Direction,
    markings: &[f64],
    far_end: f64,
    found: &[Track],
) -> String {
    let outer = match direction {
        Direction::Upper => markings[0],
        Direction::Lower => markings[markings.len() - 1],
    };
    // Lanes right to left: (centre, width) in the turned frame.
    let mut lanes: Vec<(f64, f64)> =
        markings.windows(2).map(|w| (((w[0] + w[1]) / 2.0 - outer).abs(), w[1] - w[0])).collect();
    lanes.sort_by(|a, b| a.0.total_cmp(&b.0));
    let length = road_length(far_end);
    let duration = recording.duration.filter(|d| *d > 0.0).unwrap_or_else(|| time_span(found));
    let mut entering = vec![0usize; lanes.len()];
    for first in found.iter().filter_map(|t| t.points.first()).filter(|p| p.x < ENTRY_ZONE_M) {
        if let Some(lane) = lanes.iter().position(|&(centre, width)| (first.y - centre).abs() <= width / 2.0) {
            entering[lane] += 1;
        }
    }
    let mut toml = String::new();
    let name =
        format!("highd-{}-{}", if recording.id.is_empty() { "recording" } else { &recording.id }, direction.name());
    let _ = writeln!(
        toml,
        "# The {} carriageway of highD recording {}, built from its lane markings",
        direction.name(),
        tracks.display()
    );
    let _ = writeln!(toml, "# by `cusgail data import --format highd`: traffic along +x, the right edge at d = 0.");
    let _ = writeln!(toml, "name = {name:?}");
    let _ = writeln!(toml, "description = \"highD, {} lanes, {:.0} m\"", lanes.len(), length);
    let _ = writeln!(toml, "speed_limit = {:.2}", recording.speed_limit);
    let _ = writeln!(toml, "\n[[reference]]\nlength = {length:.1}");
    let fitted: Vec<FittedLane> = (lanes.iter().enumerate())
        .map(|(i, &(centre, width))| FittedLane {
            id: format!("lane_{i}"),
            kind: "driving",
            centre,
            width,
            from: None,
            to: None,
        })
        .collect();
    write_lanes(&mut toml, &fitted);
    for (i, &count) in entering.iter().enumerate().filter(|(_, c)| **c > 0) {
        write_entry(&mut toml, &format!("lane_{i}"), count, duration);
    }
    write_vehicle_sizes(&mut toml, found);
    toml
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::import::{ImportOptions, build};
    use cusgail_proto::cusgail::v1 as pb;
    use cusgail_sim::scenario::Scenario;

    const TRACKS_HEADER: &str = "frame,id,x,y,width,height,xVelocity,yVelocity,laneId";

    /// A recording at 25 Hz: vehicle 1 on the lower carriageway at 30 m/s
    /// (centre y 25.0, lane between markings 23.5 and 27.0), vehicle 2 on
    /// the upper one at 20 m/s towards −x.
    fn recording(dir: &Path, tracks: &str) -> PathBuf {
        std::fs::write(
            dir.join("07_recordingMeta.csv"),
            "id,frameRate,locationId,speedLimit,upperLaneMarkings,lowerLaneMarkings,duration\n7,25,2,-1.00,8.5;12.0;15.5,20.0;23.5;27.0,8\n",
        )
        .unwrap();
        std::fs::write(
            dir.join("07_tracksMeta.csv"),
            "id,width,height,class,drivingDirection\n1,4.5,2.0,Car,2\n2,12.0,2.5,Truck,1\n",
        )
        .unwrap();
        let path = dir.join("07_tracks.csv");
        std::fs::write(&path, tracks).unwrap();
        path
    }

    fn two_vehicles() -> String {
        let mut rows = vec![TRACKS_HEADER.to_string()];
        for frame in 1..=100 {
            let t = (frame - 1) as f64 / 25.0;
            rows.push(format!("{frame},1,{:.4},24.0,4.5,2.0,30,0,5", 10.0 + 30.0 * t));
        }
        for frame in 1..=100 {
            let t = (frame - 1) as f64 / 25.0;
            rows.push(format!("{frame},2,{:.4},9.0,12.0,2.5,-20,0,2", 300.0 - 20.0 * t));
        }
        rows.join("\n") + "\n"
    }

    #[test]
    fn each_carriageway_becomes_a_road_of_its_own_driven_along_x_at_ten_hertz() {
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), &two_vehicles());
        let lower = parse(&path, Direction::Lower).unwrap();
        assert_eq!(lower.parsed.source_dt, 0.04);
        let [car] = &lower.parsed.tracks[..] else { panic!("{:?}", lower.parsed.tracks) };
        assert_eq!((car.class.as_str(), car.length, car.width), ("Car", 4.5, 2.0));
        // Centre (x + 2.25, 24 + 1) with the right edge (27.0) at y = 0.
        assert!((car.points[0].x - 12.25).abs() < 1e-9 && (car.points[0].y - 2.0).abs() < 1e-9, "{:?}", car.points[0]);
        let road =
            Scenario::from_toml(&lower.road_toml, "fitted").unwrap_or_else(|e| panic!("{e}\n{}", lower.road_toml));
        let lanes: Vec<(f64, f64)> = road.road.lanes.iter().map(|l| (l.center, l.width)).collect();
        assert_eq!(lanes, [(1.75, 3.5), (5.25, 3.5)], "{}", lower.road_toml);
        assert!((road.road.default_speed_limit - 130.0 / 3.6).abs() < 0.01);
        let (data, report) = build(&road, lower.parsed, pb::Import::default(), &ImportOptions::default());
        assert_eq!(report.vehicles, 1, "{report}");
        assert_eq!(data.frames[0].time, 0.0);
        assert_eq!(data.frames.len(), 40, "3.96 s at 25 Hz: 0.0 to 3.9 s at 10 Hz");
        let middle = &data.frames[20];
        assert!((middle.speed[0] - 30.0).abs() < 1e-3 && middle.lane[0] == 0, "{middle:?}");

        let upper = parse(&path, Direction::Upper).unwrap();
        let [truck] = &upper.parsed.tracks[..] else { panic!("{:?}", upper.parsed.tracks) };
        // Turned: driving along +x, the centre 1.25 m left of the edge at 8.5 m.
        assert!(
            truck.points[1].x > truck.points[0].x && (truck.points[0].y - 1.75).abs() < 1e-9,
            "{:?}",
            truck.points[0]
        );
        assert!(Scenario::from_toml(&upper.road_toml, "fitted").is_ok(), "{}", upper.road_toml);
    }

    #[test]
    fn bad_recordings_are_refused_naming_the_file_the_line_and_the_problem() {
        let backwards = format!("{TRACKS_HEADER}\n2,1,10,24,4.5,2,30,0,5\n1,1,11,24,4.5,2,30,0,5\n");
        let short_row = format!("{TRACKS_HEADER}\n1,1,10,24\n");
        let cases =
            [(backwards, "07_tracks.csv: line 3", "time goes backwards"), (short_row, "line 2", "wrong column count")];
        for (text, place, problem) in cases {
            let dir = tempfile::tempdir().unwrap();
            let error = parse(&recording(dir.path(), &text), Direction::Lower).err().expect("refused").to_string();
            assert!(error.contains(place) && error.contains(problem), "{error}");
        }
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), &two_vehicles());
        std::fs::remove_file(dir.path().join("07_tracksMeta.csv")).unwrap();
        let error = parse(&path, Direction::Lower).err().expect("refused").to_string();
        assert!(error.contains("07_tracksMeta.csv") && error.contains("missing"), "{error}");
        let error = parse(&dir.path().join("tracks.csv"), Direction::Lower).err().expect("refused").to_string();
        assert!(error.contains("XX_tracks.csv"), "{error}");
    }
}
