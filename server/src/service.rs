//! What both APIs share: admission into the queue, waiting for the answer, and accounting.
use std::sync::Arc;
use std::time::{Duration, Instant};

use tonic::Code;

use crate::errors::{code_label, ServeError};
use crate::metrics::Metrics;
use crate::model::ServedModel;
use crate::queue::{Delivered, Queue};
use crate::record::{Origin, Pending};
use evadrive_engine::SceneResult;
use evadrive_engine::ValidScene;

pub type PlanQueue = Queue<ValidScene, SceneResult>;

/// The server gives up on a scene this long before the caller's deadline, so the caller gets
/// DEADLINE_EXCEEDED from us (tonic's own deadline enforcement answers CANCELLED).
const DEADLINE_MARGIN: Duration = Duration::from_millis(5);

/// A request's answers and the model that planned them (tag answers with its version and
/// shape them with its sizes).
pub struct Served {
    pub dims: Arc<ServedModel>,
    pub answers: Vec<Delivered<SceneResult>>,
}

/// The state every handler holds.
pub struct Admission {
    pub queue: Arc<PlanQueue>,
    /// The model new requests are validated against and run on; a reload replaces it
    /// ([`Admission::publish`], under the queue's lock).
    model: std::sync::RwLock<Arc<ServedModel>>,
    pub metrics: Arc<Metrics>,
    pub backend: String,
    pub adapter: String,
    /// Scenes admitted and not yet answered, for the shutdown drain.
    pub inflight: std::sync::atomic::AtomicUsize,
    /// The MCAP recorder (`--record`), if any.
    pub recorder: Option<Arc<crate::record::Recorder>>,
    /// OpenTelemetry (`--otlp-endpoint`), if on ([`Admission::with_telemetry`]).
    pub telemetry: Option<Arc<crate::telemetry::Telemetry>>,
}

struct InflightGuard<'a>(&'a std::sync::atomic::AtomicUsize, usize);

impl Drop for InflightGuard<'_> {
    fn drop(&mut self) {
        self.0
            .fetch_sub(self.1, std::sync::atomic::Ordering::AcqRel);
    }
}

impl Admission {
    pub fn new(
        queue: Arc<PlanQueue>,
        dims: Arc<ServedModel>,
        metrics: Arc<Metrics>,
        backend: String,
        adapter: String,
        recorder: Option<Arc<crate::record::Recorder>>,
    ) -> Self {
        Admission {
            queue,
            model: std::sync::RwLock::new(dims),
            metrics,
            backend,
            adapter,
            inflight: Default::default(),
            recorder,
            telemetry: None,
        }
    }

    /// Traces requests to `telemetry`'s exporter.
    pub fn with_telemetry(mut self, telemetry: Option<Arc<crate::telemetry::Telemetry>>) -> Self {
        self.telemetry = telemetry;
        self
    }

    /// The model serving new requests now. A handler validates against one snapshot and
    /// passes it to [`Admission::plan_traced`].
    pub fn dims(&self) -> Arc<ServedModel> {
        self.model.read().unwrap().clone()
    }

    /// Makes `dims` the current model (the reloader calls it inside the queue's generation
    /// change).
    pub fn publish(&self, dims: Arc<ServedModel>) {
        *self.model.write().unwrap() = dims;
    }

    /// Admits a request's scenes, validated against `dims` (a [`Admission::dims`] snapshot), and
    /// waits for all their answers, untraced and recorded from the scenes (the warm-up).
    pub async fn plan(
        &self,
        api: &'static str,
        dims: &Arc<ServedModel>,
        scenes: Vec<ValidScene>,
        timeout: Option<Duration>,
    ) -> Result<Served, ServeError> {
        self.plan_traced(api, dims, scenes, timeout, Origin::Other, None)
            .await
    }

    /// [`Admission::plan`] for the APIs: `origin` tells the recorder where the scenes came from;
    /// with a `trace`, its queue and compute spans are added to it (the caller ends it) and
    /// its trace id goes into the recording. `timeout` is the caller's gRPC deadline, if any:
    /// a scene still queued when it passes is dropped before compute.
    ///
    /// A reload can land between a handler's snapshot and its admission (microseconds). The
    /// scenes are then admitted under the new model: the engine checks every scene's sizes
    /// against its own model before planning (a scene that no longer fits is refused
    /// INVALID_ARGUMENT, never planned), and [`Served::dims`] is the model that ran them.
    pub async fn plan_traced(
        &self,
        api: &'static str,
        dims: &Arc<ServedModel>,
        scenes: Vec<ValidScene>,
        timeout: Option<Duration>,
        origin: Origin,
        trace: Option<&crate::telemetry::RequestSpan>,
    ) -> Result<Served, ServeError> {
        let started = Instant::now();
        let mut dims = dims.clone();
        let record = match &self.recorder {
            Some(r) if api != "warmup" => {
                let mut p = Pending::new(&dims, api, &scenes, origin);
                if let Some(t) = trace {
                    p.trace(t.trace_id(), t.span_id());
                }
                Some((r, p))
            }
            _ => None,
        };
        let ks: Vec<usize> = scenes.iter().map(|s| s.iterations).collect();
        let deadline = timeout
            .and_then(|t| started.checked_add(t.min(MAX_DEADLINE).saturating_sub(DEADLINE_MARGIN)));
        let n = scenes.len();
        self.inflight
            .fetch_add(n, std::sync::atomic::Ordering::AcqRel);
        let _guard = InflightGuard(&self.inflight, n);
        let mut scenes = scenes;
        // The scenes' enqueue time (to within the lock): where their queue spans start.
        let enqueued = Instant::now();
        let admitted = loop {
            match self.queue.submit_for(dims.generation, scenes, deadline) {
                Ok(crate::queue::Admission::Stale(back)) => {
                    scenes = back;
                    dims = self.dims();
                }
                other => break other,
            }
        };
        let tickets = match admitted.map(|a| a.admitted().expect("not stale")) {
            Ok(t) => t,
            Err(e) => {
                self.count(api, e.code(), ks.len());
                if let Some((r, p)) = record {
                    p.refused(r, &e);
                }
                return Err(e);
            }
        };
        let mut out = Vec::with_capacity(tickets.len());
        for t in tickets {
            let d = match deadline {
                Some(at) => match tokio::time::timeout_at(at.into(), t).await {
                    Ok(d) => d,
                    Err(_) => {
                        self.count(api, tonic::Code::DeadlineExceeded, ks.len());
                        return Err(ServeError::DeadlineExceeded);
                    }
                },
                None => t.await,
            }
            .map_err(|_| ServeError::Engine("the engine thread stopped".into()))?;
            out.push(d);
        }
        let elapsed = started.elapsed().as_secs_f64();
        if let Some(t) = trace {
            t.batches(enqueued, &out, &ks, &self.backend, &dims.version);
        }
        if let Some((r, p)) = record {
            p.answered(r, &dims, &out);
        }
        let mut first_err = None;
        for (d, k) in out.iter().zip(&ks) {
            let code = match &d.answer {
                Ok(a) => {
                    for r in &a.rounds {
                        self.metrics.front_size.observe(r.front.len() as f64);
                    }
                    self.metrics
                        .rounds
                        .with_label_values(&[&k.to_string()])
                        .inc_by(*k as u64);
                    Code::Ok
                }
                Err(e) => e.code(),
            };
            self.metrics
                .request_duration
                .with_label_values(&[api, &k.to_string()])
                .observe(elapsed);
            self.metrics
                .requests
                .with_label_values(&[api, code_label(code)])
                .inc();
            if code != Code::Ok && first_err.is_none() {
                first_err = Some(code);
            }
        }
        if first_err.is_some() {
            // A request is answered whole or not at all; report the first failure.
            let e = out.into_iter().find_map(|d| d.answer.err()).unwrap();
            return Err(e);
        }
        Ok(Served { dims, answers: out })
    }

    /// Waits until every admitted scene has been answered.
    pub async fn drained(&self) {
        while self.inflight.load(std::sync::atomic::Ordering::Acquire) > 0 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    pub fn count(&self, api: &str, code: Code, n: usize) {
        self.metrics
            .requests
            .with_label_values(&[api, code_label(code)])
            .inc_by(n as u64);
    }
}

/// The longest deadline the server honours: a caller's larger `grpc-timeout` is cut to this, so
/// no header value can overflow the clock arithmetic.
pub const MAX_DEADLINE: Duration = Duration::from_secs(3600);

/// The caller's gRPC deadline, from the `grpc-timeout` header, as the gRPC spec writes it:
/// 1 to 8 ASCII digits and a unit (H, M, S, m, u, n); anything else is no deadline (as tonic
/// treats it), and the value is capped at [`MAX_DEADLINE`].
pub fn grpc_timeout(meta: &tonic::metadata::MetadataMap) -> Option<Duration> {
    parse_grpc_timeout(meta.get("grpc-timeout")?.to_str().ok()?)
}

fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if !v.is_ascii() {
        return None; // and split_at below stays on a character boundary
    }
    let (num, unit) = v.split_at(v.len().checked_sub(1)?);
    if num.is_empty() || num.len() > 8 || !num.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = num.parse().ok()?; // < 10^8: every product below fits in u64
    let d = match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    };
    Some(d.min(MAX_DEADLINE))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_follows_the_spec_and_is_capped() {
        assert_eq!(parse_grpc_timeout("250m"), Some(Duration::from_millis(250)));
        assert_eq!(parse_grpc_timeout("99999999H"), Some(MAX_DEADLINE));
        assert_eq!(parse_grpc_timeout("18446744073709551615S"), None); // > 8 digits
        for bad in ["", "S", "1", "+5S", "-1S", "1.5S", "5s", "12345678x", "5é"] {
            assert_eq!(parse_grpc_timeout(bad), None, "{bad:?}");
        }
    }
}
