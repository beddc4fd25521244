//! `cusgail-dataset`: expert trajectory data sets as MCAP files.
//!
//! A data set is one MCAP file with protobuf channels whose schemas are the
//! messages of `proto/` (embedded, so any MCAP reader decodes them):
//!
//! | topic | message | when |
//! |---|---|---|
//! | [`topics::DATASET`] | `cusgail.v1.DatasetInfo` | once, first |
//! | [`topics::FRAMES`] | `cusgail.v1.Frame` | every step (10 Hz) |
//! | [`topics::VEHICLES`] | `cusgail.v1.VehicleInfo` | when a vehicle leaves, or at the end |
//! | [`topics::SCENE`] | `foxglove.SceneUpdate` | the road once, then the traffic every step |
//! | [`topics::STYLES`] | `cusgail.v1.StyleClassification` | once, last, after `cusgail data classify` |
//!
//! [`generate()`] records the built-in expert drivers on a scenario;
//! [`read()`] loads and checks a file ([`mcap_messages`]: any MCAP file's
//! messages, every size it states bounded); [`Summary`] describes one;
//! [`expert_samples()`] turns one into (observation, action, style, command)
//! samples by observing every recorded scene; [`SceneRecorder`] writes the
//! Foxglove scene alone, for recordings of simulated traffic; [`styles`] is
//! the driver classifier (k-means over style features); [`synthesis`] is
//! DSD, more samples of the rare behaviours a data set holds few of;
//! [`import`] turns recorded trajectories (SUMO FCD) into a data set.
//! Writes are atomic (temporary file, then rename), so an existing file is
//! never left half-written.

#![forbid(unsafe_code)]

pub mod atomic;
mod generate;
pub mod import;
mod mcap_stream;
mod read;
mod samples;
mod scene;
pub mod styles;
mod summary;
pub mod synthesis;
mod write;

pub use generate::{GenerateOptions, generate};
pub use mcap_stream::{McapMessages, McapReadError, RECORD_LENGTH_LIMIT, mcap_messages};
pub use read::{Dataset, read};
pub use samples::{ACTION_WIDTH, expert_samples, recorded_vehicle, stream_header};
pub use scene::{SceneRecorder, VehicleBox};
pub use summary::{Distribution, Summary};
pub use write::{write_dataset, write_dataset_with_scene};

/// MCAP topics of a data set.
pub mod topics {
    pub const DATASET: &str = "/cusgail/dataset";
    pub const FRAMES: &str = "/cusgail/frames";
    pub const VEHICLES: &str = "/cusgail/vehicles";
    pub const SCENE: &str = "/foxglove/scene";
    pub const STYLES: &str = "/cusgail/styles";
}

/// Version of the layout above; readers refuse other versions.
pub const FORMAT_VERSION: u32 = 1;

/// The observation layout of this build's simulation, as data sets record it.
fn observation_schema() -> cusgail_proto::cusgail::v1::ObservationSchema {
    use cusgail_sim::observation::{FEATURES, schema_hash};
    cusgail_proto::cusgail::v1::ObservationSchema {
        features: (FEATURES.iter())
            .map(|f| cusgail_proto::cusgail::v1::ObservationFeature {
                name: f.name.into(),
                unit: f.unit.into(),
                group: f.group.into(),
            })
            .collect(),
        history_frames: 1,
        hash: schema_hash(),
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path}: not a readable MCAP data set: {message}")]
    Format { path: String, message: String },
    /// A readable data set that cannot do what was asked of it.
    #[error("{path}: {message}")]
    Unsuitable { path: String, message: String },
}

impl DatasetError {
    fn io(path: &std::path::Path, e: impl std::fmt::Display) -> Self {
        Self::Io { path: path.display().to_string(), message: e.to_string() }
    }

    fn format(path: &std::path::Path, e: impl std::fmt::Display) -> Self {
        Self::Format { path: path.display().to_string(), message: e.to_string() }
    }
}
