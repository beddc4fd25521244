//! Compiles `proto/**/*.proto` in pure Rust (protox: no protoc needed) and
//! keeps the descriptor set, which MCAP files embed as their schemas and gRPC
//! servers publish through reflection.

use prost::Message;
use std::path::PathBuf;

const PROTOS: &[&str] = &[
    "cusgail/v1/observation.proto",
    "cusgail/v1/dataset.proto",
    "cusgail/v1/samples.proto",
    "cusgail/v1/weights.proto",
    "cusgail/v1/replay.proto",
    "cusgail/v1/control.proto",
    "foxglove/scene.proto",
    "tensorboard/event.proto",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    for proto in PROTOS {
        println!("cargo:rerun-if-changed={}", root.join(proto).display());
    }
    let descriptors = protox::compile(PROTOS, [&root])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("descriptors.bin"), descriptors.encode_to_vec())?;
    tonic_prost_build::configure().compile_fds(descriptors)?;
    Ok(())
}
