//! What the engine thread runs, and what a caller gets back: the interface between the queue
//! and the engine (`engine_runner.rs` implements it; the queue's tests use fakes).
use std::time::Duration;

use crate::errors::ServeError;

/// What the engine thread runs: one batch of independent scenes.
pub trait BatchRunner: Send + 'static {
    type Scene: Send + 'static;
    type Answer: Send + 'static;
    /// One answer per scene, in order; `Err` when the engine can serve nothing more (it is
    /// then treated like a panic: the replica fails).
    fn run(
        &mut self,
        scenes: Vec<Self::Scene>,
    ) -> Result<Vec<Result<Self::Answer, ServeError>>, Fatal>;
    /// Every later batch belongs to `generation` (a reload happened): serve from its model.
    fn switch(&mut self, generation: u64) {
        let _ = generation;
    }
}

/// A fault that leaves the engine unusable (a device fault), with its message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fatal(pub String);

/// The answer delivered to a caller, with where its time went.
pub struct Delivered<A> {
    pub answer: Result<A, ServeError>,
    pub queue: Duration,
    pub compute: Duration,
    pub batch_size: usize,
}
