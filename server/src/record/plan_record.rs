//! One request's record on its way from the request path (`capture.rs`) to the writer thread.
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use evadrive_proto::planner as pb;

use crate::errors::ServeError;
use crate::model::ServedModel;
use evadrive_engine::SceneResult;

/// The small per-scene facts the response and the picture need.
pub(super) struct SceneMeta {
    pub(super) preference: [f32; 5],
    pub(super) iterations: usize,
    pub(super) guidance: usize,
    pub(super) seed: u64,
    pub(super) history: Vec<f32>,
}

pub(super) enum Outcome {
    Answered(Vec<(Result<SceneResult, ServeError>, Duration, Duration, usize)>),
    Refused(i32, String),
}

/// One request (one or more scenes) and its outcome, on its way to the writer.
pub struct PlanRecord {
    pub(super) api: &'static str,
    /// The model that planned (or refused) it: its version tags the recorded answer.
    pub(super) dims: Arc<ServedModel>,
    pub(super) arrival: SystemTime,
    pub(super) answered: SystemTime,
    pub(super) requests: Vec<pb::PlanRequest>,
    pub(super) meta: Vec<SceneMeta>,
    pub(super) rebuilt: bool,
    pub(super) outcome: Outcome,
    /// The OpenTelemetry trace id and request span id (hex), when tracing is on.
    pub(super) trace: Option<(String, String)>,
}
