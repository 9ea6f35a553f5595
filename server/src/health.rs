//! One serving state, three views of it: grpc.health.v1 (for Kubernetes' gRPC probes and
//! grpc_health_probe), KServe's ServerReady/ModelReady, and plain HTTP `/readyz` on the metrics
//! port, which `evadrive-server probe` (the container's HEALTHCHECK) asks.
use std::io::{Read, Write};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use evadrive_proto::kserve::grpc_inference_service_server::GrpcInferenceServiceServer;
use evadrive_proto::planner::planner_server::PlannerServer;

use crate::kserve::KserveService;
use crate::planner::PlannerService;

/// SERVING after the warm-up batch; NOT_SERVING before it, while draining and after an engine
/// fault.
#[derive(Clone)]
pub struct Health {
    reporter: tonic_health::server::HealthReporter,
    serving: Arc<AtomicBool>,
}

impl Health {
    /// The state (NOT_SERVING) and the grpc.health.v1 service that reports it.
    pub async fn new() -> (
        Self,
        tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health>,
    ) {
        let (reporter, svc) = tonic_health::server::health_reporter();
        let h = Self {
            reporter,
            serving: Arc::new(AtomicBool::new(false)),
        };
        h.set(false).await;
        (h, svc)
    }

    /// The flag KServe's readiness calls and `/readyz` read.
    pub fn flag(&self) -> Arc<AtomicBool> {
        self.serving.clone()
    }

    pub async fn set(&self, serving: bool) {
        use tonic::server::NamedService;
        self.serving.store(serving, Ordering::Release);
        let status = if serving {
            tonic_health::ServingStatus::Serving
        } else {
            tonic_health::ServingStatus::NotServing
        };
        for name in [
            "",
            <PlannerServer<PlannerService> as NamedService>::NAME,
            <GrpcInferenceServiceServer<KserveService> as NamedService>::NAME,
        ] {
            self.reporter.set_service_status(name, status).await;
        }
    }
}

/// `/readyz` (200 SERVING or 503 NOT_SERVING) and `/livez` (200 while the process answers).
pub fn routes(serving: Arc<AtomicBool>) -> axum::Router {
    use axum::http::StatusCode;
    axum::Router::new()
        .route(
            "/readyz",
            axum::routing::get(move || {
                let up = serving.load(Ordering::Acquire);
                async move {
                    if up {
                        (StatusCode::OK, "SERVING\n")
                    } else {
                        (StatusCode::SERVICE_UNAVAILABLE, "NOT_SERVING\n")
                    }
                }
            }),
        )
        .route("/livez", axum::routing::get(|| async { "ok\n" }))
}

/// `evadrive-server probe`: asks `/readyz` of the server on this host (the metrics address,
/// with an unspecified IP read as loopback). Plain HTTP/1.0 over std, so the probe works with
/// TLS or a token on the gRPC port and needs no second binary in the image. Returns whether
/// the server is SERVING, printing what it saw.
pub fn probe(metrics_addr: SocketAddr, timeout: Duration) -> bool {
    let mut addr = metrics_addr;
    if addr.ip().is_unspecified() {
        addr.set_ip(match addr.ip() {
            IpAddr::V4(_) => IpAddr::V4(Ipv4Addr::LOCALHOST),
            IpAddr::V6(_) => IpAddr::V6(Ipv6Addr::LOCALHOST),
        });
    }
    let ask = || -> std::io::Result<String> {
        let mut s = TcpStream::connect_timeout(&addr, timeout)?;
        s.set_read_timeout(Some(timeout))?;
        s.set_write_timeout(Some(timeout))?;
        s.write_all(format!("GET /readyz HTTP/1.0\r\nHost: {addr}\r\n\r\n").as_bytes())?;
        let mut answer = Vec::new();
        s.take(4096).read_to_end(&mut answer)?;
        Ok(String::from_utf8_lossy(&answer).into_owned())
    };
    match ask() {
        Ok(answer) => {
            let status = answer.lines().next().unwrap_or("").to_string();
            let body = answer.split("\r\n\r\n").nth(1).unwrap_or("").trim();
            println!("{addr}: {status}: {body}");
            status.split_whitespace().nth(1) == Some("200")
        }
        Err(e) => {
            println!("{addr}: {e}");
            false
        }
    }
}
