//! The request path's side of recording: a [`Pending`] record, started when a request is
//! admitted and finished with its answers or its refusal, goes to the writer thread through the
//! [`Recorder`]'s bounded channel, never waiting (a full channel drops and counts it). A KServe
//! request's scenes are rebuilt here as their native equivalents.
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::SystemTime;

use evadrive_proto::planner as pb;
use evadrive_proto::wire;

use crate::errors::ServeError;
use crate::metrics::Metrics;
use crate::model::ServedModel;
use crate::queue::Delivered;
use evadrive_engine::SceneResult;
use evadrive_engine::ValidScene;

use super::plan_record::{Outcome, PlanRecord, SceneMeta};
use super::writer::{Msg, Options, Writer};

/// Where a request came from, and what the recorder needs of it beyond the validated scenes.
pub enum Origin {
    /// The native API's request as the caller sent it (moved, not copied).
    Native(pb::PlanRequest),
    /// A KServe request: its id; the scenes are recorded as native equivalents.
    Kserve(String),
    /// Anything else (none today): recorded from the scenes without an id.
    Other,
}

/// Started when a request is admitted; finished with its answers or its refusal.
pub struct Pending {
    api: &'static str,
    dims: Arc<ServedModel>,
    arrival: SystemTime,
    requests: Vec<pb::PlanRequest>,
    meta: Vec<SceneMeta>,
    rebuilt: bool,
    trace: Option<(String, String)>,
}

impl Pending {
    pub fn new(
        dims: &Arc<ServedModel>,
        api: &'static str,
        scenes: &[ValidScene],
        origin: Origin,
    ) -> Self {
        let arrival = SystemTime::now();
        let meta = scenes
            .iter()
            .map(|s| SceneMeta {
                preference: s.preference,
                iterations: s.iterations,
                guidance: s.guidance,
                seed: s.seed,
                history: s.history.clone(),
            })
            .collect();
        let rebuilt = !matches!(origin, Origin::Native(_));
        let requests = match origin {
            Origin::Native(r) => vec![r],
            Origin::Kserve(id) => scenes
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let id = if scenes.len() == 1 {
                        id.clone()
                    } else {
                        format!("{id}/{i}")
                    };
                    native_equivalent(dims, s, id)
                })
                .collect(),
            Origin::Other => scenes
                .iter()
                .map(|s| native_equivalent(dims, s, String::new()))
                .collect(),
        };
        Pending {
            api,
            dims: dims.clone(),
            arrival,
            requests,
            meta,
            rebuilt,
            trace: None,
        }
    }

    /// Records the request's OpenTelemetry trace id and span id (hex) with its scenes.
    pub fn trace(&mut self, trace_id: String, span_id: String) {
        self.trace = Some((trace_id, span_id));
    }

    /// Whether the requests were rebuilt from validated scenes (their weights need
    /// `exact_weights.rs`).
    fn rebuilt(&self) -> bool {
        self.rebuilt
    }

    /// `dims`: the model that planned them (after a reload raced the admission, not the one
    /// the request was validated against).
    pub fn answered(
        mut self,
        rec: &Recorder,
        dims: &Arc<ServedModel>,
        out: &[Delivered<SceneResult>],
    ) {
        self.dims = dims.clone();
        let answers = out
            .iter()
            .map(|d| {
                let a = match &d.answer {
                    Ok(a) => Ok(a.clone()),
                    Err(e) => Err(clone_error(e)),
                };
                (a, d.queue, d.compute, d.batch_size)
            })
            .collect();
        rec.submit(self.finish(Outcome::Answered(answers)));
    }

    pub fn refused(self, rec: &Recorder, e: &ServeError) {
        rec.submit(self.finish(Outcome::Refused(e.code() as i32, e.to_string())));
    }

    fn finish(self, outcome: Outcome) -> PlanRecord {
        PlanRecord {
            api: self.api,
            rebuilt: self.rebuilt(),
            dims: self.dims,
            arrival: self.arrival,
            answered: SystemTime::now(),
            requests: self.requests,
            meta: self.meta,
            outcome,
            trace: self.trace,
        }
    }
}

fn clone_error(e: &ServeError) -> ServeError {
    match e {
        ServeError::Invalid { field, reason } => ServeError::invalid(field, reason),
        ServeError::QueueFull { queued, capacity } => ServeError::QueueFull {
            queued: *queued,
            capacity: *capacity,
        },
        ServeError::ShuttingDown => ServeError::ShuttingDown,
        ServeError::DeadlineExceeded => ServeError::DeadlineExceeded,
        ServeError::UnknownModel(m) => ServeError::UnknownModel(m.clone()),
        ServeError::Unauthenticated => ServeError::Unauthenticated,
        ServeError::Engine(m) => ServeError::Engine(m.clone()),
        ServeError::EngineFailed => ServeError::EngineFailed,
        ServeError::TooLarge { limit } => ServeError::TooLarge { limit: *limit },
    }
}

/// The native request that plans `s` as it was planned: f32 features, and a preset when the
/// preference is one bit for bit, else its weights (made exact by the writer thread,
/// `exact_weights.rs`).
pub fn native_equivalent(
    dims: &ServedModel,
    s: &ValidScene,
    request_id: String,
) -> pb::PlanRequest {
    let preset = dims
        .presets
        .iter()
        .find(|(_, w)| w.map(f32::to_bits) == s.preference.map(f32::to_bits))
        .and_then(|(name, _)| wire::preset_named(name));
    // Non-preset weights: the writer thread makes them replay bit for bit
    // (`weights_normalising_to`).
    let mut req =
        crate::wire::plan_request(s, dims.n_image_tokens, dims.d_image, request_id, false);
    if let Some(p) = preset {
        req.preference = Some(pb::Preference {
            kind: Some(pb::preference::Kind::Preset(p as i32)),
        });
    }
    req
}

/// The recorder: a bounded channel and the writer thread behind it.
pub struct Recorder {
    tx: SyncSender<Msg>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
    metrics: Arc<Metrics>,
}

impl Recorder {
    pub fn start(
        opts: Options,
        dims: Arc<ServedModel>,
        backend: String,
        metrics: Arc<Metrics>,
    ) -> anyhow::Result<Self> {
        std::fs::create_dir_all(&opts.dir)
            .map_err(|e| anyhow::anyhow!("--record {}: {e}", opts.dir.display()))?;
        let (tx, rx) = std::sync::mpsc::sync_channel(opts.queue.max(1));
        let mut w = Writer::new(opts, dims, backend, metrics.clone());
        let thread = std::thread::Builder::new()
            .name("evadrive-record".into())
            .spawn(move || w.run(rx))?;
        Ok(Recorder {
            tx,
            thread: Mutex::new(Some(thread)),
            metrics,
        })
    }

    /// Hands a record to the writer, or drops and counts it; never waits.
    pub fn submit(&self, r: PlanRecord) {
        let scenes = r.requests.len() as u64;
        match self.tx.try_send(Msg::Plan(Box::new(r))) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => self
                .metrics
                .record_dropped
                .with_label_values(&["queue_full"])
                .inc_by(scenes),
            Err(TrySendError::Disconnected(_)) => self
                .metrics
                .record_dropped
                .with_label_values(&["stopped"])
                .inc_by(scenes),
        }
    }

    /// Writes what is queued, closes the file and stops the writer.
    pub fn close(&self) {
        let _ = self.tx.send(Msg::Stop);
        if let Some(t) = self.thread.lock().unwrap().take() {
            let _ = t.join();
        }
    }
}
