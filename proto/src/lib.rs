//! `cusgail-proto`: the one wire contract of Cusgail.
//!
//! Everything that crosses a process boundary or lands in a file is a message
//! defined in `proto/**/*.proto` and generated here at build time (pure Rust,
//! no `protoc`). No other crate defines a wire or file format of its own.
//!
//! [`DESCRIPTORS`] is the encoded `FileDescriptorSet` of all files: MCAP
//! writers embed it as the schema of their protobuf channels, so any reader
//! (Foxglove, the Python `mcap-protobuf-support` decoder) can decode them,
//! and gRPC servers publish it through reflection.
//!
//! [`shm`] is the one format not written in `.proto`: the columnar layout of
//! samples on the shared-memory ingest path, versioned and documented there.

#![forbid(unsafe_code)]

/// Cusgail's own messages, version 1.
pub mod cusgail {
    // Generated: prost keeps a oneof's messages inline (InsertRequest holds
    // a header or a whole chunk), which is what callers want to match on.
    #[allow(clippy::large_enum_variant)]
    pub mod v1 {
        include!(concat!(env!("OUT_DIR"), "/cusgail.v1.rs"));
    }
}

/// The subset of Foxglove's scene schema used for recordings.
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

/// The subset of TensorFlow's `Event` and `Summary` that TensorBoard event
/// files hold: the learner's scalars; `records` frames them in files.
pub mod tensorboard {
    include!(concat!(env!("OUT_DIR"), "/tensorboard.rs"));
    pub mod records;
}

pub mod auth;
pub mod chunk;
pub mod connections;
pub mod lockstep;
pub mod logging;
pub mod sample_codec;
pub mod shm;
#[cfg(feature = "iceoryx2")]
pub mod shm_service;
pub mod signal;
pub mod tls;
pub mod weights_stream;

pub use prost;
pub use prost_types;

/// Encoded `google.protobuf.FileDescriptorSet` of every `.proto` above
/// (including the well-known types they import).
pub const DESCRIPTORS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/descriptors.bin"));

/// A reflection builder over [`DESCRIPTORS`] that advertises only
/// `services` (fully qualified names, e.g. `cusgail.v1.Replay`) and the
/// reflection service itself: a server lists what it serves, not the whole
/// contract.
fn reflection_of(services: &[&str]) -> tonic_reflection::server::Builder<'static> {
    services.iter().fold(
        tonic_reflection::server::Builder::configure().register_encoded_file_descriptor_set(DESCRIPTORS),
        |builder, name| builder.with_service_name(*name),
    )
}

/// gRPC server reflection over [`DESCRIPTORS`] for the `services` a server
/// serves, so stock clients (grpcurl, Python grpcio) can list and call them.
pub fn reflection_service(
    services: &[&str],
) -> Result<
    tonic_reflection::server::v1::ServerReflectionServer<impl tonic_reflection::server::v1::ServerReflection>,
    tonic_reflection::server::Error,
> {
    reflection_of(services).build_v1()
}

/// The same reflection as `grpc.reflection.v1alpha`, which many stock
/// clients still speak (PyPI's `grpcio-reflection`, older grpcurl and
/// grpcui builds); every server serves both.
pub fn reflection_service_v1alpha(
    services: &[&str],
) -> Result<
    tonic_reflection::server::v1alpha::ServerReflectionServer<impl tonic_reflection::server::v1alpha::ServerReflection>,
    tonic_reflection::server::Error,
> {
    reflection_of(services).build_v1alpha()
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn descriptor_set_names_every_message_we_write() {
        let set = prost_types::FileDescriptorSet::decode(DESCRIPTORS).unwrap();
        let names: Vec<String> = set
            .file
            .iter()
            .flat_map(|f| f.message_type.iter().map(move |m| format!("{}.{}", f.package(), m.name())))
            .collect();
        for wanted in [
            "cusgail.v1.Frame",
            "cusgail.v1.DatasetInfo",
            "cusgail.v1.VehicleInfo",
            "cusgail.v1.TrajectoryChunk",
            "cusgail.v1.PolicyWeights",
            "cusgail.v1.StartExperimentRequest",
            "foxglove.SceneUpdate",
            "tensorboard.Event",
        ] {
            assert!(names.iter().any(|n| n == wanted), "{wanted} missing from {names:?}");
        }
        assert!(set.file.iter().any(|f| f.name() == "google/protobuf/timestamp.proto"));
        let mut services: Vec<&str> = set.file.iter().flat_map(|f| f.service.iter().map(|s| s.name())).collect();
        services.sort();
        assert_eq!(services, ["Control", "Replay", "Weights"]);
    }

    #[test]
    fn frames_round_trip() {
        let frame =
            cusgail::v1::Frame { index: 3, time: 0.3, vehicle_id: vec![1, 2], s: vec![1.0, 2.0], ..Default::default() };
        let back = cusgail::v1::Frame::decode(frame.encode_to_vec().as_slice()).unwrap();
        assert_eq!(back, frame);
    }
}
