//! evadrive-server: transport (tonic) -> validation -> batching queue -> engine -> backend.
//!
//! `main.rs` parses flags and calls [`run`]; the modules are public so integration tests and
//! tools can use the generated clients and the validation rules.
pub mod config;
pub mod engine_adapter;
pub mod engine_runner;
pub mod errors;
pub mod health;
pub mod kserve;
pub mod kserve_http;
pub mod listen;
pub mod metrics;
pub mod model;
pub mod planner;
pub mod queue;
pub mod record;
pub mod reload;
pub mod retention;
pub mod service;
pub mod telemetry;
#[cfg(test)]
mod test_model;
pub mod validate;
#[cfg(test)]
mod validate_tests;
pub mod wire;

/// The generated gRPC code and descriptor sets, in their own crate (shared with the client); the
/// server's modules use `evadrive_proto` directly, this keeps `evadrive_server::proto` working.
pub use evadrive_proto as proto;

use std::sync::Arc;
use std::time::Duration;

use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Status};

use crate::config::Args;
use crate::engine_runner::{EngineRunner, ReloadedEngines};
use crate::metrics::Metrics;
use crate::model::RequestLimits;
use crate::service::Admission;

/// Largest answer message: candidates of every round at the paper size stay far below it.
const MAX_ANSWER_BYTES: usize = 64 << 20;
/// Largest header block a client may send (ids and tokens included).
const MAX_HEADER_LIST_BYTES: u32 = 16 << 10;

/// Serves until SIGTERM or SIGINT, then drains and returns.
pub async fn run(args: Args) -> anyhow::Result<()> {
    if args.threads > 0 {
        rayon::ThreadPoolBuilder::new()
            .num_threads(args.threads)
            .build_global()?;
    }
    let metrics = Arc::new(Metrics::new());
    let (mut engine, backend, adapter) = engine_adapter::load(
        args.model.as_deref(),
        args.backend,
        args.allow_software,
        args.precision,
    )?;
    if let Some(s) = args.device_timeout_s {
        engine.set_device_timeout(Duration::from_secs(s));
    }
    if args.inject_device_fault_at_batch.is_some() && backend != "wgpu" {
        anyhow::bail!("--inject-device-fault-at-batch needs the wgpu backend, not {backend}");
    }
    let max_batch = args.max_batch.max(1);
    let scene_bytes = model::scene_request_bytes(engine.manifest());
    let limits = RequestLimits {
        max_batch,
        max_queue: args.max_queue.max(1),
        max_message_bytes: args
            .max_message_bytes
            .unwrap_or((4 * scene_bytes).max(1 << 20)),
        max_kserve_message_bytes: args
            .max_message_bytes
            .unwrap_or((4 * scene_bytes * max_batch).max(1 << 20)),
        max_stream_inflight: args.max_stream_inflight.max(1),
    };
    let dims = Arc::new(engine_adapter::dims(&engine, limits.clone()));
    let source = args
        .model
        .as_ref()
        .map_or("<embedded>".into(), |p| p.display().to_string());
    tracing::info!(model = %dims.name, version = %dims.version, %source, backend = %backend,
                   %adapter, "model loaded");
    metrics
        .model_info
        .with_label_values(&[
            &dims.name,
            &dims.format_version.to_string(),
            &backend,
            &adapter,
            &dims.version,
        ])
        .set(1);

    let pending = ReloadedEngines::default();
    let runner = EngineRunner {
        engine,
        next: pending.clone(),
        metrics: metrics.clone(),
        backend: backend.clone(),
        panic_at_batch: args.inject_engine_panic_at_batch,
        device_fault_at_batch: args.inject_device_fault_at_batch,
        batches: 0,
    };
    if let Some(n) = args.inject_engine_panic_at_batch {
        tracing::warn!(
            batch = n,
            "fault injection on: the engine will panic on this batch"
        );
    }
    if let Some(n) = args.inject_device_fault_at_batch {
        tracing::warn!(
            batch = n,
            "fault injection on: the device will be lost before this batch"
        );
    }
    let (queue, engine_thread) = queue::Queue::start(
        runner,
        queue::QueueLimits {
            max_batch: limits.max_batch,
            max_queue: limits.max_queue,
            max_queue_delay: Duration::from_micros(args.max_queue_delay_us),
        },
        metrics.clone(),
    );
    let recorder = match &args.record {
        Some(dir) => Some(Arc::new(record::Recorder::start(
            record::Options {
                dir: dir.clone(),
                max_bytes: args.record_max_bytes,
                max_age: Duration::from_secs(args.record_max_seconds),
                max_total_bytes: args.record_max_total_bytes,
                compression: args.record_compression,
                queue: args.record_queue,
            },
            dims.clone(),
            backend.clone(),
            metrics.clone(),
        )?)),
        None => None,
    };
    // OpenTelemetry (--otlp-endpoint): nothing at all when unset.
    let telemetry = match &args.otlp_endpoint {
        Some(endpoint) => Some(Arc::new(telemetry::Telemetry::start(endpoint)?)),
        None => None,
    };
    let core = Arc::new(
        Admission::new(
            queue.clone(),
            dims.clone(),
            metrics.clone(),
            backend,
            adapter,
            recorder.clone(),
        )
        .with_telemetry(telemetry.clone()),
    );
    let reloader = Arc::new(reload::Reloader {
        core: core.clone(),
        source: args.model.clone(),
        choice: args.backend,
        allow_software: args.allow_software,
        precision: args.precision,
        device_timeout: args.device_timeout_s.map(Duration::from_secs),
        pending,
        busy: Default::default(),
    });
    tokio::spawn(reload::on_sighup(reloader.clone(), args.reload_on_sighup));
    if args.watch_interval_s > 0 {
        let Some(folder) = args.model.clone() else {
            anyhow::bail!("--watch-interval-s needs --model (the embedded model cannot change)");
        };
        let every = Duration::from_secs(args.watch_interval_s);
        tokio::spawn(reload::watch(reloader.clone(), folder, every));
    }

    let (health, health_svc) = health::Health::new().await;

    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    let auth = Auth::new(args.auth_token.as_deref());
    if args.auth_token.is_some() && args.tls_cert.is_none() {
        tracing::warn!(
            "--auth-token is set without --tls-cert: the token crosses the network in clear text"
        );
    }
    let planner = proto::planner::planner_server::PlannerServer::new(planner::PlannerService {
        core: core.clone(),
    })
    .max_decoding_message_size(limits.max_message_bytes)
    .max_encoding_message_size(MAX_ANSWER_BYTES);
    let kserve = proto::kserve::grpc_inference_service_server::GrpcInferenceServiceServer::new(
        kserve::KserveService {
            core: core.clone(),
            ready: health.flag(),
            reloader: args.repository_api.then(|| reloader.clone()),
        },
    )
    .max_decoding_message_size(limits.max_kserve_message_bytes)
    .max_encoding_message_size(MAX_ANSWER_BYTES);

    // Windows large enough that a scene's features (0.5 MiB at the paper size) cross in one
    // round trip instead of waiting on WINDOW_UPDATEs.
    let mut builder = Server::builder()
        .initial_stream_window_size(4u32 << 20)
        .initial_connection_window_size(16u32 << 20)
        .max_concurrent_streams(args.max_concurrent_streams)
        .max_frame_size(Some(args.http2_max_frame_bytes))
        .http2_keepalive_interval(Some(Duration::from_secs(30)))
        .http2_max_header_list_size(MAX_HEADER_LIST_BYTES);
    if args.max_connection_age_s > 0 {
        builder = builder
            .max_connection_age(Duration::from_secs(args.max_connection_age_s))
            .max_connection_age_grace(Duration::from_secs(args.max_connection_age_grace_s));
    }
    if let (Some(cert), Some(key)) = (&args.tls_cert, &args.tls_key) {
        let identity = Identity::from_pem(std::fs::read(cert)?, std::fs::read(key)?);
        let mut tls = ServerTlsConfig::new()
            .identity(identity)
            .timeout(Duration::from_secs(args.tls_handshake_timeout_s));
        // Mutual TLS: a handshake without a certificate from these CAs fails.
        if let Some(ca) = &args.tls_client_ca {
            let pem = std::fs::read(ca)
                .map_err(|e| anyhow::anyhow!("--tls-client-ca {}: {e}", ca.display()))?;
            tls = tls.client_ca_root(tonic::transport::Certificate::from_pem(pem));
        }
        builder = builder.tls_config(tls)?;
    }
    // Per call: counted in flight on its connection (the idle limit), its body within
    // --body-timeout-s (listen/).
    let limits_listen = args.listen_limits();
    let router = builder
        .layer(listen::GrpcConnLayer::new(limits_listen, &metrics))
        .add_service(health_svc)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(tonic::service::interceptor::InterceptedService::new(
            planner,
            auth.clone(),
        ))
        .add_service(tonic::service::interceptor::InterceptedService::new(
            kserve,
            auth.clone(),
        ));

    let metrics_listener = listen::Acceptor::new(
        tokio::net::TcpListener::bind(args.metrics_addr).await?,
        "metrics",
        listen::Proto::Http1,
        limits_listen,
        &metrics,
    );
    let metrics_for_http = metrics.clone();
    let queue_for_http = queue.clone();
    let health_routes = health::routes(health.flag());
    tokio::spawn(async move {
        let app = health_routes.route(
            "/metrics",
            axum::routing::get(move || {
                let m = metrics_for_http.clone();
                m.queue_depth.set(queue_for_http.depth() as i64);
                async move {
                    (
                        [(
                            axum::http::header::CONTENT_TYPE,
                            "text/plain; version=0.0.4; charset=utf-8",
                        )],
                        m.render(),
                    )
                }
            }),
        );
        // Serves until the process exits (scrapes and probes answer while draining).
        listen::serve_http1(metrics_listener, app, None, std::future::pending()).await;
    });

    // KServe v2 HTTP/JSON (--http-addr): the same core, token and TLS as gRPC.
    let http = match args.http_addr {
        Some(addr) => {
            let tls = match (&args.tls_cert, &args.tls_key) {
                (Some(cert), Some(key)) => Some((
                    kserve_http::tls_acceptor(cert, key)?,
                    Duration::from_secs(args.tls_handshake_timeout_s),
                )),
                _ => None,
            };
            let app = kserve_http::router(kserve_http::HttpState {
                core: core.clone(),
                ready: health.flag(),
                auth: auth.clone(),
                max_body_bytes: limits.max_kserve_message_bytes,
            });
            let l = listen::Acceptor::new(
                tokio::net::TcpListener::bind(addr).await?,
                "http",
                listen::Proto::Http1,
                limits_listen,
                &metrics,
            );
            Some((l, app, tls))
        }
        None => None,
    };

    let listener = listen::Acceptor::new(
        tokio::net::TcpListener::bind(args.addr).await?,
        "grpc",
        listen::Proto::Http2,
        limits_listen,
        &metrics,
    );
    match &http {
        Some((l, ..)) => {
            tracing::info!(addr = %listener.local_addr()?, metrics = %args.metrics_addr,
                                        http = %l.local_addr()?, "listening")
        }
        None => {
            tracing::info!(addr = %listener.local_addr()?, metrics = %args.metrics_addr, "listening")
        }
    }

    // Warm up before reporting SERVING: one real batch of the largest size the queue forms,
    // at the most rounds, so the first callers meet no first-use costs.
    let warm_size = limits.max_batch.min(limits.max_queue);
    let warm: Vec<_> = (0..warm_size as u64)
        .map(|seed| engine_adapter::warmup_scene(&dims, seed))
        .collect();
    let warm_core = core.clone();
    let health_for_warm = health.clone();
    tokio::spawn(async move {
        match warm_core
            .plan("warmup", &warm_core.dims(), warm, None)
            .await
        {
            Ok(_) => {
                health_for_warm.set(true).await;
                tracing::info!("warm-up batch done; SERVING");
            }
            Err(e) => tracing::error!(error = %e, "warm-up failed; staying NOT_SERVING"),
        }
    });

    // SIGTERM/SIGINT: NOT_SERVING, stop accepting, refuse new scenes (UNAVAILABLE), answer
    // every admitted one, then exit. Long-lived streams (health Watch) do not hold the exit.
    let (stop_tx, mut stop_rx) = tokio::sync::watch::channel(false);
    let health_for_stop = health.clone();
    let mut faults = queue.faults();
    let shutdown = async move {
        tokio::select! {
            () = shutdown_signal() => tracing::info!("shutdown requested: draining admitted requests"),
            _ = faults.wait_for(|f| f.is_some()) => {
                tracing::error!("the engine failed: NOT_SERVING, answering what is queued, exiting");
            }
        }
        health_for_stop.set(false).await;
        let _ = stop_tx.send(true);
    };
    // The HTTP port stops accepting at the same moment and lets its requests in flight finish
    // (their scenes are drained with everyone else's below).
    let http_task = http.map(|(l, app, tls)| {
        let mut stop = stop_rx.clone();
        tokio::spawn(async move {
            let stopped = async move {
                let _ = stop.wait_for(|&s| s).await;
            };
            kserve_http::serve(l, app, tls, stopped).await;
        })
    });
    let drain_core = core.clone();
    let drained = async move {
        let _ = stop_rx.wait_for(|&s| s).await;
        drain_core.queue.close();
        drain_core.drained().await;
        // Let the last answers flush onto their connections.
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let serve = router.serve_with_incoming_shutdown(
        // Connections under --max-connections, their reads within the header and idle limits.
        listener.into_stream(),
        shutdown,
    );
    tokio::select! {
        r = serve => r?,
        () = drained => {}
    }
    if let Some(t) = http_task {
        // Answers already written flush; a connection still sending a body is not waited on.
        let _ = tokio::time::timeout(Duration::from_secs(1), t).await;
    }
    queue.close();
    let _ = tokio::task::spawn_blocking(move || engine_thread.join()).await;
    if let Some(r) = recorder {
        let _ = tokio::task::spawn_blocking(move || r.close()).await;
    }
    if let Some(t) = telemetry {
        // The last requests' spans go out before the exit.
        let _ = tokio::task::spawn_blocking(move || t.shutdown()).await;
    }
    if let Some(fault) = queue.failed() {
        // Crash-only: a non-zero exit so the orchestrator replaces this replica.
        anyhow::bail!("the engine failed: {fault}");
    }
    tracing::info!("stopped");
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("SIGTERM handler");
        tokio::select! {
            _ = ctrl_c => {},
            _ = term.recv() => {},
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}

/// The optional bearer token on the planning APIs (gRPC and HTTP).
#[derive(Clone)]
pub struct Auth(Option<Arc<str>>);

impl Auth {
    pub fn new(token: Option<&str>) -> Self {
        Auth(token.map(Arc::from))
    }

    /// Whether a request with this `authorization` value may pass: always without a token,
    /// else only with `Bearer <token>` (compared in constant time).
    pub fn allows(&self, authorization: Option<&str>) -> bool {
        let Some(token) = &self.0 else { return true };
        match authorization.and_then(|v| v.strip_prefix("Bearer ")) {
            Some(t) => constant_time_eq(t.as_bytes(), token.as_bytes()),
            None => false,
        }
    }
}

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let given = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        if self.allows(given) {
            Ok(req)
        } else {
            Err(errors::ServeError::Unauthenticated.into())
        }
    }
}

/// Equality whose time depends only on the lengths, not on where the bytes differ, so a
/// caller cannot find the token a byte at a time from response times.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = u8::from(a.len() != b.len());
    for i in 0..a.len().max(b.len()) {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0);
        diff |= x ^ y;
    }
    std::hint::black_box(diff) == 0
}

pub fn init_logs(json: bool) {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if json {
        b.json().init();
    } else {
        b.init();
    }
}

#[cfg(test)]
mod tests {
    use super::constant_time_eq;

    #[test]
    fn token_comparison() {
        assert!(constant_time_eq(b"secret", b"secret"));
        assert!(!constant_time_eq(b"secret", b"secreT"));
        assert!(!constant_time_eq(b"secret", b"secret2"));
        assert!(!constant_time_eq(b"", b"x"));
        assert!(constant_time_eq(b"", b""));
    }
}
