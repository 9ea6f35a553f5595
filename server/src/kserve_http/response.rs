//! The answer: JSON, and the binary outputs after it when any was asked for binary.
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};

use crate::kserve::{self, OutputTensor};

use super::body::INFER_HEADER;

/// The answer (`version`: the model's that planned it): JSON, and the binary outputs after it
/// when any was asked for binary.
pub(super) fn answer(
    id: &str,
    version: &str,
    outs: Vec<OutputTensor>,
    binary: &[bool],
) -> Response {
    use std::fmt::Write;
    let mut json = String::from(r#"{"model_name":""#);
    json.push_str(kserve::MODEL_NAME);
    json.push_str(r#"","model_version":"#);
    json.push_str(&serde_json::Value::from(version).to_string());
    if !id.is_empty() {
        json.push_str(r#","id":"#);
        json.push_str(&serde_json::Value::from(id).to_string());
    }
    json.push_str(r#","outputs":["#);
    let mut tail: Vec<u8> = Vec::new();
    for (i, (o, &bin)) in outs.iter().zip(binary).enumerate() {
        if i > 0 {
            json.push(',');
        }
        let shape: Vec<String> = o.shape.iter().map(i64::to_string).collect();
        let _ = write!(
            json,
            r#"{{"name":"{}","datatype":"{}","shape":[{}],"#,
            o.name,
            o.datatype,
            shape.join(",")
        );
        if bin {
            let _ = write!(
                json,
                r#""parameters":{{"binary_data_size":{}}}}}"#,
                o.bytes.len()
            );
            tail.extend_from_slice(&o.bytes);
        } else {
            json.push_str(r#""data":["#);
            write_values(&mut json, o.datatype, &o.bytes);
            json.push_str("]}");
        }
    }
    json.push_str("]}");
    if binary.iter().any(|&b| b) {
        let header_len = json.len();
        let mut body = json.into_bytes();
        body.extend_from_slice(&tail);
        (
            [
                (
                    header::CONTENT_TYPE,
                    HeaderValue::from_static("application/octet-stream"),
                ),
                (
                    header::HeaderName::from_static(INFER_HEADER),
                    HeaderValue::from(header_len),
                ),
            ],
            body,
        )
            .into_response()
    } else {
        (
            [(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            )],
            json,
        )
            .into_response()
    }
}

/// Little-endian values as JSON numbers: FP32 as the f64 it equals (shortest form that reads
/// back to that f64), non-finite as `Infinity`, `-Infinity`, `NaN`.
fn write_values(json: &mut String, datatype: &str, bytes: &[u8]) {
    use std::fmt::Write;
    match datatype {
        "FP32" => {
            for (i, b) in bytes.chunks_exact(4).enumerate() {
                if i > 0 {
                    json.push(',');
                }
                let x = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                if x.is_nan() {
                    json.push_str("NaN");
                } else if x.is_infinite() {
                    json.push_str(if x > 0.0 { "Infinity" } else { "-Infinity" });
                } else {
                    let _ = write!(json, "{:?}", f64::from(x));
                }
            }
        }
        "INT32" => {
            for (i, b) in bytes.chunks_exact(4).enumerate() {
                if i > 0 {
                    json.push(',');
                }
                let _ = write!(json, "{}", i32::from_le_bytes([b[0], b[1], b[2], b[3]]));
            }
        }
        other => unreachable!("the model has no {other} output"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fp32_json_values_read_back_bit_for_bit() {
        let xs = [
            0.1f32,
            1e-30,
            3.4e38,
            -7.0,
            1.0 / 3.0,
            f32::MIN_POSITIVE,
            16777216.0,
        ];
        let bytes: Vec<u8> = xs.iter().flat_map(|x| x.to_le_bytes()).collect();
        let mut s = String::new();
        write_values(&mut s, "FP32", &bytes);
        let back: Vec<f64> = serde_json::from_str(&format!("[{s}]")).unwrap();
        for (x, y) in xs.iter().zip(back) {
            assert_eq!(x.to_bits(), (y as f32).to_bits(), "{s}");
        }
        let mut s = String::new();
        write_values(&mut s, "FP32", &f32::INFINITY.to_le_bytes());
        assert_eq!(s, "Infinity");
    }
}
