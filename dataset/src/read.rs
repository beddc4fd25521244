//! Loading and checking a data set file.

use crate::mcap_stream::mcap_messages;
use crate::{DatasetError, FORMAT_VERSION, topics};
use cusgail_proto::cusgail::v1 as pb;
use prost::Message;
use std::path::Path;

/// A whole data set in memory.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub info: pb::DatasetInfo,
    pub frames: Vec<pb::Frame>,
    pub vehicles: Vec<pb::VehicleInfo>,
    /// The driver classifier's labels, once `cusgail data classify` ran.
    pub styles: Option<pb::StyleClassification>,
}

impl Dataset {
    /// The driver classifier's style (1..=3) per vehicle; None for a data
    /// set that has not been classified.
    pub fn classified_styles(&self) -> Option<std::collections::HashMap<u32, u32>> {
        let styles = self.styles.as_ref()?;
        Some(styles.vehicle_id.iter().zip(&styles.style).map(|(&id, &s)| (id, s as u32)).collect())
    }
}

/// Reads and validates a data set. Errors name the file and what is wrong:
/// unreadable, not MCAP, truncated, a channel with an unexpected schema, an
/// unsupported format version, or a frame whose columns disagree in length.
pub fn read(path: &Path) -> Result<Dataset, DatasetError> {
    let stream = mcap_messages(path).map_err(|e| DatasetError::io(path, format!("cannot read: {e}")))?;
    let mut info = None;
    let mut frames = Vec::new();
    let mut vehicles = Vec::new();
    let mut styles = None;
    for message in stream {
        let message = message.map_err(|e| DatasetError::format(path, format!("{e} (truncated or corrupt?)")))?;
        let topic = message.channel.topic.as_str();
        let expected = match topic {
            topics::DATASET => "cusgail.v1.DatasetInfo",
            topics::FRAMES => "cusgail.v1.Frame",
            topics::VEHICLES => "cusgail.v1.VehicleInfo",
            topics::STYLES => "cusgail.v1.StyleClassification",
            _ => continue,
        };
        let schema = message.channel.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("none");
        if schema != expected {
            return Err(DatasetError::format(path, format!("topic {topic} has schema {schema}, expected {expected}")));
        }
        let bad =
            |e: prost::DecodeError| DatasetError::format(path, format!("message {} on {topic}: {e}", message.sequence));
        match topic {
            topics::DATASET => info = Some(pb::DatasetInfo::decode(&*message.data).map_err(bad)?),
            topics::FRAMES => {
                let frame = pb::Frame::decode(&*message.data).map_err(bad)?;
                check_columns(&frame).map_err(|e| DatasetError::format(path, e))?;
                frames.push(frame);
            }
            topics::VEHICLES => vehicles.push(pb::VehicleInfo::decode(&*message.data).map_err(bad)?),
            _ => {
                let classification = pb::StyleClassification::decode(&*message.data).map_err(bad)?;
                let model = classification.model.as_ref().ok_or_else(|| {
                    DatasetError::format(path, format!("{}: a classification without its model", topics::STYLES))
                })?;
                crate::styles::StyleModel::from_proto(model)
                    .map_err(|e| DatasetError::format(path, format!("{}: {e}", topics::STYLES)))?;
                let n = classification.vehicle_id.len();
                let columns =
                    [classification.style.len(), classification.moments.len(), classification.agreeing_moments.len()];
                if columns.iter().any(|&c| c != n) {
                    return Err(DatasetError::format(path, format!("{}: columns of unequal length", topics::STYLES)));
                }
                styles = Some(classification);
            }
        }
    }
    let info = info
        .ok_or_else(|| DatasetError::format(path, format!("no {} message: not a Cusgail data set", topics::DATASET)))?;
    if info.format_version != FORMAT_VERSION {
        return Err(DatasetError::format(
            path,
            format!(
                "format version {} is not supported (this build reads version {FORMAT_VERSION})",
                info.format_version
            ),
        ));
    }
    Ok(Dataset { info, frames, vehicles, styles })
}

fn check_columns(f: &pb::Frame) -> Result<(), String> {
    let n = f.vehicle_id.len();
    let columns = [
        ("s", f.s.len()),
        ("d", f.d.len()),
        ("x", f.x.len()),
        ("y", f.y.len()),
        ("heading", f.heading.len()),
        ("heading_to_lane", f.heading_to_lane.len()),
        ("speed", f.speed.len()),
        ("acceleration", f.acceleration.len()),
        ("yaw_rate", f.yaw_rate.len()),
        ("lane", f.lane.len()),
        ("manoeuvre", f.manoeuvre.len()),
        ("leader_id", f.leader_id.len()),
        ("gap", f.gap.len()),
    ];
    match columns.iter().find(|(_, len)| *len != n) {
        Some((name, len)) => Err(format!("frame {}: column `{name}` has {len} entries for {n} vehicles", f.index)),
        None => Ok(()),
    }
}
