//! Slow and idle clients on every listener (gRPC, KServe HTTP, metrics): a cap on open
//! connections, and time limits for a request's headers, its body and an idle keep-alive
//! connection (`--max-connections`, `--header-timeout-s`, `--body-timeout-s`,
//! `--idle-timeout-s`).
//!
//! [`Acceptor`] accepts TCP connections up to the cap; one more is accepted and closed at once
//! (counted in `evadrive_refused_connections_total`, logged at most every 10 s), so the kernel's
//! backlog never fills with callers that wait for nothing. Each accepted [`Conn`] holds its
//! permit and the `evadrive_open_connections` gauge until it is dropped.
//!
//! A [`Conn`] enforces the header and idle limits on its reads, from what its requests do
//! ([`Activity`]: requests in flight, counted by [`track`] on HTTP/1 and [`GrpcConnLayer`] on
//! gRPC). While no request is in flight:
//! - HTTP/1: a new connection's first request head must arrive within the header limit of the
//!   accept; after an answer the next request's first byte within the idle limit, and its head
//!   within the header limit of that byte (nginx's `client_header_timeout` and
//!   `keepalive_timeout`);
//! - HTTP/2 (gRPC): the 24-byte connection preface within the header limit of the accept; then
//!   the connection may stay without a call for the idle limit (HTTP/2 pings, which keep it
//!   busy at the byte level, do not count). A half-sent HEADERS block is not a call, so it
//!   falls under the idle limit.
//!
//! When a limit passes, reads end (EOF): hyper closes the connection. The body limit is the
//! longest wait for the next piece of a request body ([`TimeoutBody`], nginx's
//! `client_body_timeout`): HTTP/1 answers 408 and closes; a gRPC call fails (its stream is
//! reset) except on the bidirectional streams (`PlanStream`, reflection), whose callers may
//! pause between messages; those stay bounded by `--max-concurrent-streams` and
//! `--max-connection-age-s`.
use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::Bytes;
use axum::http::{Request, Response};
use prometheus::{IntCounter, IntGauge};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};

use crate::metrics::Metrics;

mod body;
mod conn;
mod grpc;
pub use body::*;
pub use conn::*;
pub use grpc::*;

type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// The `listener` label values (the metrics own them, so metrics.rs needs nothing of this file).
pub use crate::metrics::LISTENERS;

/// The slow-client limits of one listener.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    pub max_connections: usize,
    pub header_timeout: Duration,
    pub body_timeout: Duration,
    pub idle_timeout: Duration,
}

/// Which protocol a listener speaks, for which reads count as a request's head.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Proto {
    Http1,
    Http2,
}

/// The HTTP/2 connection preface (RFC 9113 §3.4).
const H2_PREFACE_LEN: u64 = 24;
/// While requests are in flight, a connection re-checks its limits this often.
const RECHECK: Duration = Duration::from_secs(1);
/// At most one "connection cap reached" log line per this interval per listener.
const CAP_LOG_EVERY: Duration = Duration::from_secs(10);

/// A listener's counters.
#[derive(Clone)]
struct Stats {
    name: &'static str,
    open: IntGauge,
    refused: IntCounter,
    header: IntCounter,
    body: IntCounter,
    idle: IntCounter,
}

impl Stats {
    fn new(metrics: &Metrics, name: &'static str) -> Self {
        let t = |limit| {
            metrics
                .connection_timeouts
                .with_label_values(&[name, limit])
        };
        Stats {
            name,
            open: metrics.open_connections.with_label_values(&[name]),
            refused: metrics.refused_connections.with_label_values(&[name]),
            header: t("header"),
            body: t("body"),
            idle: t("idle"),
        }
    }
}

/// Accepts connections on one listener, at most `max_connections` open at once.
pub struct Acceptor {
    listener: TcpListener,
    permits: Arc<Semaphore>,
    limits: Limits,
    proto: Proto,
    stats: Stats,
    last_cap_log: Option<Instant>,
}

impl Acceptor {
    pub fn new(
        listener: TcpListener,
        name: &'static str,
        proto: Proto,
        limits: Limits,
        metrics: &Metrics,
    ) -> Self {
        Acceptor {
            listener,
            permits: Arc::new(Semaphore::new(
                limits.max_connections.min(Semaphore::MAX_PERMITS),
            )),
            limits,
            proto,
            stats: Stats::new(metrics, name),
            last_cap_log: None,
        }
    }

    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// The body limit, for [`track`] and [`GrpcConnLayer`].
    pub fn body_timeout(&self) -> Duration {
        self.limits.body_timeout
    }

    /// The next connection under the cap; connections over it are closed at once.
    pub async fn accept(&mut self) -> Conn {
        loop {
            let (tcp, remote) = match self.listener.accept().await {
                Ok(c) => c,
                Err(e) => {
                    // Out of file descriptors, or the peer gave up: wait, don't spin.
                    tracing::warn!(listener = self.stats.name, error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            let permit = match self.permits.clone().try_acquire_owned() {
                Ok(p) => p,
                Err(_) => {
                    self.stats.refused.inc();
                    let now = Instant::now();
                    if self
                        .last_cap_log
                        .is_none_or(|t| now.duration_since(t) >= CAP_LOG_EVERY)
                    {
                        self.last_cap_log = Some(now);
                        tracing::warn!(
                            listener = self.stats.name,
                            max_connections = self.limits.max_connections,
                            refused_total = self.stats.refused.get(),
                            "connection cap reached: refusing new connections \
                             (--max-connections)"
                        );
                    }
                    // Dropped: closed without a byte read.
                    drop(tcp);
                    continue;
                }
            };
            let _ = tcp.set_nodelay(true);
            self.stats.open.inc();
            let now = Instant::now();
            return Conn {
                local: tcp.local_addr().ok(),
                remote: Some(remote),
                tcp,
                _permit: permit,
                stats: self.stats.clone(),
                limits: self.limits,
                proto: self.proto,
                activity: Arc::new(Activity::new(now)),
                timer: Box::pin(tokio::time::sleep_until(now + self.limits.header_timeout)),
                accepted: now,
                read_bytes: 0,
                seen_epoch: 0,
                head_started: None,
                expired: false,
            };
        }
    }

    /// The connections as a stream, for tonic's `serve_with_incoming`.
    pub fn into_stream(self) -> impl futures::Stream<Item = io::Result<Conn>> {
        futures::stream::unfold(self, |mut a| async move {
            let c = a.accept().await;
            Some((Ok(c), a))
        })
    }
}
