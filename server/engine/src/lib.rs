//! `evadrive-engine`: batched multi-round EvaDrive inference (models/README.md is the contract).
//!
//! [`Engine::load`] reads a model folder onto a [`Backend`] (faer on the CPU, or wgpu compute
//! with the feature `wgpu`, on by default); [`Engine::plan`] runs the multi-round Pareto loop
//! for a batch of [`ValidScene`]s (requests checked once, by [`validation`]): [`multi_round`] on the host for the CPU, the whole loop in
//! one device submission for wgpu.

pub mod backend;
pub mod engine;
pub mod engine_backend;
pub mod error;
pub mod gather;
pub mod loop_params;
pub mod manifest;
pub mod multi_round;
pub mod pareto;
pub mod preference;
pub mod rng;
pub mod shape;
pub mod types;
pub mod validation;
pub mod weights;

pub use backend::{Backend, BackendKind, Precision};
pub use engine::Engine;
pub use engine_backend::EngineBackend;
pub use error::{DeviceFault, LoadError, PlanError, RequestError};
pub use manifest::{Loop, Manifest};
pub use types::{RoundResult, SceneRequest, SceneResult};
pub use validation::ValidScene;
pub use weights::Model;
