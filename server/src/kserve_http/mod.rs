//! KServe v2 over HTTP/JSON (`--http-addr`), as Triton's HTTP front end speaks it, so
//! `tritonclient.http`, `curl` and any language's HTTP client can call the planner.
//!
//! The same model, tensors, validation, error mapping and batching queue as the gRPC service:
//! this module only turns the HTTP request into a [`kserve::InferRequest`] and the
//! [`kserve::OutputTensor`]s back into HTTP; [`kserve::infer_traced`] does the rest. Endpoints:
//! `GET /v2/health/live`, `/v2/health/ready` (200, or 400 when not ready, as Triton and the
//! protocol's "4xx is false"; open without the token, like gRPC health), `GET /v2`,
//! `/v2/models/evadrive[/versions/1]`, `.../ready`, `POST .../infer`.
//!
//! Tensor data is JSON (`"data"`: a flat or nested array, row major) or Triton's binary tensor
//! data extension: with `Inference-Header-Content-Length: N` the body is N bytes of JSON and
//! then each input with `"parameters": {"binary_data_size": n}` as n raw little-endian bytes, in
//! input order. Outputs are binary when the output asks `"binary_data": true`, or
//! `"binary_data_output": true` is a request parameter (what tritonclient sends when it names
//! no outputs); the answer then carries the same header and the bytes after its JSON. JSON
//! output floats are written as the f64 value of the f32 (so any JSON reader gets the f32 back
//! bit for bit), +inf (a front's boundary in `crowding_distance`) as `Infinity`, as Python's
//! json and rapidjson read it. Request parameter `timeout` (microseconds, as tritonclient sends
//! it) is the deadline. Request bodies may be gzip or deflate (`Content-Encoding`).
//!
//! Errors are `{"error": "..."}` with the status of [`ServeError::http_status`]. A body above
//! the KServe message limit is 413: it is read and dropped up to [`DRAIN_BYTES`] more, so a
//! client that writes the whole body before reading sees the answer and keeps its connection;
//! a longer one (or one that waits on `Expect: 100-continue`) is answered at once and the
//! connection closed.
//!
//! The parts: `routes.rs` (the endpoints and their handlers), `body.rs` (reading the body: size
//! limit, content encoding, binary section), `request.rs` (the JSON request and its tensor data),
//! `response.rs` (the answer's JSON and binary outputs), `error.rs` (the error answer) and
//! `serve.rs` (the listener, plain or TLS, and graceful shutdown).
//!
//! [`kserve::InferRequest`]: crate::kserve::InferRequest
//! [`kserve::OutputTensor`]: crate::kserve::OutputTensor
//! [`kserve::infer_traced`]: crate::kserve::infer_traced
//! [`ServeError::http_status`]: crate::errors::ServeError::http_status
mod body;
mod error;
mod request;
mod response;
mod routes;
mod serve;

pub use body::{DRAIN_BYTES, INFER_HEADER};
pub use error::HttpError;
pub use request::scenes;
pub use routes::{router, HttpState, API};
pub use serve::{serve, tls_acceptor};
