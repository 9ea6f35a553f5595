//! Errors: refusing a model folder, refusing a request, a device that failed.

use std::path::PathBuf;

/// Why a model folder was refused; every variant names the file (and the tensor where there is one).
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("{0}")]
    Backend(String),
    #[error("{file}: missing file")]
    MissingFile { file: PathBuf },
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: invalid manifest: {reason}")]
    Manifest { file: PathBuf, reason: String },
    #[error("{file}: unknown format {found:?} (expected {expected:?})")]
    Format {
        file: PathBuf,
        found: String,
        expected: &'static str,
    },
    #[error(
        "{file}: format_version {found}, this engine reads {}",
        versions(expected)
    )]
    Version {
        file: PathBuf,
        found: u64,
        expected: &'static [u64],
    },
    #[error("{file}: not a valid safetensors file: {reason}")]
    Safetensors { file: PathBuf, reason: String },
    #[error("{file}: missing tensor {tensor}")]
    MissingTensor { file: PathBuf, tensor: String },
    #[error("{file}: unexpected tensor {tensor}")]
    ExtraTensor { file: PathBuf, tensor: String },
    #[error("{file}: tensor {tensor} has shape {found:?}, expected {expected:?}")]
    Shape {
        file: PathBuf,
        tensor: String,
        found: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("{file}: tensor {tensor} has dtype {found}, expected F32")]
    Dtype {
        file: PathBuf,
        tensor: String,
        found: String,
    },
    #[error("{file}: tensor {tensor} has a non-finite value at flat index {index}")]
    NonFinite {
        file: PathBuf,
        tensor: String,
        index: usize,
    },
}

/// Why a request was refused (the server maps it to INVALID_ARGUMENT).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("scene {scene}: {field}: {reason}")]
pub struct RequestError {
    /// Position of the scene in the request batch.
    pub scene: usize,
    pub field: &'static str,
    pub reason: String,
}

/// The device failed under the engine: lost, an uncaptured wgpu error, a readback that could
/// not be mapped, or a submission that did not finish within the device timeout. It is fatal:
/// the backend is unusable from then on and every later call reports the same fault, so the
/// caller must stop serving from this engine (the server exits for its orchestrator to
/// restart it).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("device fault: {0}")]
pub struct DeviceFault(pub String);

/// Why `Engine::plan` did not answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// A request was refused; the engine is fine (the server answers INVALID_ARGUMENT).
    #[error(transparent)]
    Request(#[from] RequestError),
    /// The device failed; fatal for this engine (see [`DeviceFault`]).
    #[error(transparent)]
    Device(#[from] DeviceFault),
}

impl PlanError {
    /// Whether the engine is unusable from now on (a device fault), rather than one batch
    /// having been refused.
    pub fn is_fatal(&self) -> bool {
        matches!(self, PlanError::Device(_))
    }
}

/// `2, 3 and 4`.
fn versions(v: &[u64]) -> String {
    let v: Vec<String> = v.iter().map(u64::to_string).collect();
    match v.split_last() {
        Some((last, rest)) if !rest.is_empty() => format!("{} and {last}", rest.join(", ")),
        _ => v.join(""),
    }
}
