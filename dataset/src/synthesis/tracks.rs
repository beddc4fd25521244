//! A data set's frames regrouped by vehicle: each track's rows in time
//! order, what synthesis reads and rewrites.

use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::driver::Manoeuvre;
use std::collections::{BTreeMap, HashMap};

/// One vehicle in one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Row {
    /// Index of the frame in the data set.
    pub frame: usize,
    pub time: f64,
    pub s: f64,
    pub d: f64,
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub heading_to_lane: f64,
    pub speed: f64,
    pub acceleration: f64,
    pub yaw_rate: f64,
    pub lane: i32,
    pub manoeuvre: Manoeuvre,
    pub leader: u32,
    pub gap: f64,
    /// The leader's speed in the same frame, if it has one.
    pub leader_speed: Option<f64>,
}

impl Row {
    pub fn of(frame: &pb::Frame, index: usize, k: usize) -> Self {
        Self {
            frame: index,
            time: frame.time,
            s: frame.s[k],
            d: frame.d[k] as f64,
            x: frame.x[k],
            y: frame.y[k],
            heading: frame.heading[k] as f64,
            heading_to_lane: frame.heading_to_lane[k] as f64,
            speed: frame.speed[k] as f64,
            acceleration: frame.acceleration[k] as f64,
            yaw_rate: frame.yaw_rate[k] as f64,
            lane: frame.lane[k],
            manoeuvre: u8::try_from(frame.manoeuvre[k]).ok().and_then(Manoeuvre::from_u8).unwrap_or_default(),
            leader: frame.leader_id[k],
            gap: frame.gap[k] as f64,
            leader_speed: None,
        }
    }
}

/// Every vehicle's rows, by id (ordered, so synthesis is deterministic).
#[derive(Clone, Debug, Default)]
pub struct Tracks(BTreeMap<u32, Vec<Row>>);

impl Tracks {
    pub fn of(frames: &[pb::Frame]) -> Self {
        let mut tracks: BTreeMap<u32, Vec<Row>> = BTreeMap::new();
        let mut speed_of: HashMap<u32, f64> = HashMap::new();
        for (f, frame) in frames.iter().enumerate() {
            speed_of.clear();
            speed_of.extend(frame.vehicle_id.iter().zip(&frame.speed).map(|(&id, &v)| (id, v as f64)));
            for (k, &id) in frame.vehicle_id.iter().enumerate() {
                let mut row = Row::of(frame, f, k);
                row.leader_speed = (row.leader != 0).then(|| speed_of.get(&row.leader).copied()).flatten();
                tracks.entry(id).or_default().push(row);
            }
        }
        Self(tracks)
    }

    #[cfg(test)]
    pub fn insert(&mut self, id: u32, rows: Vec<Row>) {
        self.0.insert(id, rows);
    }

    pub fn get(&self, id: u32) -> Option<&[Row]> {
        self.0.get(&id).map(Vec::as_slice)
    }

    pub fn iter(&self) -> impl Iterator<Item = (&u32, &Vec<Row>)> {
        self.0.iter()
    }
}
