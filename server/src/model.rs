//! The loaded model as the server sees it: its sizes, its limits and the embedded default (plain
//! data; the engine behind the queue is `engine_runner`).

/// Request limits, reported by ModelInfo.
#[derive(Clone, Debug)]
pub struct RequestLimits {
    pub max_batch: usize,
    pub max_queue: usize,
    /// Largest native request message (ModelInfo reports it).
    pub max_message_bytes: usize,
    /// Largest KServe request message (up to `max_batch` scenes).
    pub max_kserve_message_bytes: usize,
    /// Scenes of one PlanStream in flight at once.
    pub max_stream_inflight: usize,
}

/// Bytes of one scene's request at most (f32 features, plus room for the other fields).
pub fn scene_request_bytes(m: &evadrive_engine::Manifest) -> usize {
    4 * (m.n_image_tokens * m.d_image + m.n_history * 3 + m.d_ego) + 4096
}

/// The model as requests are validated against it: the manifest (every size, through
/// `Deref`), its presets as f32 weights, and the server's limits.
#[derive(Clone, Debug)]
pub struct ServedModel {
    pub manifest: evadrive_engine::Manifest,
    /// The queue generation this model serves (0 for the model loaded at start; each reload
    /// adds one).
    pub generation: u64,
    pub presets: Vec<(String, [f32; 5])>,
    pub limits: RequestLimits,
}

impl std::ops::Deref for ServedModel {
    type Target = evadrive_engine::Manifest;
    fn deref(&self) -> &Self::Target {
        &self.manifest
    }
}

/// The default model compiled into the binary, used when no `--model` is given: the `demo`
/// model trained on the synthetic world (`python -m evadrive.train`, models/README.md §17). It is
/// loaded from memory, so the server writes nothing (a read-only root filesystem is fine).
pub mod embedded {
    pub const NAME: &str = "demo";
    pub const MANIFEST: &[u8] = include_bytes!("../../models/demo/manifest.json");
    pub const ACTOR: &[u8] = include_bytes!("../../models/demo/actor.safetensors");
    pub const CRITIC: &[u8] = include_bytes!("../../models/demo/critic.safetensors");
}
