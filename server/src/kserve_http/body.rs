//! The request body: read within the KServe message limit (see the module's note on oversized
//! bodies), its `Content-Encoding` undone, and split into its JSON and binary tensor data.
use std::io::Read;

use axum::body::Body;
use axum::http::{header, HeaderMap};
use futures::StreamExt;

use crate::errors::{echo, ServeError};

use super::error::{shorten, HttpError};

/// The binary tensor data extension's header.
pub const INFER_HEADER: &str = "inference-header-content-length";
/// How much of an oversized body is read and dropped, past the limit, before answering 413.
pub const DRAIN_BYTES: usize = 64 << 20;

/// The body, at most `limit` bytes (see the module's note on oversized bodies).
pub(super) async fn read_body(
    headers: &HeaderMap,
    body: Body,
    limit: usize,
) -> Result<Vec<u8>, HttpError> {
    let too_large = |close| HttpError {
        error: ServeError::TooLarge { limit },
        close,
    };
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let mut stream = body.into_data_stream();
    if let Some(n) = declared.filter(|&n| n > limit as u64) {
        let waits = headers
            .get(header::EXPECT)
            .is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"100-continue"));
        if waits || n > (limit + DRAIN_BYTES) as u64 {
            return Err(too_large(true));
        }
        let mut seen = 0u64;
        while let Some(Ok(c)) = stream.next().await {
            seen += c.len() as u64;
        }
        return Err(too_large(seen < n));
    }
    let mut buf = Vec::with_capacity(declared.unwrap_or(0) as usize);
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.map_err(|e| ServeError::invalid("body", shorten(&e.to_string())))?;
        if buf.len() + chunk.len() > limit {
            let mut seen = buf.len() + chunk.len();
            drop(buf);
            while seen <= limit + DRAIN_BYTES {
                match stream.next().await {
                    Some(Ok(c)) => seen += c.len(),
                    _ => return Err(too_large(false)),
                }
            }
            return Err(too_large(true));
        }
        buf.extend_from_slice(&chunk);
    }
    Ok(buf)
}

/// The body with its `Content-Encoding` (gzip, deflate) undone, still within `limit`.
pub(super) fn decode_content(
    headers: &HeaderMap,
    body: Vec<u8>,
    limit: usize,
) -> Result<Vec<u8>, ServeError> {
    let encoding = match headers.get(header::CONTENT_ENCODING) {
        None => return Ok(body),
        Some(v) => v.to_str().unwrap_or("").trim().to_ascii_lowercase(),
    };
    let mut out = Vec::new();
    let read = match encoding.as_str() {
        "identity" | "" => return Ok(body),
        "gzip" => flate2::read::GzDecoder::new(body.as_slice())
            .take(limit as u64 + 1)
            .read_to_end(&mut out),
        // What HTTP calls deflate is the zlib format.
        "deflate" => flate2::read::ZlibDecoder::new(body.as_slice())
            .take(limit as u64 + 1)
            .read_to_end(&mut out),
        other => {
            return Err(ServeError::invalid(
                "Content-Encoding",
                format!("{} is not supported (gzip, deflate)", echo(other)),
            ))
        }
    };
    read.map_err(|e| ServeError::invalid("body", format!("does not decode as {encoding}: {e}")))?;
    if out.len() > limit {
        return Err(ServeError::TooLarge { limit });
    }
    Ok(out)
}

/// The JSON header and the binary tensor data after it.
pub(super) fn split_body<'a>(
    headers: &HeaderMap,
    body: &'a [u8],
) -> Result<(&'a [u8], &'a [u8]), ServeError> {
    let Some(v) = headers.get(INFER_HEADER) else {
        return Ok((body, &[]));
    };
    match v.to_str().ok().and_then(|v| v.trim().parse::<usize>().ok()) {
        Some(n) if n <= body.len() => Ok(body.split_at(n)),
        _ => Err(ServeError::invalid(
            "Inference-Header-Content-Length",
            format!(
                "{:?} is not a length within the body's {} bytes",
                echo(&String::from_utf8_lossy(v.as_bytes())),
                body.len()
            ),
        )),
    }
}
