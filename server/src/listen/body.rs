//! Request bodies: the body limit ([`TimeoutBody`]) and HTTP/1 request tracking ([`track`]).
use super::*;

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
    pub(super) fn new(
        inner: B,
        timeout: Duration,
        timed_out: Arc<AtomicBool>,
        counter: IntCounter,
    ) -> Self {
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
    pub(super) inner: Pin<Box<B>>,
    pub(super) _inflight: Option<InFlight>,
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
