//! SUMO floating car data (`sumo --fcd-output`):
//! `<fcd-export><timestep time="T"><vehicle id x y angle type speed .../>`.
//!
//! Read element by element from a buffered stream, so a file of hundreds of
//! MB never sits in memory whole (only the tracks it holds do). SUMO's x, y
//! are the middle of the front bumper and its angle is in navigation
//! degrees (0 north, clockwise): the centre of the box, our reference point,
//! is half a length behind the bumper along the heading 90° − angle.
//! Lengths and widths come from the `length` and `width` attributes where
//! the output has them (`--fcd-output.attributes`), else from
//! [`FcdOptions`]. The `type` attribute (the vType) is the vehicle's class.
//! Several files are read as consecutive parts of one output: time must go
//! on increasing from one to the next. `person` and `container` elements
//! are skipped.

use super::{ImportError, Parsed, Point, Track};
use crate::Dataset;
use crate::atomic::AtomicFile;
use cusgail_proto::cusgail::v1 as pb;
use quick_xml::Reader;
use quick_xml::events::{BytesStart, Event};
use std::borrow::Cow;
use std::collections::HashMap;
use std::io::{BufReader, BufWriter, Write};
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

/// The tracks of the FCD files `paths`, in that order.
pub fn parse(paths: &[&Path], options: &FcdOptions) -> Result<Parsed, ImportError> {
    let mut state = State::default();
    for path in paths {
        state.file(path, options)?;
    }
    let State { tracks, rows, first_times, .. } = state;
    let source_dt = match first_times.as_slice() {
        [a, b] => b - a,
        _ => 0.0,
    };
    Ok(Parsed { tracks, rows, source_dt })
}

#[derive(Default)]
struct State {
    tracks: Vec<Track>,
    by_id: HashMap<String, usize>,
    /// Per track, the number of the timestep it was last seen in.
    last_step: Vec<u64>,
    /// Timesteps read (the current one's number).
    steps: u64,
    rows: usize,
    /// Times of the first two timesteps (the source's sample period).
    first_times: Vec<f64>,
    last_time: Option<f64>,
}

impl State {
    fn file(&mut self, path: &Path, options: &FcdOptions) -> Result<(), ImportError> {
        let file = std::fs::File::open(path).map_err(|e| ImportError::io(path, e))?;
        let mut reader = Reader::from_reader(BufReader::with_capacity(1 << 20, file));
        let mut buf = Vec::new();
        // Inside the root element; the time of the open timestep, if any.
        let (mut root, mut step): (bool, Option<f64>) = (false, None);
        loop {
            let at = reader.buffer_position();
            let event = match reader.read_event_into(&mut buf) {
                Ok(event) => event,
                Err(e) => {
                    return Err(ImportError::at(path, reader.error_position(), format!("not well-formed XML: {e}")));
                }
            };
            let here = |message: String| ImportError::at(path, at, message);
            match event {
                Event::Eof => break,
                Event::Start(ref element) | Event::Empty(ref element) => {
                    let empty = matches!(event, Event::Empty(_));
                    match element.name().as_ref() {
                        "fcd-export" => root = true,
                        "timestep" => {
                            let attributes = Attributes::of(element).map_err(here)?;
                            let time = attributes.number("time").map_err(here)?;
                            if let Some(previous) = self.last_time
                                && time <= previous
                            {
                                return Err(here(format!(
                                    "<timestep time=\"{time}\"> does not come after the previous one (time {previous}): time goes backwards"
                                )));
                            }
                            self.last_time = Some(time);
                            if self.first_times.len() < 2 {
                                self.first_times.push(time);
                            }
                            self.steps += 1;
                            step = (!empty).then_some(time);
                        }
                        "vehicle" => {
                            let Some(time) = step else {
                                return Err(here("<vehicle> outside a <timestep>".into()));
                            };
                            self.vehicle(element, time, options).map_err(here)?;
                        }
                        _ => {}
                    }
                }
                Event::End(ref element) if element.name().as_ref() == "timestep" => step = None,
                _ => {}
            }
            buf.clear();
        }
        if !root {
            return Err(ImportError::io(path, "no <fcd-export> element: not a SUMO FCD file"));
        }
        Ok(())
    }

    fn vehicle(&mut self, element: &BytesStart<'_>, time: f64, options: &FcdOptions) -> Result<(), String> {
        let attributes = Attributes::of(element)?;
        let id = attributes.text("id").ok_or("<vehicle> without an id")?;
        let (x, y) = (attributes.number("x")?, attributes.number("y")?);
        let angle = attributes.number("angle")?;
        let length = attributes.optional_number("length")?.unwrap_or(options.default_length);
        let width = attributes.optional_number("width")?.unwrap_or(options.default_width);
        if !(length > 0.0 && width > 0.0) {
            return Err(format!("vehicle {id:?}: length {length} and width {width} must be above 0 m"));
        }
        let track = match self.by_id.get(id) {
            Some(&track) => track,
            None => {
                self.tracks.push(Track {
                    source_id: id.to_string(),
                    class: attributes.text("type").unwrap_or_default().to_string(),
                    length,
                    width,
                    points: Vec::new(),
                });
                self.last_step.push(0);
                self.by_id.insert(id.to_string(), self.tracks.len() - 1);
                self.tracks.len() - 1
            }
        };
        if self.last_step[track] == self.steps {
            return Err(format!("vehicle {id:?} appears twice in the timestep at time {time}"));
        }
        self.last_step[track] = self.steps;
        let heading = (90.0 - angle).to_radians();
        let point = Point { time, x: x - length / 2.0 * heading.cos(), y: y - length / 2.0 * heading.sin() };
        self.tracks[track].points.push(point);
        self.rows += 1;
        Ok(())
    }
}

/// An element's attributes, unescaped (borrowed where nothing needs it).
struct Attributes<'a> {
    element: &'a str,
    all: Vec<(&'a str, Cow<'a, str>)>,
}

impl<'a> Attributes<'a> {
    fn of(element: &'a BytesStart<'a>) -> Result<Self, String> {
        let name = element.name().into_inner();
        let mut all = Vec::with_capacity(12);
        for attribute in element.attributes() {
            let attribute = attribute.map_err(|e| format!("<{name}>: bad attribute: {e}"))?;
            let key = attribute.key.into_inner();
            let value = (attribute.normalized_value(quick_xml::XmlVersion::Implicit1_0))
                .map_err(|e| format!("<{name}> attribute {key}: {e}"))?;
            all.push((key, value));
        }
        Ok(Self { element: name, all })
    }

    fn text(&self, key: &str) -> Option<&str> {
        self.all.iter().find(|(k, _)| *k == key).map(|(_, v)| v.as_ref())
    }

    fn optional_number(&self, key: &str) -> Result<Option<f64>, String> {
        self.text(key)
            .map(|value| match value.trim().parse::<f64>() {
                Ok(number) if number.is_finite() => Ok(number),
                _ => Err(format!("attribute {key}=\"{value}\" is not a finite number")),
            })
            .transpose()
    }

    fn number(&self, key: &str) -> Result<f64, String> {
        self.optional_number(key)?.ok_or_else(|| format!("<{}> without its {key} attribute", self.element))
    }
}

/// Writes `data`'s frames as SUMO FCD XML at `out` (atomically): every
/// vehicle's front bumper, navigation angle, speed, size and class (its
/// source class, else its recorded style's name), positions to 1 µm (actions derived again at low speed are that sensitive).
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
            writeln!(
                xml,
                r#"        <vehicle id="{id}" x="{x:.6}" y="{y:.6}" angle="{angle:.6}" type="{class}" speed="{:.4}" length="{length:.3}" width="{width:.3}"/>"#,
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
        let parsed = parse(&[&path], &FcdOptions::default()).unwrap();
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
        let parsed = parse(&[&xml], &FcdOptions::default()).unwrap();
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
