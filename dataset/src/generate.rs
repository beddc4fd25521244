//! Recording the built-in expert drivers into a data set.

use crate::scene::{VehicleBox, road_update, traffic_update};
use crate::write::{Channels, McapWriter};
use crate::{DatasetError, FORMAT_VERSION};
use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::driver::{Manoeuvre, Style};
use cusgail_sim::kinematics::{self, DEFAULT_SMOOTHING_PASSES};
use cusgail_sim::scenario::Scenario;
use cusgail_sim::traffic::{DT, DepartureReason, Simulation, Vehicle};
use std::path::Path;

#[derive(Clone, Debug)]
pub struct GenerateOptions {
    /// Recorded duration, minutes.
    pub minutes: f64,
    pub seed: u64,
    /// Simulated before recording starts, so the road is full, s.
    pub warmup_s: f64,
    /// Write the Foxglove scene channel (the bulk of the file).
    pub scene: bool,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        Self { minutes: 10.0, seed: 1, warmup_s: 120.0, scene: true }
    }
}

/// Where generation stands, for progress bars.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    pub phase: &'static str,
    pub done: u64,
    pub total: u64,
}

/// What a generation produced.
#[derive(Clone, Debug)]
pub struct Generated {
    pub frames: u64,
    pub vehicles: u64,
    pub bytes: u64,
}

/// One vehicle in one frame, as recorded.
struct Row {
    vehicle: u32,
    s: f64,
    d: f32,
    x: f64,
    y: f64,
    heading: f32,
    heading_to_lane: f32,
    speed: f32,
    lane: i32,
    manoeuvre: Manoeuvre,
    leader: u32,
    gap: f32,
    acceleration: f32,
    yaw_rate: f32,
}

/// A vehicle's labels, kept from its first recorded frame on.
struct Labels {
    info: pb::VehicleInfo,
    style: Style,
    wrong_way: bool,
}

fn labels_of(v: &Vehicle) -> Labels {
    let p = &v.params;
    Labels {
        info: pb::VehicleInfo {
            id: v.id,
            style: v.style as i32,
            rare_behaviours: v.rare.0 as u32,
            length: v.length as f32,
            width: v.width as f32,
            entered_at: v.entered_at,
            departed_at: 0.0,
            departure: pb::DepartureReason::RecordingEnded as i32,
            events: None,
            parameters: Some(pb::DriverParameters {
                speed_factor: p.speed_factor as f32,
                time_gap: p.time_gap as f32,
                min_gap: p.min_gap as f32,
                max_accel: p.max_accel as f32,
                comfort_decel: p.comfort_decel as f32,
                politeness: p.politeness as f32,
                change_threshold: p.change_threshold as f32,
                safe_decel: p.safe_decel as f32,
                lane_change_time: p.lane_change_time as f32,
            }),
            exit_lane: v.exit_lane.map_or(-1, |l| l as i32),
            ..Default::default()
        },
        style: v.style,
        wrong_way: v.wrong_way,
    }
}

fn close(labels: &mut Labels, v: &Vehicle, time: f64, reason: pb::DepartureReason) {
    let e = &v.events;
    labels.info.events = Some(pb::BehaviourCounts {
        lane_changes: e.lane_changes.into(),
        overtakes: e.overtakes.into(),
        cut_ins: e.cut_ins.into(),
        restricted_entries: e.restricted_entries.into(),
        red_light_runs: e.red_light_runs.into(),
    });
    labels.info.departed_at = time;
    labels.info.departure = reason as i32;
}

fn departure_reason(reason: DepartureReason) -> pb::DepartureReason {
    match reason {
        DepartureReason::ReachedEnd => pb::DepartureReason::ReachedEnd,
        DepartureReason::TookExit => pb::DepartureReason::TookExit,
        DepartureReason::Collision => pb::DepartureReason::Collision,
        DepartureReason::OffRoad => pb::DepartureReason::OffRoad,
    }
}

/// Simulates `scenario` with its expert drivers and writes the data set to
/// `out` (atomically). Same scenario, options and version: same bytes.
pub fn generate(
    scenario: &Scenario,
    options: &GenerateOptions,
    out: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<Generated, DatasetError> {
    crate::atomic::check_destination(out).map_err(|e| DatasetError::io(out, e))?;
    let steps = (options.minutes * 60.0 / DT).round() as u64;
    let mut sim = Simulation::new(scenario, options.seed);
    for _ in 0..(options.warmup_s / DT).round() as u64 {
        sim.step();
        sim.drain_departures().for_each(drop);
    }
    let start = sim.time();

    // Pass 1: simulate and record states and labels.
    let mut rows: Vec<Row> = Vec::new();
    let mut frame_starts: Vec<usize> = Vec::with_capacity(steps as usize + 1);
    let mut labels: Vec<Option<Labels>> = Vec::new();
    let road = sim.road().clone();
    for step in 0..steps {
        sim.step();
        for departure in sim.drain_departures() {
            if let Some(Some(l)) = labels.get_mut(departure.vehicle.id as usize) {
                close(l, &departure.vehicle, departure.time, departure_reason(departure.reason));
            }
        }
        frame_starts.push(rows.len());
        for (i, v) in sim.vehicles().iter().enumerate() {
            let id = v.id as usize;
            if labels.len() <= id {
                labels.resize_with(id + 1, || None);
            }
            labels[id].get_or_insert_with(|| labels_of(v));
            let m = &v.motion;
            let pose = road.reference.pose_at(m.s);
            let (x, y) = road.reference.to_world(m.s, m.d);
            let leader = sim.leader(i);
            rows.push(Row {
                vehicle: v.id,
                s: m.s,
                d: m.d as f32,
                x,
                y,
                heading: (pose.heading + m.heading) as f32,
                heading_to_lane: m.heading as f32,
                speed: m.speed as f32,
                lane: v.lane.map_or(-1, |l| l as i32),
                manoeuvre: v.manoeuvre,
                leader: leader.map_or(0, |l| sim.vehicles()[l.index as usize].id),
                gap: leader.map_or(0.0, |l| l.gap as f32),
                acceleration: 0.0,
                yaw_rate: 0.0,
            });
        }
        if step % 100 == 0 || step + 1 == steps {
            progress(Progress { phase: "simulating", done: step + 1, total: steps });
        }
    }
    frame_starts.push(rows.len());
    let end = sim.time();
    for v in sim.vehicles() {
        if let Some(Some(l)) = labels.get_mut(v.id as usize) {
            close(l, v, end, pb::DepartureReason::RecordingEnded);
        }
    }

    // Pass 2: derive every track's actions by inverse kinematics, as an
    // importer of real trajectories would.
    let mut tracks: Vec<Vec<u32>> = vec![Vec::new(); labels.len()];
    for (r, row) in rows.iter().enumerate() {
        tracks[row.vehicle as usize].push(r as u32);
    }
    let mut xy = Vec::new();
    for track in tracks.iter().filter(|t| !t.is_empty()) {
        xy.clear();
        xy.extend(track.iter().map(|&r| [rows[r as usize].x, rows[r as usize].y]));
        let derived = kinematics::derive(&xy, DT, DEFAULT_SMOOTHING_PASSES);
        for (k, &r) in track.iter().enumerate() {
            rows[r as usize].acceleration = derived.acceleration[k] as f32;
            rows[r as usize].yaw_rate = derived.yaw_rate[k] as f32;
        }
    }

    // Pass 3: write the file in time order.
    let mut writer = McapWriter::create(out)?;
    let channels = Channels::add(&mut writer)?;
    let info = pb::DatasetInfo {
        format_version: FORMAT_VERSION,
        scenario_name: scenario.name.clone(),
        scenario_toml: scenario.source.clone(),
        scenario_hash: scenario.source_hash(),
        seed: options.seed,
        dt: DT,
        duration: end - start,
        generator: concat!("cusgail-dataset ", env!("CARGO_PKG_VERSION"), " expert drivers (IDM + MOBIL)").into(),
        observation: Some(crate::observation_schema()),
        synthesis: None,
        import: None,
    };
    writer.write(channels.dataset, start, &info)?;
    if options.scene {
        writer.write(channels.scene, start, &road_update(&road, start))?;
    }
    let mut closing: Vec<&Labels> = labels.iter().flatten().collect();
    closing.sort_by(|a, b| a.info.departed_at.total_cmp(&b.info.departed_at).then(a.info.id.cmp(&b.info.id)));
    let mut next_closing = 0;
    let frames = frame_starts.len() - 1;
    for f in 0..frames {
        let time = start + (f + 1) as f64 * DT;
        let frame_rows = &rows[frame_starts[f]..frame_starts[f + 1]];
        writer.write(channels.frames, time, &frame_message(f as u64, time, frame_rows))?;
        if options.scene {
            let boxes = frame_rows.iter().map(|r| {
                let l = labels[r.vehicle as usize].as_ref().expect("every recorded vehicle has labels");
                VehicleBox {
                    x: r.x,
                    y: r.y,
                    heading: r.heading as f64,
                    length: l.info.length as f64,
                    width: l.info.width as f64,
                    style: l.style,
                    wrong_way: l.wrong_way,
                    controlled: false,
                }
            });
            writer.write(channels.scene, time, &traffic_update(&road, time, boxes))?;
        }
        while next_closing < closing.len() && closing[next_closing].info.departed_at <= time + 1e-9 {
            let l = closing[next_closing];
            writer.write(channels.vehicles, l.info.departed_at, &l.info)?;
            next_closing += 1;
        }
        if f % 200 == 0 || f + 1 == frames {
            progress(Progress { phase: "writing", done: f as u64 + 1, total: frames as u64 });
        }
    }
    for l in &closing[next_closing..] {
        writer.write(channels.vehicles, l.info.departed_at, &l.info)?;
    }
    writer.finish()?;
    let bytes = std::fs::metadata(out).map_err(|e| DatasetError::io(out, e))?.len();
    Ok(Generated { frames: frames as u64, vehicles: closing.len() as u64, bytes })
}

fn frame_message(index: u64, time: f64, rows: &[Row]) -> pb::Frame {
    pb::Frame {
        index,
        time,
        vehicle_id: rows.iter().map(|r| r.vehicle).collect(),
        s: rows.iter().map(|r| r.s).collect(),
        d: rows.iter().map(|r| r.d).collect(),
        x: rows.iter().map(|r| r.x).collect(),
        y: rows.iter().map(|r| r.y).collect(),
        heading: rows.iter().map(|r| r.heading).collect(),
        heading_to_lane: rows.iter().map(|r| r.heading_to_lane).collect(),
        speed: rows.iter().map(|r| r.speed).collect(),
        acceleration: rows.iter().map(|r| r.acceleration).collect(),
        yaw_rate: rows.iter().map(|r| r.yaw_rate).collect(),
        lane: rows.iter().map(|r| r.lane).collect(),
        manoeuvre: rows.iter().map(|r| r.manoeuvre as i32).collect(),
        leader_id: rows.iter().map(|r| r.leader).collect(),
        gap: rows.iter().map(|r| r.gap).collect(),
    }
}
