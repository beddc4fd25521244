//! MCAP writing: data sets with their channels, and scene recordings,
//! each file written atomically ([`crate::atomic`]).

use crate::atomic::AtomicFile;
use crate::samples::recorded_style;
use crate::scene::{VehicleBox, road_update, traffic_update};
use crate::{DatasetError, topics};
use cusgail_proto::DESCRIPTORS;
use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::driver::Style;
use cusgail_sim::road::Road;
use std::collections::{BTreeMap, HashMap};
use std::io::BufWriter;
use std::path::Path;

/// Channel ids of the data-set topics.
pub(crate) struct Channels {
    pub dataset: u16,
    pub frames: u16,
    pub vehicles: u16,
    pub scene: u16,
}

impl Channels {
    /// Adds the data-set channels to `writer`.
    pub fn add(writer: &mut McapWriter) -> Result<Self, DatasetError> {
        Ok(Self {
            dataset: writer.channel(topics::DATASET, "cusgail.v1.DatasetInfo")?,
            frames: writer.channel(topics::FRAMES, "cusgail.v1.Frame")?,
            vehicles: writer.channel(topics::VEHICLES, "cusgail.v1.VehicleInfo")?,
            scene: writer.channel(topics::SCENE, "foxglove.SceneUpdate")?,
        })
    }
}

/// An MCAP file that appears at its destination only in [`Self::finish`];
/// dropped unfinished, it leaves the destination untouched.
pub(crate) struct McapWriter {
    writer: mcap::Writer<BufWriter<AtomicFile>>,
    destination: std::path::PathBuf,
    sequence: u32,
    buffer: Vec<u8>,
}

impl McapWriter {
    pub fn create(destination: &Path) -> Result<Self, DatasetError> {
        let file = AtomicFile::create(destination).map_err(|e| DatasetError::io(destination, e))?;
        // Single-threaded compression and a fixed library string: the same
        // seed must give the same bytes on every machine.
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .profile("cusgail")
            .library(concat!("cusgail-dataset ", env!("CARGO_PKG_VERSION")));
        let writer = options.create(BufWriter::new(file)).map_err(|e| DatasetError::io(destination, e))?;
        Ok(Self { writer, destination: destination.to_path_buf(), sequence: 0, buffer: Vec::new() })
    }

    /// Adds a protobuf channel on `topic` carrying `message` (a full name in
    /// [`DESCRIPTORS`]), with the whole descriptor set as its schema.
    pub fn channel(&mut self, topic: &str, message: &str) -> Result<u16, DatasetError> {
        let schema = (self.writer.add_schema(message, "protobuf", DESCRIPTORS))
            .map_err(|e| DatasetError::io(&self.destination, e))?;
        (self.writer.add_channel(schema, topic, "protobuf", &BTreeMap::new()))
            .map_err(|e| DatasetError::io(&self.destination, e))
    }

    /// Writes one message stamped with simulation time `time` (s).
    pub fn write(&mut self, channel: u16, time: f64, message: &impl prost::Message) -> Result<(), DatasetError> {
        let mut buffer = std::mem::take(&mut self.buffer);
        buffer.clear();
        message.encode(&mut buffer).expect("a Vec grows as needed");
        let written = self.write_encoded(channel, (time * 1e9).round() as u64, &buffer);
        self.buffer = buffer;
        written
    }

    /// Writes one encoded message stamped `nanos` (simulation time, ns).
    fn write_encoded(&mut self, channel: u16, nanos: u64, data: &[u8]) -> Result<(), DatasetError> {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: nanos,
            publish_time: nanos,
        };
        self.sequence += 1;
        (self.writer.write_to_known_channel(&header, data)).map_err(|e| DatasetError::io(&self.destination, e))
    }

    /// Completes the file and moves it into place.
    pub fn finish(mut self) -> Result<(), DatasetError> {
        let destination = self.destination;
        self.writer.finish().map_err(|e| DatasetError::io(&destination, e))?;
        let file = self.writer.into_inner().into_inner().map_err(|e| DatasetError::io(&destination, e.error()))?;
        file.commit().map_err(|e| DatasetError::io(&destination, e))
    }
}

/// Writes `data` as a data set at `path` (atomically): its info, frames,
/// vehicles and classification, each frame at its own time.
pub fn write_dataset(path: &Path, data: &crate::Dataset) -> Result<(), DatasetError> {
    write(path, data, None)
}

/// [`write_dataset`] with the Foxglove scene on `road` too (the road once,
/// then every frame's traffic, coloured by the vehicles' recorded styles),
/// as generated data sets have it.
pub fn write_dataset_with_scene(path: &Path, data: &crate::Dataset, road: &Road) -> Result<(), DatasetError> {
    write(path, data, Some(road))
}

fn write(path: &Path, data: &crate::Dataset, scene: Option<&Road>) -> Result<(), DatasetError> {
    let mut writer = McapWriter::create(path)?;
    let channels = Channels::add(&mut writer)?;
    let start = data.frames.first().map_or(0.0, |f| f.time);
    writer.write(channels.dataset, start, &data.info)?;
    if let Some(road) = scene {
        writer.write(channels.scene, start, &road_update(road, start))?;
    }
    let labels: HashMap<u32, &pb::VehicleInfo> = data.vehicles.iter().map(|v| (v.id, v)).collect();
    for frame in &data.frames {
        writer.write(channels.frames, frame.time, frame)?;
        if let Some(road) = scene {
            let boxes = (0..frame.vehicle_id.len()).filter_map(|k| {
                let label = labels.get(&frame.vehicle_id[k])?;
                Some(VehicleBox {
                    x: frame.x[k],
                    y: frame.y[k],
                    heading: frame.heading[k] as f64,
                    length: label.length as f64,
                    width: label.width as f64,
                    style: recorded_style(label).unwrap_or(Style::Normal),
                    wrong_way: frame.manoeuvre[k] == pb::Manoeuvre::WrongWay as i32,
                    controlled: false,
                })
            });
            writer.write(channels.scene, frame.time, &traffic_update(road, frame.time, boxes))?;
        }
    }
    let last = data.frames.iter().map(|f| f.time).fold(start, f64::max);
    for vehicle in &data.vehicles {
        writer.write(channels.vehicles, vehicle.departed_at, vehicle)?;
    }
    if let Some(styles) = &data.styles {
        let id = writer.channel(topics::STYLES, "cusgail.v1.StyleClassification")?;
        writer.write(id, last, styles)?;
    }
    writer.finish()
}

/// Rewrites the MCAP file at `path` with every message kept as it was except
/// those on `topic`, which give way to `message` (schema `schema`), written
/// last. Atomic: the file is replaced only once the new one is complete.
pub(crate) fn rewrite_with(
    path: &Path,
    topic: &str,
    schema: &str,
    message: &impl prost::Message,
) -> Result<(), DatasetError> {
    let stream = crate::mcap_messages(path).map_err(|e| DatasetError::io(path, format!("cannot read: {e}")))?;
    let mut writer = McapWriter::create(path)?;
    let mut channels: BTreeMap<u16, u16> = BTreeMap::new();
    let mut last = 0;
    for kept in stream {
        let kept = kept.map_err(|e| DatasetError::format(path, format!("{e} (truncated or corrupt?)")))?;
        last = last.max(kept.log_time);
        if kept.channel.topic == topic {
            continue;
        }
        let id = match channels.get(&kept.channel.id) {
            Some(&id) => id,
            None => {
                let name = kept.channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
                let id = writer.channel(&kept.channel.topic, &name)?;
                channels.insert(kept.channel.id, id);
                id
            }
        };
        writer.write_encoded(id, kept.log_time, &kept.data)?;
    }
    let id = writer.channel(topic, schema)?;
    writer.write_encoded(id, last, &message.encode_to_vec())?;
    writer.finish()
}
