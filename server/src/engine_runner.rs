//! The engine behind the batching queue: the [`BatchRunner`] the queue's engine thread drives,
//! and the engines a reload hands it.
use crate::errors::ServeError;
use crate::queue::{BatchRunner, Fatal};
use evadrive_engine::SceneResult;
use evadrive_engine::ValidScene;

/// The engine behind the queue. A device fault (`engine_adapter::plan`'s `Err`) is returned
/// as [`Fatal`]: the queue answers the batch INTERNAL and fails the replica, as for a panic.
pub struct EngineRunner {
    pub engine: evadrive_engine::Engine,
    /// Engines loaded and warmed by a reload, by the generation they serve; [`BatchRunner::switch`]
    /// takes one.
    pub next: ReloadedEngines,
    pub metrics: std::sync::Arc<crate::metrics::Metrics>,
    pub backend: String,
    /// Test-only fault injection (`--inject-engine-panic-at-batch`): panic on this batch.
    pub panic_at_batch: Option<u64>,
    /// Test-only fault injection (`--inject-device-fault-at-batch`): the device fails (is
    /// destroyed) before this batch.
    pub device_fault_at_batch: Option<u64>,
    pub batches: u64,
}

/// Reloaded engines waiting for the engine thread to switch to them.
pub type ReloadedEngines =
    std::sync::Arc<std::sync::Mutex<std::collections::BTreeMap<u64, evadrive_engine::Engine>>>;

impl BatchRunner for EngineRunner {
    type Scene = ValidScene;
    type Answer = SceneResult;

    fn switch(&mut self, generation: u64) {
        let mut next = self.next.lock().unwrap();
        // Older ones were superseded before the engine got to them.
        *next = next.split_off(&generation);
        match next.remove(&generation) {
            // The old engine is dropped here, on the engine thread, between batches.
            Some(engine) => self.engine = engine,
            None => tracing::error!(generation, "no engine loaded for this generation"),
        }
    }

    fn run(
        &mut self,
        scenes: Vec<ValidScene>,
    ) -> Result<Vec<Result<SceneResult, ServeError>>, Fatal> {
        let started = std::time::Instant::now();
        self.batches += 1;
        if self.panic_at_batch == Some(self.batches) {
            panic!("injected engine fault (batch {})", self.batches);
        }
        if self.device_fault_at_batch == Some(self.batches) {
            self.engine.inject_device_fault();
        }
        let out = crate::engine_adapter::plan(&self.engine, scenes)
            .map_err(|fault| Fatal(fault.to_string()))?;
        self.metrics
            .compute_duration
            .with_label_values(&[&self.backend])
            .observe(started.elapsed().as_secs_f64());
        Ok(out)
    }
}
