//! evadrive-proto: the wire contract the server, the client and the load generator share.
//!
//! The code generated from the `.proto` files beside this crate (build.rs), the descriptor sets
//! (served by reflection, and the recorder's MCAP schemas), the recording's topic names, and
//! [`wire`]: native-API messages built from plain arrays. It knows no engine types, so what
//! links it links neither the engine (wgpu, faer) nor the server.

#[allow(clippy::all, clippy::pedantic)]
pub mod planner {
    tonic::include_proto!("evadrive.v1");
}

#[allow(clippy::all, clippy::pedantic)]
pub mod kserve {
    tonic::include_proto!("inference");
}

/// A prost-encoded FileDescriptorSet of the planner, recording and KServe v2 files that build.rs
/// compiles: reflection serves it, and the recorder's schemas are cut from it.
pub const DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/descriptor.bin"));

/// Foxglove's schemas (`proto/foxglove/`), for the recorder's SceneUpdate pictures.
#[allow(clippy::all, clippy::pedantic)]
pub mod foxglove {
    tonic::include_proto!("foxglove");
}

/// A prost-encoded FileDescriptorSet of `foxglove/SceneUpdate.proto` and everything it imports.
pub const FOXGLOVE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/foxglove_descriptor.bin"));

pub mod recording;
pub mod wire;
