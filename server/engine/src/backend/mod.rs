//! The network behind the multi-round loop. A backend holds only the actor and critic
//! kernels; the loop (`multi_round`) owns the RNG, the Pareto machinery and the anchors.
//! Which backend an engine runs on is `engine_backend` (one enum, static dispatch).

pub mod cpu;
#[cfg(feature = "wgpu")]
pub mod wgpu;

use crate::error::DeviceFault;
use crate::manifest::O;
use std::time::Duration;

/// One scene's inputs, already validated against the manifest.
#[derive(Debug, Clone, Copy)]
pub struct SceneInput<'a> {
    /// `[E]`.
    pub ego_status: &'a [f32],
    /// `[M_h, 3]`, metric.
    pub history: &'a [f32],
    /// `[L, D_f]`.
    pub image_features: &'a [f32],
    /// The normalised preference `wbar` (`preference::normalise`), which conditions the
    /// anchor initialisation and the critic.
    pub wbar: [f32; O],
}

/// One scene's work in one round; `S` is the backend's encoded scene ([`Backend::Scene`]).
pub struct RoundJob<'a, S> {
    pub scene: &'a S,
    /// The round `t` (selects `anchor_init.round_embed[t]`).
    pub round: usize,
    /// Anchor poses `a [N, P, 3]`, metric.
    pub anchors: &'a [f32],
    /// Diffusion noise `eps [N, P, 3]`.
    pub noise: &'a [f32],
    /// Slots `[0, reused)` are copies the loop's step-2 splice overwrites (elites with
    /// `elite_step` 0): the backend need not run the network for them, and their outputs are
    /// zeros (never read).
    pub reused: usize,
    /// Out: stage-I poses `Y1 [N, P, 3]`, normalised.
    pub stage1_poses: Vec<f32>,
    /// Out: candidates `T_pred [N, P, 3]`, metric.
    pub candidates: Vec<f32>,
    /// Out: rewards `r [N, 5]`.
    pub rewards: Vec<f32>,
}

/// The network kernels. Every output of a scene must depend only on that scene's inputs
/// (bit for bit), never on which other scenes share the call.
///
/// A [`DeviceFault`] from any call is fatal: the backend reports it from [`Backend::fault`]
/// and from every later call, and its caller must stop using it (a backend on the host never
/// returns one; its bugs panic).
pub trait Backend: Send + Sync {
    /// A scene's per-request state (scene tokens, per-layer image/history keys and values), as
    /// this backend encodes it; the loop only hands it back to [`Backend::round`].
    type Scene: Send + Sync;
    fn name(&self) -> &'static str;
    /// Once per request batch: everything a scene reuses in every round.
    fn encode_scenes(&self, scenes: &[SceneInput<'_>]) -> Result<Vec<Self::Scene>, DeviceFault>;
    /// One round for the scenes still active: fills each job's outputs.
    fn round(&self, jobs: &mut [RoundJob<'_, Self::Scene>]) -> Result<(), DeviceFault>;
    /// The device the backend runs on, for logs and metric labels.
    fn adapter(&self) -> String {
        "cpu".into()
    }
    /// Candidates the network has run for since the backend was built (one stage-I, stage-II
    /// and critic pass each): what the work the loop asked for cost, for tests and benchmarks.
    fn candidates_run(&self) -> u64;
    /// The device fault this backend has met, if any (it stays).
    fn fault(&self) -> Option<DeviceFault> {
        None
    }
    /// The longest one wait for the device may take before it is a fault (a hung device);
    /// a backend without a device ignores it.
    fn set_device_timeout(&mut self, _timeout: Duration) {}
    /// Test-only fault injection: makes the device fail as a real fault would (wgpu destroys
    /// its device), so the next call reports a [`DeviceFault`]. `false` where the backend has
    /// no device to fail (the CPU).
    #[doc(hidden)]
    fn inject_device_fault(&self) -> bool {
        false
    }
}

/// The CPU backend's arithmetic for the layer products (models/README.md, bf16 section).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// float32 everywhere (faer).
    #[default]
    F32,
    /// Layer products in bfloat16 with float32 accumulation, on AMX or AVX512-BF16 where the
    /// CPU has them (else float32, reported as `f32-fallback`); everything else float32.
    Bf16,
}

impl Precision {
    pub fn label(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Precision, String> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "float32" => Ok(Precision::F32),
            "bf16" | "bfloat16" => Ok(Precision::Bf16),
            _ => Err(format!("precision {s:?}: expected f32 or bf16")),
        }
    }
}

/// Which backend `Engine::load` builds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendKind {
    /// faer on the CPU, rayon's global pool.
    #[default]
    Cpu,
    /// wgpu on a Vulkan adapter that is not a software one (lavapipe is refused unless
    /// `EVADRIVE_ALLOW_SOFTWARE_ADAPTER=1`); an error without one.
    Wgpu,
    /// wgpu on any Vulkan adapter, lavapipe included (tests, machines without a GPU).
    WgpuSoftware,
    /// wgpu on a hardware adapter when there is one, else the CPU backend.
    Auto,
}
