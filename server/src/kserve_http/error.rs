//! Errors as the protocol answers them: `{"error": "..."}` with the status of
//! [`ServeError::http_status`].
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use crate::errors::ServeError;

/// The longest error message taken from the JSON parser (it may quote the caller's text).
const PARSER_MESSAGE_CHARS: usize = 160;

/// A [`ServeError`] as the protocol answers it: `{"error": "..."}` and its HTTP status.
pub struct HttpError {
    pub(super) error: ServeError,
    /// Close the connection after answering (the body was not read to its end).
    pub(super) close: bool,
}

impl From<ServeError> for HttpError {
    fn from(error: ServeError) -> Self {
        HttpError {
            error,
            close: false,
        }
    }
}

/// The protocol's error answer: `{"error": "..."}`.
pub(super) fn error_response(status: StatusCode, message: &str) -> Response {
    (
        status,
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        serde_json::json!({ "error": message }).to_string(),
    )
        .into_response()
}

impl IntoResponse for HttpError {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.error.http_status())
            .unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        let mut r = error_response(status, &self.error.to_string());
        if matches!(self.error, ServeError::Unauthenticated) {
            r.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        if self.close {
            r.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        r
    }
}

/// A parser's message cut to [`PARSER_MESSAGE_CHARS`] (it may quote what the caller sent).
pub(super) fn shorten(s: &str) -> String {
    match s.char_indices().nth(PARSER_MESSAGE_CHARS) {
        Some((cut, _)) => format!("{}...", &s[..cut]),
        None => s.to_string(),
    }
}
