//! Foxglove 3D scene of a recording: the road drawn once, then one entity
//! holding every vehicle (and signal head) per frame, replaced each frame, so
//! departed vehicles vanish without deletions. Data sets carry it on
//! [`topics::SCENE`]; [`SceneRecorder`] writes it alone (evaluation rollouts).

use cusgail_proto::foxglove::{
    Color, CubePrimitive, KeyValuePair, LinePrimitive, Point3, Pose, Quaternion, SceneEntity, SceneUpdate,
    TextPrimitive, Vector3, line_primitive,
};
use cusgail_proto::prost_types::{Duration, Timestamp};
use cusgail_sim::driver::Style;
use cusgail_sim::road::{LaneKind, LineColour, LineStyle, Road, SignalState};
use std::path::Path;

use crate::write::McapWriter;
use crate::{DatasetError, topics};

/// Frame of reference of every entity.
pub const FRAME_ID: &str = "road";
const SAMPLE_STEP_M: f64 = 5.0;
const DASH_M: f64 = 3.0;
const DASH_GAP_M: f64 = 9.0;

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

fn timestamp(time: f64) -> Option<Timestamp> {
    let nanos = (time * 1e9).round() as i64;
    Some(Timestamp { seconds: nanos.div_euclid(1_000_000_000), nanos: nanos.rem_euclid(1_000_000_000) as i32 })
}

fn yaw(heading: f64) -> Option<Quaternion> {
    let half = 0.5 * heading;
    Some(Quaternion { x: 0.0, y: 0.0, z: half.sin(), w: half.cos() })
}

fn point(road: &Road, s: f64, d: f64) -> Point3 {
    let (x, y) = road.reference.to_world(s, d);
    Point3 { x, y, z: 0.0 }
}

/// The road: every lane line as solid strips or dashes, restricted lanes
/// outlined in orange, and the signs as labels. Lifetime zero: it stays.
pub fn road_update(road: &Road, time: f64) -> SceneUpdate {
    let mut lines = Vec::new();
    for lane in &road.lanes {
        for (left, spans) in [(true, &lane.left_line), (false, &lane.right_line)] {
            let d = lane.center + if left { 0.5 } else { -0.5 } * lane.width;
            for span in spans {
                let color = match (lane.kind, span.colour) {
                    (LaneKind::Restricted, _) => rgba(1.0, 0.55, 0.1, 1.0),
                    (_, LineColour::Yellow) => rgba(1.0, 0.85, 0.1, 1.0),
                    (_, LineColour::White) => rgba(0.92, 0.92, 0.92, 1.0),
                };
                let (kind, points) = match span.style {
                    LineStyle::None => continue,
                    LineStyle::Dashed => {
                        let mut points = Vec::new();
                        let mut s = span.from;
                        while s < span.to {
                            points.push(point(road, s, d));
                            points.push(point(road, (s + DASH_M).min(span.to), d));
                            s += DASH_M + DASH_GAP_M;
                        }
                        (line_primitive::Type::LineList, points)
                    }
                    LineStyle::Solid | LineStyle::DoubleSolid => {
                        let n = ((span.to - span.from) / SAMPLE_STEP_M).ceil().max(1.0) as usize;
                        let points = (0..=n)
                            .map(|k| point(road, span.from + (span.to - span.from) * k as f64 / n as f64, d))
                            .collect();
                        (line_primitive::Type::LineStrip, points)
                    }
                };
                let thickness = if span.style == LineStyle::DoubleSolid { 0.3 } else { 0.15 };
                lines.push(LinePrimitive {
                    r#type: kind as i32,
                    pose: None,
                    thickness,
                    scale_invariant: false,
                    points,
                    color,
                    colors: vec![],
                    indices: vec![],
                });
            }
        }
    }
    let texts = road
        .signs
        .iter()
        .map(|sign| {
            let edge = road.lanes.iter().map(|l| l.center + 0.5 * l.width).fold(f64::MIN, f64::max);
            let p = point(road, sign.s, edge + 3.0);
            TextPrimitive {
                pose: Some(Pose { position: Some(Vector3 { x: p.x, y: p.y, z: 2.0 }), orientation: yaw(0.0) }),
                billboard: true,
                font_size: 14.0,
                scale_invariant: true,
                color: rgba(1.0, 1.0, 1.0, 1.0),
                text: format!("{:?}: {}", sign.class, sign.name),
            }
        })
        .collect();
    SceneUpdate {
        deletions: vec![],
        entities: vec![SceneEntity {
            timestamp: timestamp(time),
            frame_id: FRAME_ID.into(),
            id: "road".into(),
            lifetime: Some(Duration { seconds: 0, nanos: 0 }),
            frame_locked: false,
            metadata: vec![KeyValuePair { key: "length_m".into(), value: format!("{:.1}", road.length()) }],
            cubes: vec![],
            lines,
            texts,
        }],
    }
}

fn style_colour(style: Style, wrong_way: bool, controlled: bool) -> Option<Color> {
    if controlled {
        return rgba(1.0, 0.85, 0.0, 1.0);
    }
    if wrong_way {
        return rgba(0.9, 0.1, 0.9, 1.0);
    }
    match style {
        Style::Conservative => rgba(0.2, 0.75, 0.3, 1.0),
        Style::Normal => rgba(0.25, 0.5, 0.95, 1.0),
        Style::Aggressive => rgba(0.95, 0.25, 0.2, 1.0),
    }
}

/// One vehicle as the scene draws it.
pub struct VehicleBox {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub length: f64,
    pub width: f64,
    pub style: Style,
    pub wrong_way: bool,
    /// Driven by a policy.
    pub controlled: bool,
}

/// Every vehicle as a box coloured by style (green conservative, blue
/// normal, red aggressive, magenta wrong-way, yellow policy-controlled), and
/// signal heads by aspect.
pub fn traffic_update(road: &Road, time: f64, vehicles: impl Iterator<Item = VehicleBox>) -> SceneUpdate {
    let mut cubes: Vec<CubePrimitive> = vehicles
        .map(|v| CubePrimitive {
            pose: Some(Pose { position: Some(Vector3 { x: v.x, y: v.y, z: 0.75 }), orientation: yaw(v.heading) }),
            size: Some(Vector3 { x: v.length, y: v.width, z: 1.5 }),
            color: style_colour(v.style, v.wrong_way, v.controlled),
        })
        .collect();
    for signal in &road.signals {
        let color = match signal.state_at(time) {
            SignalState::Green => rgba(0.1, 0.9, 0.1, 1.0),
            SignalState::Yellow => rgba(1.0, 0.8, 0.0, 1.0),
            SignalState::Red => rgba(1.0, 0.0, 0.0, 1.0),
        };
        let pose = road.reference.pose_at(signal.s);
        for lane in road.lanes.iter().filter(|l| l.exists_at(signal.s)) {
            let (x, y) = road.reference.to_world(signal.s, lane.center);
            cubes.push(CubePrimitive {
                pose: Some(Pose { position: Some(Vector3 { x, y, z: 0.05 }), orientation: yaw(pose.heading) }),
                size: Some(Vector3 { x: 0.6, y: lane.width, z: 0.1 }),
                color,
            });
        }
    }
    SceneUpdate {
        deletions: vec![],
        entities: vec![SceneEntity {
            timestamp: timestamp(time),
            frame_id: FRAME_ID.into(),
            id: "traffic".into(),
            lifetime: Some(Duration { seconds: 0, nanos: 0 }),
            frame_locked: false,
            metadata: vec![],
            cubes,
            lines: vec![],
            texts: vec![],
        }],
    }
}

/// An MCAP file holding only the scene, on [`topics::SCENE`], written
/// atomically like a data set: the road once, then the traffic frame by frame.
pub struct SceneRecorder {
    writer: McapWriter,
    channel: u16,
}

impl SceneRecorder {
    /// Starts a recording at `path` (in place only once [`Self::finish`]ed)
    /// with `road` drawn at `time` (s).
    pub fn create(path: &Path, road: &Road, time: f64) -> Result<Self, DatasetError> {
        let mut writer = McapWriter::create(path)?;
        let channel = writer.channel(topics::SCENE, "foxglove.SceneUpdate")?;
        writer.write(channel, time, &road_update(road, time))?;
        Ok(Self { writer, channel })
    }

    /// Records one frame of traffic on `road` at `time` (s).
    pub fn frame(
        &mut self,
        road: &Road,
        time: f64,
        vehicles: impl Iterator<Item = VehicleBox>,
    ) -> Result<(), DatasetError> {
        self.writer.write(self.channel, time, &traffic_update(road, time, vehicles))
    }

    /// Completes the file and moves it into place.
    pub fn finish(self) -> Result<(), DatasetError> {
        self.writer.finish()
    }
}
