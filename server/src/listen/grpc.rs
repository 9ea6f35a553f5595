//! gRPC calls as a connection's activity ([`GrpcConnLayer`]).
use super::*;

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
