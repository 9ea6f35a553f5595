//! The backend an [`Engine`](crate::Engine) runs on: one variant per backend, each with its own
//! encoded scene type ([`Backend::Scene`]), so a batch is planned by static dispatch and no
//! scene state is ever downcast. `plan` is where the two differ: the CPU runs the host loop
//! (`multi_round`), wgpu the whole loop on the device (`WgpuBackend::plan`).

use crate::backend::cpu::CpuBackend;
#[cfg(feature = "wgpu")]
use crate::backend::wgpu::WgpuBackend;
use crate::backend::Backend;
use crate::error::DeviceFault;
use crate::loop_params::LoopParams;
use crate::multi_round;
use crate::types::SceneResult;
use crate::validation::ValidScene;
use std::time::Duration;

// One per engine, built once at load and never moved in a request path: its size does not matter.
#[allow(clippy::large_enum_variant)]
pub enum EngineBackend {
    Cpu(CpuBackend),
    #[cfg(feature = "wgpu")]
    Wgpu(WgpuBackend),
}

impl From<CpuBackend> for EngineBackend {
    fn from(b: CpuBackend) -> EngineBackend {
        EngineBackend::Cpu(b)
    }
}

#[cfg(feature = "wgpu")]
impl From<WgpuBackend> for EngineBackend {
    fn from(b: WgpuBackend) -> EngineBackend {
        EngineBackend::Wgpu(b)
    }
}

/// `$body` with `$b` bound to the backend of each variant.
macro_rules! each {
    ($self:expr, $b:ident => $body:expr) => {
        match $self {
            EngineBackend::Cpu($b) => $body,
            #[cfg(feature = "wgpu")]
            EngineBackend::Wgpu($b) => $body,
        }
    };
}

impl EngineBackend {
    pub fn name(&self) -> &'static str {
        each!(self, b => b.name())
    }

    /// The device the backend runs on (`cpu` for the CPU backend, else the adapter).
    pub fn adapter(&self) -> String {
        each!(self, b => Backend::adapter(b))
    }

    /// The whole multi-round loop of validated requests: on the host for the CPU, in one
    /// device submission for wgpu.
    pub fn plan(
        &self,
        params: &LoopParams,
        requests: &[ValidScene],
    ) -> Result<Vec<SceneResult>, DeviceFault> {
        match self {
            EngineBackend::Cpu(b) => multi_round::run(b, params, requests),
            #[cfg(feature = "wgpu")]
            EngineBackend::Wgpu(b) => b.plan(params, requests),
        }
    }

    /// The host loop of `multi_round` on any backend (tests compare it with `plan`).
    pub fn plan_stepwise(
        &self,
        params: &LoopParams,
        requests: &[ValidScene],
    ) -> Result<Vec<SceneResult>, DeviceFault> {
        each!(self, b => multi_round::run(b, params, requests))
    }

    /// Candidates the network has run for ([`Backend::candidates_run`]).
    pub fn candidates_run(&self) -> u64 {
        each!(self, b => b.candidates_run())
    }

    pub fn fault(&self) -> Option<DeviceFault> {
        each!(self, b => b.fault())
    }

    pub fn set_device_timeout(&mut self, timeout: Duration) {
        each!(self, b => b.set_device_timeout(timeout))
    }

    pub fn inject_device_fault(&self) -> bool {
        each!(self, b => b.inject_device_fault())
    }
}
