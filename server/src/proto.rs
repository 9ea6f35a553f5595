//! Generated gRPC code (build.rs) and the descriptor set served by reflection.
#![allow(clippy::all, clippy::pedantic)]

pub mod planner {
    tonic::include_proto!("evadrive.v1");
}

pub mod kserve {
    tonic::include_proto!("inference");
}

pub const DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/descriptor.bin"));

/// Foxglove's schemas (`proto/foxglove/`), for the recorder's SceneUpdate pictures.
pub mod foxglove {
    tonic::include_proto!("foxglove");
}

/// A prost-encoded FileDescriptorSet of `foxglove/SceneUpdate.proto` and everything it imports.
pub const FOXGLOVE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/foxglove_descriptor.bin"));
