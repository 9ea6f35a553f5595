//! The endpoints: health and metadata, and `infer`, which reads the body, parses it and hands
//! the transport-neutral request to [`kserve::infer_traced`].
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use evadrive_proto::kserve as kv;
use serde::Deserialize;

use crate::errors::ServeError;
use crate::kserve;
use crate::service::Admission;

use super::body::{decode_content, read_body};
use super::error::{error_response, shorten, HttpError};
use super::request::Parsed;
use super::response::answer;

/// The `api` label of this transport in metrics and recordings.
pub const API: &str = "kserve_http";

/// What the handlers share.
#[derive(Clone)]
pub struct HttpState {
    pub core: Arc<Admission>,
    pub ready: Arc<AtomicBool>,
    pub auth: crate::Auth,
    /// Largest request body (the KServe message limit).
    pub max_body_bytes: usize,
}

/// The KServe v2 REST routes; everything but `/v2/health/*` needs the bearer token when one
/// is set.
pub fn router(state: HttpState) -> Router {
    let guarded = Router::new()
        .route("/v2", get(server_metadata))
        .route("/v2/models/{name}", get(model_metadata))
        .route("/v2/models/{name}/versions/{version}", get(model_metadata))
        .route("/v2/models/{name}/ready", get(model_ready))
        .route(
            "/v2/models/{name}/versions/{version}/ready",
            get(model_ready),
        )
        .route("/v2/models/{name}/infer", post(infer))
        .route("/v2/models/{name}/versions/{version}/infer", post(infer))
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            require_token,
        ));
    Router::new()
        .route("/v2/health/live", get(|| async { StatusCode::OK }))
        .route("/v2/health/ready", get(server_ready))
        .merge(guarded)
        .fallback(|| async { error_response(StatusCode::NOT_FOUND, "not a KServe v2 endpoint") })
        .with_state(state)
}

async fn require_token(
    State(s): State<HttpState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let given = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    if s.auth.allows(given) {
        next.run(req).await
    } else {
        HttpError {
            error: ServeError::Unauthenticated,
            close: false,
        }
        .into_response()
    }
}

fn ready_status(ready: &AtomicBool) -> StatusCode {
    if ready.load(Ordering::Acquire) {
        StatusCode::OK
    } else {
        StatusCode::BAD_REQUEST
    }
}

async fn server_ready(State(s): State<HttpState>) -> StatusCode {
    ready_status(&s.ready)
}

fn json_response(value: &serde_json::Value) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        value.to_string(),
    )
        .into_response()
}

async fn server_metadata() -> Response {
    json_response(&serde_json::json!({
        "name": "evadrive",
        "version": env!("CARGO_PKG_VERSION"),
        "extensions": ["binary_tensor_data"],
    }))
}

/// `{name}` and, in the `/versions/{version}` forms, `{version}`.
#[derive(Deserialize)]
struct ModelPath {
    name: String,
    version: Option<String>,
}

type PathResult = Result<Path<ModelPath>, axum::extract::rejection::PathRejection>;

fn model_path(p: PathResult) -> Result<ModelPath, ServeError> {
    let Path(p) = p.map_err(|e| ServeError::invalid("path", shorten(&e.body_text())))?;
    crate::errors::check_name("model_name", &p.name)?;
    crate::errors::check_name("model_version", p.version.as_deref().unwrap_or(""))?;
    Ok(p)
}

async fn model_metadata(State(s): State<HttpState>, p: PathResult) -> Result<Response, HttpError> {
    kserve::check_model(&model_path(p)?.name)?;
    let m = kserve::model_metadata(&s.core);
    let tensors = |ts: &[kv::model_metadata_response::TensorMetadata]| {
        ts.iter()
            .map(|t| serde_json::json!({"name": t.name, "datatype": t.datatype, "shape": t.shape}))
            .collect::<Vec<_>>()
    };
    Ok(json_response(&serde_json::json!({
        "name": m.name,
        "versions": m.versions,
        "platform": m.platform,
        "inputs": tensors(&m.inputs),
        "outputs": tensors(&m.outputs),
    })))
}

async fn model_ready(State(s): State<HttpState>, p: PathResult) -> Result<StatusCode, HttpError> {
    kserve::check_model(&model_path(p)?.name)?;
    Ok(ready_status(&s.ready))
}

async fn infer(
    State(s): State<HttpState>,
    p: PathResult,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, HttpError> {
    // Tracing on: the request's span, a child of the caller's `traceparent` header (a request
    // refused before planning ends it unmarked).
    let mut span = s
        .core
        .telemetry
        .as_ref()
        .map(|t| t.http("/v2/models/{name}/infer", API, &t.parent(&headers)));
    let fail = |e: HttpError| {
        s.core.count(API, e.error.code(), 1);
        e
    };
    let path = model_path(p).map_err(|e| fail(e.into()))?;
    let body = read_body(&headers, body, s.max_body_bytes)
        .await
        .map_err(fail)?;
    let body = decode_content(&headers, body, s.max_body_bytes).map_err(|e| fail(e.into()))?;
    let parsed = Parsed::new(&headers, &body).map_err(|e| fail(e.into()))?;
    let neutral = parsed.request(&path.name, path.version.as_deref().unwrap_or(""));
    let req = &parsed.json;
    let timeout = req
        .parameters
        .timeout
        .filter(|&us| us > 0)
        .map(Duration::from_micros);
    let res = kserve::infer_traced(&s.core, API, &neutral, timeout, span.as_mut()).await;
    if res.is_err() {
        crate::telemetry::finish(span.take(), &res);
    }
    let (outs, version) = res?;
    let all_binary = req.parameters.binary_data_output.unwrap_or(false);
    let binary: Vec<bool> = if req.outputs.is_empty() {
        vec![all_binary; outs.len()]
    } else {
        req.outputs
            .iter()
            .map(|o| o.parameters.binary_data.unwrap_or(all_binary))
            .collect()
    };
    let out = answer(&req.id, &version, outs, &binary);
    if let Some(span) = span {
        span.finish(None);
    }
    Ok(out)
}
