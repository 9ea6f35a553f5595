//! The public entry point: load a model folder onto a backend, plan batches of scenes.

use crate::backend::{cpu::CpuBackend, BackendKind, Precision};
use crate::engine_backend::EngineBackend;
use crate::error::{DeviceFault, LoadError, PlanError, RequestError};
use crate::loop_params::LoopParams;
use crate::manifest::Manifest;
use crate::types::{SceneRequest, SceneResult};
use crate::validation::{self, ValidScene};
use crate::weights::Model;
use std::path::Path;
use std::time::Duration;

pub struct Engine {
    manifest: Manifest,
    params: LoopParams,
    backend: EngineBackend,
}

impl Engine {
    /// Reads and verifies the model folder, then builds the backend's weights.
    pub fn load(folder: impl AsRef<Path>, kind: BackendKind) -> Result<Engine, LoadError> {
        Engine::from_model(&Model::load(folder)?, kind)
    }

    /// An engine over a verified model (see [`Model::from_bytes`] for one held in memory).
    /// Fails only for a GPU backend (no adapter, or a model the adapter cannot hold).
    pub fn from_model(model: &Model, kind: BackendKind) -> Result<Engine, LoadError> {
        Engine::from_model_with(model, kind, Precision::F32)
    }

    /// As [`Engine::from_model`], the CPU backend in `precision` (also where `Auto` falls
    /// back to it; `Auto` on a hardware adapter runs the GPU in float32). `Bf16` with
    /// `Wgpu`/`WgpuSoftware` is an error: it is a CPU mode.
    pub fn from_model_with(
        model: &Model,
        kind: BackendKind,
        precision: Precision,
    ) -> Result<Engine, LoadError> {
        let cpu = || EngineBackend::Cpu(CpuBackend::with_precision(model, precision));
        if precision != Precision::F32
            && matches!(kind, BackendKind::Wgpu | BackendKind::WgpuSoftware)
        {
            return Err(LoadError::Backend(format!(
                "precision {} is a CPU backend mode",
                precision.label()
            )));
        }
        let backend: EngineBackend = match kind {
            BackendKind::Cpu => cpu(),
            #[cfg(feature = "wgpu")]
            BackendKind::Wgpu | BackendKind::WgpuSoftware | BackendKind::Auto => {
                use crate::backend::wgpu::{context, WgpuBackend};
                let policy = match kind {
                    BackendKind::WgpuSoftware => context::AdapterPolicy::Any,
                    BackendKind::Wgpu if context::software_allowed_by_env() => {
                        context::AdapterPolicy::Any
                    }
                    BackendKind::Wgpu => context::AdapterPolicy::NoSoftware,
                    _ => context::AdapterPolicy::Hardware,
                };
                match WgpuBackend::new(model, policy) {
                    Ok(b) => EngineBackend::Wgpu(b),
                    // Auto: no hardware adapter, or one the model does not fit: the CPU.
                    Err(_) if kind == BackendKind::Auto => cpu(),
                    Err(e) => return Err(LoadError::Backend(e.to_string())),
                }
            }
            #[cfg(not(feature = "wgpu"))]
            BackendKind::Wgpu | BackendKind::WgpuSoftware => {
                return Err(LoadError::Backend(
                    "the engine was built without the wgpu feature".into(),
                ))
            }
            #[cfg(not(feature = "wgpu"))]
            BackendKind::Auto => cpu(),
        };
        Ok(Engine::with_backend(model, backend))
    }

    /// An engine over a backend built elsewhere (from the same model): a `CpuBackend` or a
    /// `WgpuBackend`.
    pub fn with_backend(model: &Model, backend: impl Into<EngineBackend>) -> Engine {
        let m = &model.manifest;
        Engine {
            params: LoopParams::new(model),
            manifest: m.clone(),
            backend: backend.into(),
        }
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn backend_name(&self) -> &'static str {
        self.backend.name()
    }

    /// Turns the skipping of elite copies off (`false`) or on (the default): the answers are
    /// the same bit for bit; off only measures what skipping saves.
    pub fn set_reuse_elites(&mut self, on: bool) {
        self.params.reuse_elites = on;
    }

    /// Candidates the network has run for since load (elite copies are not run).
    pub fn candidates_run(&self) -> u64 {
        self.backend.candidates_run()
    }

    /// The device the backend runs on (`cpu` for the CPU backend, else the adapter).
    pub fn adapter(&self) -> String {
        self.backend.adapter()
    }

    /// Checks one scene against the model ([`validation::validate`]); the error names scene 0.
    pub fn validate(&self, request: SceneRequest) -> Result<ValidScene, RequestError> {
        validation::validate(&self.manifest, 0, request)
    }

    /// Checks a batch ([`validation::validate_all`]); the first invalid scene's error.
    pub fn validate_all(
        &self,
        requests: Vec<SceneRequest>,
    ) -> Result<Vec<ValidScene>, RequestError> {
        validation::validate_all(&self.manifest, requests)
    }

    /// Plans every scene; a scene's answer never depends on the rest of the batch. The scenes
    /// were validated against this engine's model (a [`ValidScene`] is checked once, where it
    /// is made).
    ///
    /// The only error is a device fault: the engine is unusable from then on, every later
    /// call returns the same fault at once, and the caller must stop serving from it.
    pub fn plan(&self, scenes: &[ValidScene]) -> Result<Vec<SceneResult>, DeviceFault> {
        self.check()?;
        self.backend.plan(&self.params, scenes)
    }

    /// [`Engine::validate_all`] then [`Engine::plan`], for callers holding plain requests
    /// (tests, benchmarks); an invalid request is [`PlanError::Request`].
    pub fn plan_requests(&self, requests: &[SceneRequest]) -> Result<Vec<SceneResult>, PlanError> {
        Ok(self.plan(&self.validate_all(requests.to_vec())?)?)
    }

    /// Plans with the host-side loop of [`multi_round`] even where the backend runs the whole
    /// loop itself (tests compare the two). Errors as [`Engine::plan_requests`].
    ///
    /// [`multi_round`]: crate::multi_round
    pub fn plan_stepwise(&self, requests: &[SceneRequest]) -> Result<Vec<SceneResult>, PlanError> {
        let scenes = self.validate_all(requests.to_vec())?;
        self.check()?;
        Ok(self.backend.plan_stepwise(&self.params, &scenes)?)
    }

    /// The device fault the backend has met, if any; once set it stays, and every plan
    /// returns it.
    pub fn fault(&self) -> Option<DeviceFault> {
        self.backend.fault()
    }

    /// The longest one wait for the device may take before it counts as a device fault (a
    /// hung device); by default 30 s on a GPU and 600 s on a CPU adapter such as lavapipe
    /// (`backend::wgpu::context::default_timeout`). A batch is one submission on wgpu, so this
    /// must exceed the slowest batch. The CPU backend ignores it.
    pub fn set_device_timeout(&mut self, timeout: Duration) {
        self.backend.set_device_timeout(timeout);
    }

    /// Whether the engine is unusable (see [`Engine::fault`]).
    pub fn is_faulted(&self) -> bool {
        self.fault().is_some()
    }

    fn check(&self) -> Result<(), DeviceFault> {
        self.fault().map_or(Ok(()), Err)
    }

    /// Test-only fault injection: the backend's device fails as a real fault would (wgpu
    /// destroys its device), so the next plan returns a [`PlanError::Device`]. `false` where
    /// the backend has no device (the CPU).
    #[doc(hidden)]
    pub fn inject_device_fault(&self) -> bool {
        self.backend.inject_device_fault()
    }
}
