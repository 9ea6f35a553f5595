//! Generated gRPC code (build.rs) and the descriptor set served by reflection.
#![allow(clippy::all, clippy::pedantic)]

pub mod planner {
    tonic::include_proto!("evadrive.v1");
}

pub mod kserve {
    tonic::include_proto!("inference");
}

pub const DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/descriptor.bin"));
