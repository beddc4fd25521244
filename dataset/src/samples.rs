//! Expert samples: every recorded vehicle-frame of a data set as the policy
//! would see it — the observation computed on the recorded scene, the action
//! derived by inverse kinematics, the driver classifier's style (0 where the
//! data set is not classified) and the CIL command —
//! for behaviour cloning, the discriminator and replay's expert table.
//! In a synthesized data set (DSD) only the rare samples are samples,
//! flagged `synthesized`; the traffic around them is scene context.

use crate::DatasetError;
use crate::read::Dataset;
use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::driver::Style;
use cusgail_sim::observation::{FEATURES, History, OBSERVATION_LEN, Terminal, observe, schema_hash};
use cusgail_sim::scenario::Scenario;
use cusgail_sim::traffic::{RecordedVehicle, Simulation};
use cusgail_sim::vehicle::Motion;
use std::collections::HashMap;

/// Samples per chunk.
const CHUNK_SAMPLES: usize = 4096;
/// Width of an action: (acceleration, yaw rate).
pub const ACTION_WIDTH: u32 = 2;

/// The layout header every stream of these samples opens with.
pub fn stream_header(history_frames: usize, table: &str) -> pb::StreamHeader {
    pb::StreamHeader {
        schema: Some(pb::ObservationSchema {
            features: FEATURES
                .iter()
                .map(|f| pb::ObservationFeature { name: f.name.into(), unit: f.unit.into(), group: f.group.into() })
                .collect(),
            history_frames: history_frames as u32,
            hash: schema_hash(),
        }),
        action_width: ACTION_WIDTH,
        sender: 0,
        table: table.into(),
    }
}

/// Expert samples of a data set, with `history_frames` stacked frames per
/// observation (1 = the current frame only).
pub fn expert_samples(
    data: &Dataset,
    origin: &str,
    history_frames: usize,
) -> Result<Vec<pb::TrajectoryChunk>, DatasetError> {
    let bad = |message: String| DatasetError::Format { path: origin.to_string(), message };
    if history_frames == 0 {
        return Err(bad("history_frames must be at least 1".into()));
    }
    let scenario = Scenario::from_toml(&data.info.scenario_toml, &format!("embedded in {origin}"))
        .map_err(|e| bad(e.to_string()))?;
    let labels: HashMap<u32, &pb::VehicleInfo> = data.vehicles.iter().map(|v| (v.id, v)).collect();
    let styles = data.classified_styles().unwrap_or_default();
    let synthesized = data.info.synthesis.is_some();
    // A track's last frame is the one before it departs, which is a step
    // before its recorded departure time (or the recording's last frame).
    let mut last_frame: HashMap<u32, usize> = HashMap::new();
    for (f, frame) in data.frames.iter().enumerate() {
        last_frame.extend(frame.vehicle_id.iter().map(|&id| (id, f)));
    }
    let mut sim = Simulation::new(&scenario, 0);
    let mut last_action: HashMap<u32, (f64, f64)> = HashMap::new();
    let mut histories: HashMap<u32, History> = HashMap::new();
    let width = history_frames * OBSERVATION_LEN;
    let mut frame_obs = vec![0.0f32; OBSERVATION_LEN];
    let mut stacked = vec![0.0f32; width];
    let mut chunks = Vec::new();
    let mut chunk = pb::TrajectoryChunk::default();
    for (f, frame) in data.frames.iter().enumerate() {
        let mut recorded = Vec::with_capacity(frame.vehicle_id.len());
        for k in 0..frame.vehicle_id.len() {
            let id = frame.vehicle_id[k];
            let label = labels
                .get(&id)
                .ok_or_else(|| bad(format!("frame {}: vehicle {id} has no /cusgail/vehicles record", frame.index)))?;
            let last_action = last_action.get(&id).copied().unwrap_or((0.0, 0.0));
            recorded.push(recorded_vehicle(frame, k, label, last_action, scenario.road.lanes.len()));
        }
        sim.replace_vehicles(frame.time, recorded);
        for k in 0..frame.vehicle_id.len() {
            let id = frame.vehicle_id[k];
            let label = labels[&id];
            if synthesized && label.synthesis == pb::SynthesisKind::Recorded as i32 {
                last_action.insert(id, (frame.acceleration[k] as f64, frame.yaw_rate[k] as f64));
                continue;
            }
            let last = last_frame[&id] == f;
            let reason = pb::DepartureReason::try_from(label.departure).unwrap_or(pb::DepartureReason::Unspecified);
            let terminal = Terminal {
                collision: last && reason == pb::DepartureReason::Collision,
                off_road: last && reason == pb::DepartureReason::OffRoad,
            };
            observe(&sim, k, terminal, &mut frame_obs);
            let history = histories.entry(id).or_insert_with(|| History::new(history_frames));
            history.push(&frame_obs);
            history.stacked(&mut stacked);
            chunk.observation.extend_from_slice(&stacked);
            chunk.action.extend([frame.acceleration[k], frame.yaw_rate[k]]);
            chunk.done.push(terminal.collision || terminal.off_road);
            chunk.truncated.push(last && !(terminal.collision || terminal.off_road));
            chunk.agent_id.push(id);
            chunk.episode_id.push(id as u64);
            chunk.style.push(styles.get(&id).copied().unwrap_or(0));
            let v = &sim.vehicles()[k];
            chunk.command.push(scenario.road.command(v.lane, v.motion.s) as u32);
            if synthesized {
                chunk.synthesized.push(true);
            }
            chunk.samples += 1;
            last_action.insert(id, (frame.acceleration[k] as f64, frame.yaw_rate[k] as f64));
            if last {
                histories.remove(&id);
                last_action.remove(&id);
            }
            if chunk.samples as usize == CHUNK_SAMPLES {
                chunks.push(std::mem::take(&mut chunk));
            }
        }
    }
    if chunk.samples > 0 {
        chunks.push(chunk);
    }
    Ok(chunks)
}

/// Vehicle `k` of a recorded frame as [`Simulation::replace_vehicles`] takes
/// it: `label` is its `/cusgail/vehicles` record, `last_action` the
/// (acceleration, yaw rate) of its previous frame (zero in its first) and
/// `lanes` the scenario's lane count. Expert samples and episode starts both
/// build scenes with it, so they see the same vehicles.
pub fn recorded_vehicle(
    frame: &pb::Frame,
    k: usize,
    label: &pb::VehicleInfo,
    (acceleration, yaw_rate): (f64, f64),
    lanes: usize,
) -> RecordedVehicle {
    let motion = Motion {
        s: frame.s[k],
        d: frame.d[k] as f64,
        heading: frame.heading_to_lane[k] as f64,
        speed: frame.speed[k] as f64,
        acceleration,
        yaw_rate,
    };
    labelled_vehicle(frame.vehicle_id[k], label, motion, frame.lane[k], lanes)
}

/// Vehicle `id` with its `/cusgail/vehicles` record `label`, moving as
/// `motion` in `lane` (-1: none) of a scenario of `lanes` lanes, as
/// [`Simulation::replace_vehicles`] takes it (the frames DSD and imports
/// write are built on scenes of it: [`frame_on_scene`]).
pub(crate) fn labelled_vehicle(
    id: u32,
    label: &pb::VehicleInfo,
    motion: Motion,
    lane: i32,
    lanes: usize,
) -> RecordedVehicle {
    RecordedVehicle {
        id,
        style: recorded_style(label).unwrap_or(Style::Normal),
        length: label.length as f64,
        width: label.width as f64,
        wrong_way: motion.heading.cos() < 0.0,
        lane: usize::try_from(lane).ok().filter(|&l| l < lanes),
        exit_lane: usize::try_from(label.exit_lane).ok().filter(|&l| l < lanes),
        motion,
    }
}

/// The style a `/cusgail/vehicles` record carries (the simulator's ground
/// truth, or an import's `--class-styles`), if any.
pub(crate) fn recorded_style(label: &pb::VehicleInfo) -> Option<Style> {
    Style::ALL.into_iter().find(|s| *s as i32 == label.style)
}

/// A vehicle of a frame being written: its id, its `/cusgail/vehicles`
/// record and its state (manoeuvre as the `Frame` column holds it).
pub(crate) struct FrameVehicle<'a> {
    pub id: u32,
    pub label: &'a pb::VehicleInfo,
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub motion: Motion,
    pub lane: i32,
    pub manoeuvre: i32,
}

/// The frame of `vehicles` at `time`, their leaders and gaps found on the
/// scene `sim` builds of them, as expert samples will see it (imports and
/// DSD write frames with it). `lanes` is the scenario's lane count.
pub(crate) fn frame_on_scene(
    sim: &mut Simulation,
    index: u64,
    time: f64,
    vehicles: &[FrameVehicle<'_>],
    lanes: usize,
) -> pb::Frame {
    sim.replace_vehicles(time, vehicles.iter().map(|v| labelled_vehicle(v.id, v.label, v.motion, v.lane, lanes)));
    let leaders: Vec<(u32, f32)> = (0..vehicles.len())
        .map(|k| sim.leader(k).map_or((0, 0.0), |l| (sim.vehicles()[l.index as usize].id, l.gap as f32)))
        .collect();
    pb::Frame {
        index,
        time,
        vehicle_id: vehicles.iter().map(|v| v.id).collect(),
        s: vehicles.iter().map(|v| v.motion.s).collect(),
        d: vehicles.iter().map(|v| v.motion.d as f32).collect(),
        x: vehicles.iter().map(|v| v.x).collect(),
        y: vehicles.iter().map(|v| v.y).collect(),
        heading: vehicles.iter().map(|v| v.heading as f32).collect(),
        heading_to_lane: vehicles.iter().map(|v| v.motion.heading as f32).collect(),
        speed: vehicles.iter().map(|v| v.motion.speed as f32).collect(),
        acceleration: vehicles.iter().map(|v| v.motion.acceleration as f32).collect(),
        yaw_rate: vehicles.iter().map(|v| v.motion.yaw_rate as f32).collect(),
        lane: vehicles.iter().map(|v| v.lane).collect(),
        manoeuvre: vehicles.iter().map(|v| v.manoeuvre).collect(),
        leader_id: leaders.iter().map(|l| l.0).collect(),
        gap: leaders.iter().map(|l| l.1).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{GenerateOptions, generate, read};

    #[test]
    fn every_vehicle_frame_becomes_one_finite_sample_with_its_action_and_labels() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.mcap");
        let options = GenerateOptions { minutes: 0.5, seed: 3, warmup_s: 60.0, scene: false };
        let scenario = Scenario::load("offramp").unwrap();
        generate(&scenario, &options, &path, &mut |_| {}).unwrap();
        let data = read(&path).unwrap();
        let history = 3;
        let chunks = expert_samples(&data, "d.mcap", history).unwrap();
        let total: usize = chunks.iter().map(|c| c.samples as usize).sum();
        let rows: usize = data.frames.iter().map(|f| f.vehicle_id.len()).sum();
        assert_eq!(total, rows);
        let first = &chunks[0];
        assert_eq!(first.observation.len(), first.samples as usize * history * OBSERVATION_LEN);
        assert!(chunks.iter().all(|c| c.observation.iter().all(|x| x.is_finite())));
        // The first sample is the first vehicle of the first frame.
        let frame = &data.frames[0];
        assert_eq!((first.action[0], first.action[1]), (frame.acceleration[0], frame.yaw_rate[0]));
        assert_eq!(first.agent_id[0], frame.vehicle_id[0]);
        // Unclassified data: no style; once classified, the classifier's.
        assert!(chunks.iter().flat_map(|c| &c.style).all(|&s| s == 0));
        let mut classified = data.clone();
        classified.styles = Some(crate::styles::fit(&data, "d.mcap", &Default::default()).unwrap());
        let styles = classified.classified_styles().unwrap();
        let chunks = expert_samples(&classified, "d.mcap", history).unwrap();
        for chunk in &chunks {
            assert!(chunk.agent_id.iter().zip(&chunk.style).all(|(id, &s)| styles[id] == s && (1..=3).contains(&s)));
        }
        let commands: std::collections::BTreeSet<u32> = chunks.iter().flat_map(|c| c.command.iter().copied()).collect();
        assert!(commands.len() >= 5, "the off-ramp's zones, ramp, signal and signs all appear: {commands:?}");
        // Every track ends exactly once, in its last frame: done for a collision
        // or leaving the road, truncated otherwise.
        let ends = chunks.iter().flat_map(|c| c.done.iter().zip(&c.truncated)).filter(|(d, t)| **d || **t).count();
        let tracks: std::collections::BTreeSet<u32> = data.frames.iter().flat_map(|f| f.vehicle_id.clone()).collect();
        assert_eq!(ends, tracks.len());
        assert!(chunks.iter().flat_map(|c| c.done.iter().zip(&c.truncated)).all(|(d, t)| !(*d && *t)));
        assert_eq!(stream_header(history, "expert").schema.unwrap().history_frames, 3);
    }
}
