//! OpenTelemetry traces (`--otlp-endpoint`): OTLP over gRPC, on the server's own tonic.
//!
//! Every planning request gets a server span (`evadrive.v1.Planner/Plan`, `.../PlanStream` per
//! scene, `inference.GRPCInferenceService/ModelInfer`, `POST /v2/models/{model}/infer`), a
//! child of the caller's W3C `traceparent` (and `tracestate`) when it sent one, else the root of
//! a new trace. Its children:
//! - `queue`: admission to the start of the scene's batch;
//! - `compute`: the batch, with `evadrive.batch_size`, `evadrive.iterations` (K),
//!   `evadrive.backend` and `evadrive.model_version`;
//! - `encode`: building the answer message from the engine's results.
//!
//! A batch serves scenes of many traces, so each request gets its own `compute` span with the
//! batch's timings (one per batch its scenes ran in), parented to its request span: each trace
//! then shows its whole latency as one tree, with no cross-trace links to follow. The queue and
//! compute spans are made after the fact from the durations the queue measured
//! ([`crate::queue::Delivered`]), so the engine thread is not instrumented at all.
//!
//! Off when no endpoint is set: no exporter, no provider, and the request path only checks an
//! `Option` ([`crate::service::Admission::telemetry`]). Spans are exported by the SDK's batch
//! processor on its own thread (the tonic channel's I/O runs on the tokio runtime); a full
//! buffer drops spans rather than slowing requests; [`Telemetry::shutdown`] flushes the rest.
use std::time::{Duration, Instant, SystemTime};

use opentelemetry::propagation::{Extractor, TextMapPropagator};
use opentelemetry::trace::{
    Span as _, SpanBuilder, SpanKind, Status, TraceContextExt, TracerProvider as _,
};
use opentelemetry::{Context, KeyValue};
use opentelemetry_otlp::{WithExportConfig, WithTonicConfig};
use opentelemetry_sdk::propagation::TraceContextPropagator;
use opentelemetry_sdk::trace::{SdkTracer, SdkTracerProvider};

use crate::errors::ServeError;
use crate::queue::Delivered;
use evadrive_engine::SceneResult;

/// The tracer behind `--otlp-endpoint`.
pub struct Telemetry {
    provider: SdkTracerProvider,
    tracer: SdkTracer,
    propagator: TraceContextPropagator,
}

/// Reads `traceparent` / `tracestate` from gRPC metadata or HTTP headers.
struct Headers<'a>(&'a axum::http::HeaderMap);

impl Extractor for Headers<'_> {
    fn get(&self, key: &str) -> Option<&str> {
        self.0.get(key).and_then(|v| v.to_str().ok())
    }
    fn keys(&self) -> Vec<&str> {
        self.0.keys().map(|k| k.as_str()).collect()
    }
}

impl Telemetry {
    /// Builds the exporter and the provider. Call inside the tokio runtime: the exporter's
    /// channel runs its connection there (it connects lazily, so an unreachable collector does
    /// not stop the server; its spans are dropped).
    pub fn start(endpoint: &str) -> anyhow::Result<Self> {
        let mut exporter = opentelemetry_otlp::SpanExporter::builder()
            .with_tonic()
            .with_endpoint(endpoint);
        if endpoint.starts_with("https://") {
            exporter = exporter.with_tls_config(
                opentelemetry_otlp::tonic_types::transport::ClientTlsConfig::new()
                    .with_enabled_roots(),
            );
        }
        let exporter = exporter
            .build()
            .map_err(|e| anyhow::anyhow!("--otlp-endpoint {endpoint}: {e}"))?;
        let mut resource = opentelemetry_sdk::Resource::builder()
            .with_attribute(KeyValue::new("service.version", env!("CARGO_PKG_VERSION")));
        // OTEL_SERVICE_NAME (and OTEL_RESOURCE_ATTRIBUTES) are read by the SDK and win.
        if std::env::var_os("OTEL_SERVICE_NAME").is_none() {
            resource = resource.with_service_name("evadrive-server");
        }
        let provider = SdkTracerProvider::builder()
            .with_batch_exporter(exporter)
            .with_resource(resource.build())
            .build();
        let tracer = provider.tracer("evadrive-server");
        tracing::info!(%endpoint, "OpenTelemetry: exporting traces (OTLP/gRPC)");
        Ok(Telemetry {
            provider,
            tracer,
            propagator: TraceContextPropagator::new(),
        })
    }

    /// The caller's trace context (`traceparent`, `tracestate`), or none.
    pub fn parent(&self, headers: &axum::http::HeaderMap) -> Context {
        self.propagator.extract(&Headers(headers))
    }

    /// A gRPC request's server span, e.g. `grpc("evadrive.v1.Planner", "Plan", ..)`.
    pub fn grpc(
        &self,
        service: &'static str,
        method: &'static str,
        api: &'static str,
        parent: &Context,
    ) -> RequestSpan {
        let attributes = vec![
            KeyValue::new("rpc.system", "grpc"),
            KeyValue::new("rpc.service", service),
            KeyValue::new("rpc.method", method),
            KeyValue::new("evadrive.api", api),
        ];
        self.request(format!("{service}/{method}"), attributes, false, parent)
    }

    /// An HTTP request's server span, named `POST <route>`.
    pub fn http(&self, route: &'static str, api: &'static str, parent: &Context) -> RequestSpan {
        let attributes = vec![
            KeyValue::new("http.request.method", "POST"),
            KeyValue::new("http.route", route),
            KeyValue::new("evadrive.api", api),
        ];
        self.request(format!("POST {route}"), attributes, true, parent)
    }

    fn request(
        &self,
        name: String,
        attributes: Vec<KeyValue>,
        http: bool,
        parent: &Context,
    ) -> RequestSpan {
        let clock = (SystemTime::now(), Instant::now());
        let span = SpanBuilder::from_name(name)
            .with_kind(SpanKind::Server)
            .with_start_time(clock.0)
            .with_attributes(attributes)
            .start_with_context(&self.tracer, parent);
        RequestSpan {
            cx: parent.with_span(span),
            tracer: self.tracer.clone(),
            clock,
            encode: None,
            http,
        }
    }

    /// Exports what is buffered and stops the exporter (blocks: call off the runtime's
    /// worker threads, e.g. in `spawn_blocking`).
    pub fn shutdown(&self) {
        if let Err(e) = self.provider.shutdown_with_timeout(Duration::from_secs(5)) {
            tracing::warn!(error = %e, "OpenTelemetry: shutdown");
        }
    }
}

/// One request's server span and the clock its children are placed on.
pub struct RequestSpan {
    /// The parent context with the request's span in it.
    cx: Context,
    tracer: SdkTracer,
    /// Wall clock and monotonic clock at the span's start: every time of the request's spans
    /// is an [`Instant`] placed on the wall clock through them, so they order consistently.
    clock: (SystemTime, Instant),
    encode: Option<opentelemetry_sdk::trace::Span>,
    http: bool,
}

impl RequestSpan {
    /// The trace id, 32 lowercase hex digits.
    pub fn trace_id(&self) -> String {
        self.cx.span().span_context().trace_id().to_string()
    }

    /// The request span's id, 16 lowercase hex digits.
    pub fn span_id(&self) -> String {
        self.cx.span().span_context().span_id().to_string()
    }

    fn wall(&self, t: Instant) -> SystemTime {
        let (wall, mono) = self.clock;
        match t.checked_duration_since(mono) {
            Some(d) => wall + d,
            None => wall - mono.duration_since(t),
        }
    }

    /// A finished child span from `from` to `to`, marked failed with `error`.
    fn child(
        &self,
        name: &'static str,
        (from, to): (Instant, Instant),
        attributes: Vec<KeyValue>,
        error: Option<String>,
    ) {
        let mut span = SpanBuilder::from_name(name)
            .with_kind(SpanKind::Internal)
            .with_start_time(self.wall(from))
            .with_attributes(attributes)
            .start_with_context(&self.tracer, &self.cx);
        if let Some(message) = error {
            span.set_status(Status::error(message));
        }
        span.end_with_timestamp(self.wall(to));
    }

    /// The `queue` and `compute` spans of a request admitted at `admitted` whose answers are
    /// `answers` (scene `i` ran `ks[i]` rounds): one pair per batch its scenes ran in (scenes of
    /// one batch share their queue and compute times). A scene dropped before compute
    /// (deadline, engine fault) has only its queue span, marked with the error.
    pub fn batches(
        &self,
        admitted: Instant,
        answers: &[Delivered<SceneResult>],
        ks: &[usize],
        backend: &str,
        model_version: &str,
    ) {
        let mut groups: Vec<(&Delivered<SceneResult>, usize, usize)> = Vec::new();
        for (d, &k) in answers.iter().zip(ks) {
            match groups.iter_mut().find(|(g, ..)| {
                (g.queue, g.compute, g.batch_size) == (d.queue, d.compute, d.batch_size)
            }) {
                Some((_, scenes, max_k)) => {
                    *scenes += 1;
                    *max_k = (*max_k).max(k);
                }
                None => groups.push((d, 1, k)),
            }
        }
        for (d, scenes, k) in groups {
            let started = admitted + d.queue;
            let error = d.answer.as_ref().err().map(|e| e.to_string());
            let ran = d.batch_size > 0;
            self.child(
                "queue",
                (admitted, started),
                vec![KeyValue::new("evadrive.scenes", scenes as i64)],
                if ran { None } else { error.clone() },
            );
            if ran {
                self.child(
                    "compute",
                    (started, started + d.compute),
                    vec![
                        KeyValue::new("evadrive.batch_size", d.batch_size as i64),
                        KeyValue::new("evadrive.iterations", k as i64),
                        KeyValue::new("evadrive.backend", backend.to_string()),
                        KeyValue::new("evadrive.model_version", model_version.to_string()),
                        KeyValue::new("evadrive.scenes", scenes as i64),
                    ],
                    error,
                );
            }
        }
    }

    /// Starts the `encode` span (building the answer); it ends with the request ([`finish`]).
    pub fn begin_encode(&mut self) {
        self.encode = Some(
            SpanBuilder::from_name("encode")
                .with_kind(SpanKind::Internal)
                .with_start_time(self.wall(Instant::now()))
                .start_with_context(&self.tracer, &self.cx),
        );
    }

    /// Ends the request's span (and an open `encode` span) with its outcome.
    pub fn finish(mut self, error: Option<&ServeError>) {
        let now = self.wall(Instant::now());
        if let Some(mut e) = self.encode.take() {
            e.end_with_timestamp(now);
        }
        let span = self.cx.span();
        match error {
            Some(e) => {
                span.set_status(Status::error(e.to_string()));
                span.set_attribute(self.outcome(e.code() as i64, e.http_status()));
            }
            None => span.set_attribute(self.outcome(0, 200)),
        }
        span.end_with_timestamp(now);
    }

    fn outcome(&self, grpc: i64, http: u16) -> KeyValue {
        if self.http {
            KeyValue::new("http.response.status_code", http as i64)
        } else {
            KeyValue::new("rpc.grpc.status_code", grpc)
        }
    }
}

/// Ends `span`, if tracing is on, with the request's outcome.
pub fn finish<T>(span: Option<RequestSpan>, result: &Result<T, ServeError>) {
    if let Some(s) = span {
        s.finish(result.as_ref().err());
    }
}
