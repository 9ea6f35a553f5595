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

/// What a connection's requests are doing: the requests in flight, and since when none is.
pub struct Activity {
    inflight: AtomicUsize,
    /// Moves on every request's start and end.
    epoch: AtomicU64,
    idle_since: Mutex<Instant>,
}

impl Activity {
    fn new(now: Instant) -> Self {
        Activity {
            inflight: AtomicUsize::new(0),
            epoch: AtomicU64::new(0),
            idle_since: Mutex::new(now),
        }
    }

    /// A request started; it ends when the guard drops (its answer's body is done).
    pub fn begin(self: &Arc<Self>) -> InFlight {
        self.inflight.fetch_add(1, Ordering::SeqCst);
        self.epoch.fetch_add(1, Ordering::SeqCst);
        InFlight(self.clone())
    }
}

/// One request in flight on a connection.
pub struct InFlight(Arc<Activity>);

impl Drop for InFlight {
    fn drop(&mut self) {
        let a = &self.0;
        if a.inflight.fetch_sub(1, Ordering::SeqCst) == 1 {
            *a.idle_since.lock().unwrap_or_else(|e| e.into_inner()) = Instant::now();
        }
        a.epoch.fetch_add(1, Ordering::SeqCst);
    }
}

/// gRPC's connection info (the request extension tonic inserts for each call): the peer, and
/// the connection's [`Activity`] for [`GrpcConnLayer`].
#[derive(Clone)]
pub struct ConnInfo {
    pub local: Option<SocketAddr>,
    pub remote: Option<SocketAddr>,
    pub activity: Arc<Activity>,
}

/// An accepted TCP connection under the listener's cap, its reads within the header and idle
/// limits (see the module's note).
pub struct Conn {
    tcp: TcpStream,
    local: Option<SocketAddr>,
    remote: Option<SocketAddr>,
    _permit: OwnedSemaphorePermit,
    stats: Stats,
    limits: Limits,
    proto: Proto,
    activity: Arc<Activity>,
    timer: Pin<Box<Sleep>>,
    accepted: Instant,
    read_bytes: u64,
    seen_epoch: u64,
    /// HTTP/1: when the first byte of the next request head arrived.
    head_started: Option<Instant>,
    expired: bool,
}

impl Conn {
    pub fn activity(&self) -> Arc<Activity> {
        self.activity.clone()
    }

    pub fn remote_addr(&self) -> Option<SocketAddr> {
        self.remote
    }

    /// The deadline now in force and the limit it belongs to; `None` while a request is in
    /// flight.
    fn deadline(&mut self) -> Option<(Instant, bool)> {
        // (deadline, true = header limit / false = idle limit)
        if self.activity.inflight.load(Ordering::SeqCst) > 0 {
            return None;
        }
        let epoch = self.activity.epoch.load(Ordering::SeqCst);
        if epoch != self.seen_epoch {
            self.seen_epoch = epoch;
            self.head_started = None;
        }
        let l = &self.limits;
        Some(match self.proto {
            Proto::Http1 if epoch == 0 => (self.accepted + l.header_timeout, true),
            Proto::Http1 => match self.head_started {
                Some(t) => (t + l.header_timeout, true),
                None => (self.idle_since() + l.idle_timeout, false),
            },
            Proto::Http2 if self.read_bytes < H2_PREFACE_LEN => {
                (self.accepted + l.header_timeout, true)
            }
            Proto::Http2 => (self.idle_since() + l.idle_timeout, false),
        })
    }

    fn idle_since(&self) -> Instant {
        *self
            .activity
            .idle_since
            .lock()
            .unwrap_or_else(|e| e.into_inner())
    }

    /// True when a limit has passed (the reads end); arms the timer otherwise.
    fn check(&mut self, cx: &mut Context<'_>) -> bool {
        if self.expired {
            return true;
        }
        let now = Instant::now();
        let (at, header) = match self.deadline() {
            Some(d) => d,
            None => (now + RECHECK, false),
        };
        if at <= now && self.activity.inflight.load(Ordering::SeqCst) == 0 {
            self.expired = true;
            if header {
                self.stats.header.inc();
            } else {
                self.stats.idle.inc();
            }
            tracing::debug!(listener = self.stats.name, remote = ?self.remote,
                limit = if header { "header" } else { "idle" }, "closing a slow or idle connection");
            return true;
        }
        if self.timer.deadline() != at {
            self.timer.as_mut().reset(at);
        }
        // Registers the waker; when it fires, the connection's task reads again and re-checks.
        if self.timer.as_mut().poll(cx).is_ready() {
            cx.waker().wake_by_ref();
        }
        false
    }
}

impl Drop for Conn {
    fn drop(&mut self) {
        self.stats.open.dec();
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if this.check(cx) {
            // EOF: hyper closes the connection.
            return Poll::Ready(Ok(()));
        }
        let before = buf.filled().len();
        let r = Pin::new(&mut this.tcp).poll_read(cx, buf);
        if let Poll::Ready(Ok(())) = r {
            let n = (buf.filled().len() - before) as u64;
            this.read_bytes += n;
            if n > 0
                && this.proto == Proto::Http1
                && this.head_started.is_none()
                && this.activity.inflight.load(Ordering::SeqCst) == 0
            {
                this.head_started = Some(Instant::now());
            }
        }
        r
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().tcp).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().tcp).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.tcp.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_shutdown(cx)
    }
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = ConnInfo;

    fn connect_info(&self) -> ConnInfo {
        ConnInfo {
            local: self.local,
            remote: self.remote,
            activity: self.activity.clone(),
        }
    }
}

/// The body limit was passed: no piece of the request body came within it.
#[derive(Debug)]
pub struct BodyTimedOut(pub Duration);

impl std::fmt::Display for BodyTimedOut {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "no request body data for {} s (--body-timeout-s)",
            self.0.as_secs_f64()
        )
    }
}

impl std::error::Error for BodyTimedOut {}

/// A request body whose next frame must come within `timeout` of the body's start or of the
/// previous frame; then it fails with [`BodyTimedOut`] and sets `timed_out`.
pub struct TimeoutBody<B> {
    inner: Pin<Box<B>>,
    timeout: Duration,
    timer: Pin<Box<Sleep>>,
    timed_out: Arc<AtomicBool>,
    counter: IntCounter,
    done: bool,
}

impl<B> TimeoutBody<B> {
    fn new(inner: B, timeout: Duration, timed_out: Arc<AtomicBool>, counter: IntCounter) -> Self {
        TimeoutBody {
            inner: Box::pin(inner),
            timeout,
            timer: Box::pin(tokio::time::sleep(timeout)),
            timed_out,
            counter,
            done: false,
        }
    }
}

impl<B> http_body::Body for TimeoutBody<B>
where
    B: http_body::Body<Data = Bytes>,
    B::Error: Into<BoxError>,
{
    type Data = Bytes;
    type Error = BoxError;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Bytes>, BoxError>>> {
        let this = self.get_mut();
        if this.done {
            return Poll::Ready(None);
        }
        match this.inner.as_mut().poll_frame(cx) {
            Poll::Ready(Some(r)) => {
                let at = Instant::now() + this.timeout;
                this.timer.as_mut().reset(at);
                Poll::Ready(Some(r.map_err(Into::into)))
            }
            Poll::Ready(None) => {
                this.done = true;
                Poll::Ready(None)
            }
            Poll::Pending => {
                if this.timer.as_mut().poll(cx).is_ready() {
                    this.done = true;
                    this.timed_out.store(true, Ordering::SeqCst);
                    this.counter.inc();
                    return Poll::Ready(Some(Err(Box::new(BodyTimedOut(this.timeout)))));
                }
                Poll::Pending
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.done || self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// An answer's body that keeps its request counted in flight until it is sent or dropped.
pub struct TrackedBody<B> {
    inner: Pin<Box<B>>,
    _inflight: Option<InFlight>,
}

impl<B> http_body::Body for TrackedBody<B>
where
    B: http_body::Body<Data = Bytes>,
{
    type Data = Bytes;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Bytes>, B::Error>>> {
        self.get_mut().inner.as_mut().poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Serves one HTTP/1 request on `app`: counted in flight on the connection until its answer is
/// sent, its body read within the body limit (else 408 and the connection closed).
pub fn track(
    app: axum::Router,
    activity: Arc<Activity>,
    body_timeout: Duration,
    body_counter: IntCounter,
) -> impl hyper::service::Service<
    Request<hyper::body::Incoming>,
    Response = Response<axum::body::Body>,
    Error = Infallible,
    Future = impl Future<Output = Result<Response<axum::body::Body>, Infallible>> + Send,
> + Clone {
    hyper::service::service_fn(move |req: Request<hyper::body::Incoming>| {
        use tower::ServiceExt;
        let inflight = activity.begin();
        let timed_out = Arc::new(AtomicBool::new(false));
        let req = req.map(|b| {
            axum::body::Body::new(TimeoutBody::new(
                b,
                body_timeout,
                timed_out.clone(),
                body_counter.clone(),
            ))
        });
        let call = app.clone().oneshot(req);
        async move {
            let resp = match call.await {
                Ok(r) => r,
                Err(e) => match e {},
            };
            let resp = if timed_out.load(Ordering::SeqCst) {
                // However the handler took the failed read, the caller learns the reason.
                let mut r = Response::new(axum::body::Body::from(format!(
                    "{{\"error\": \"request body timed out: {}\"}}",
                    BodyTimedOut(body_timeout)
                )));
                *r.status_mut() = axum::http::StatusCode::REQUEST_TIMEOUT;
                let h = r.headers_mut();
                h.insert(
                    axum::http::header::CONTENT_TYPE,
                    axum::http::HeaderValue::from_static("application/json"),
                );
                h.insert(
                    axum::http::header::CONNECTION,
                    axum::http::HeaderValue::from_static("close"),
                );
                r
            } else {
                resp
            };
            Ok(resp.map(|b| {
                axum::body::Body::new(TrackedBody {
                    inner: Box::pin(b),
                    _inflight: Some(inflight),
                })
            }))
        }
    })
}

/// Serves an HTTP/1 listener (`http` or `metrics`): each connection on its own task, TLS
/// first when `tls` is given (each handshake within its timeout), until `shutdown` resolves;
/// then it stops accepting, and lets the requests in flight finish (idle connections close).
pub async fn serve_http1(
    mut acceptor: Acceptor,
    app: axum::Router,
    tls: Option<(tokio_rustls::TlsAcceptor, Duration)>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) {
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let body_timeout = acceptor.body_timeout();
    let body_counter = acceptor.stats.body.clone();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let conn = tokio::select! {
            () = &mut shutdown => break,
            c = acceptor.accept() => c,
        };
        let svc = track(
            app.clone(),
            conn.activity(),
            body_timeout,
            body_counter.clone(),
        );
        let remote = conn.remote_addr();
        let tls = tls.clone();
        let mut stop = stop_rx.clone();
        tokio::spawn(async move {
            match tls {
                None => serve_conn(conn, svc, &mut stop).await,
                Some((acceptor, timeout)) => {
                    match tokio::time::timeout(timeout, acceptor.accept(conn)).await {
                        Ok(Ok(tls)) => serve_conn(tls, svc, &mut stop).await,
                        Ok(Err(e)) => {
                            tracing::debug!(?remote, error = %e, "TLS handshake failed")
                        }
                        Err(_) => tracing::debug!(?remote, "TLS handshake timed out"),
                    }
                }
            }
            drop(stop);
        });
    }
    // Stop accepting (the listening socket closes), then let each connection finish its
    // request in flight.
    drop(acceptor);
    let _ = stop_tx.send(true);
    drop(stop_rx);
    stop_tx.closed().await;
}

async fn serve_conn<IO, S>(io: IO, svc: S, stop: &mut tokio::sync::watch::Receiver<bool>)
where
    IO: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    S: hyper::service::Service<
            Request<hyper::body::Incoming>,
            Response = Response<axum::body::Body>,
            Error = Infallible,
        > + Send
        + 'static,
    S::Future: Send + 'static,
{
    // hyper's own header timer (30 s once a timer is set) would also cap the idle keep-alive;
    // `Conn` applies both limits, so hyper gets neither.
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder.keep_alive(true).header_read_timeout(None);
    let conn = builder.serve_connection(hyper_util::rt::TokioIo::new(io), svc);
    let mut conn = std::pin::pin!(conn);
    let mut stopping = false;
    loop {
        tokio::select! {
            r = conn.as_mut() => {
                if let Err(e) = r {
                    tracing::debug!(error = %e, "HTTP connection ended");
                }
                return;
            }
            r = stop.wait_for(|&s| s), if !stopping => {
                stopping = true;
                if r.is_ok() {
                    conn.as_mut().graceful_shutdown();
                }
            }
        }
    }
}

/// The tonic layer of the gRPC listener: counts each call in flight on its connection (for
/// the idle limit) and reads its request body within the body limit, except on the
/// bidirectional streams.
#[derive(Clone)]
pub struct GrpcConnLayer {
    body_timeout: Duration,
    counter: IntCounter,
}

impl GrpcConnLayer {
    pub fn new(limits: Limits, metrics: &Metrics) -> Self {
        GrpcConnLayer {
            body_timeout: limits.body_timeout,
            counter: metrics
                .connection_timeouts
                .with_label_values(&["grpc", "body"]),
        }
    }
}

impl<S> tower::Layer<S> for GrpcConnLayer {
    type Service = GrpcConnService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        GrpcConnService {
            inner,
            layer: self.clone(),
        }
    }
}

#[derive(Clone)]
pub struct GrpcConnService<S> {
    inner: S,
    layer: GrpcConnLayer,
}

/// Calls whose caller may pause between request messages for as long as it likes.
fn bidi_stream(path: &str) -> bool {
    path == "/evadrive.v1.Planner/PlanStream" || path.ends_with("/ServerReflectionInfo")
}

impl<S, B> tower::Service<Request<tonic::body::Body>> for GrpcConnService<S>
where
    S: tower::Service<Request<tonic::body::Body>, Response = Response<B>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    B: http_body::Body<Data = Bytes> + Send + 'static,
    B::Error: Into<BoxError>,
{
    type Response = Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: Request<tonic::body::Body>) -> Self::Future {
        let info = req.extensions().get::<ConnInfo>().cloned();
        let inflight = info.as_ref().map(|i| i.activity.begin());
        if let Some(i) = &info {
            // What `Request::remote_addr` looks for.
            req.extensions_mut()
                .insert(tonic::transport::server::TcpConnectInfo {
                    local_addr: i.local,
                    remote_addr: i.remote,
                });
        }
        if !bidi_stream(req.uri().path()) {
            let (t, c) = (self.layer.body_timeout, self.layer.counter.clone());
            req = req.map(|b| {
                tonic::body::Body::new(TimeoutBody::new(b, t, Arc::new(AtomicBool::new(false)), c))
            });
        }
        // The clone that was made ready is the one called.
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        Box::pin(async move {
            let resp = inner.call(req).await?;
            Ok(resp.map(|b| {
                tonic::body::Body::new(TrackedBody {
                    inner: Box::pin(b),
                    _inflight: inflight,
                })
            }))
        })
    }
}
