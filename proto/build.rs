//! Compiles the .proto files beside it with protox (no system protoc) and keeps the descriptor
//! sets (reflection; the recorder's MCAP schemas, Foxglove's included).
use std::{env, path::PathBuf};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto_root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let files = [
        "evadrive/v1/planner.proto",
        // Recording-only messages (the recorder's /evadrive/trace).
        "evadrive/v1/record.proto",
        "kserve/grpc_predict_v2.proto",
    ];
    for f in &files {
        println!("cargo:rerun-if-changed={}", proto_root.join(f).display());
    }
    let fds = protox::compile(files, [&proto_root])?;
    let out = PathBuf::from(env::var("OUT_DIR")?);
    std::fs::write(
        out.join("descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    // The large payloads as `Bytes`: decoded as slices of the received buffer, not copied.
    tonic_prost_build::configure()
        .build_client(true)
        .bytes(".evadrive.v1.ImageFeatures.data")
        .bytes(".inference.ModelInferRequest.raw_input_contents")
        .compile_fds(fds)?;

    // The Foxglove schemas the recorder writes (messages only, no services).
    let fox = ["foxglove/SceneUpdate.proto"];
    println!(
        "cargo:rerun-if-changed={}",
        proto_root.join("foxglove").display()
    );
    let fox_fds = protox::compile(fox, [&proto_root])?;
    std::fs::write(
        out.join("foxglove_descriptor.bin"),
        prost::Message::encode_to_vec(&fox_fds),
    )?;
    tonic_prost_build::configure()
        .build_client(false)
        .build_server(false)
        .compile_fds(fox_fds)?;
    Ok(())
}
