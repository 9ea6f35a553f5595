//! An inference request's JSON (`$inference_request`) and each input's data, as the
//! transport-neutral [`InferRequest`]: JSON `data` read into the typed contents of its datatype,
//! binary tensor data sliced from the body's binary section.
use axum::http::HeaderMap;
use evadrive_proto::kserve as kv;
use serde::Deserialize;
use serde_json::value::RawValue;

use crate::errors::{echo, ServeError};
use crate::kserve::{self, InferRequest, InputTensor, TensorData};

use super::body::split_body;
use super::error::shorten;

/// An inference request's body, parsed: its JSON and each input's data.
pub(super) struct Parsed<'a> {
    pub(super) json: JsonRequest<'a>,
    data: Vec<Data<'a>>,
}

impl<'a> Parsed<'a> {
    pub(super) fn new(headers: &HeaderMap, body: &'a [u8]) -> Result<Self, ServeError> {
        let (json, binary) = split_body(headers, body)?;
        let json: JsonRequest = serde_json::from_slice(json).map_err(|e| {
            ServeError::invalid(
                "request",
                format!(
                    "not a KServe v2 inference request: {}",
                    shorten(&e.to_string())
                ),
            )
        })?;
        let data = typed_contents(&json, binary)?;
        Ok(Parsed { json, data })
    }

    /// The transport-neutral request, for the model and version of the path.
    pub(super) fn request<'s>(
        &'s self,
        model_name: &'s str,
        model_version: &'s str,
    ) -> InferRequest<'s> {
        InferRequest {
            model_name,
            model_version,
            id: &self.json.id,
            inputs: self
                .json
                .inputs
                .iter()
                .zip(&self.data)
                .map(|(i, c)| InputTensor {
                    name: &i.name,
                    datatype: &i.datatype,
                    shape: &i.shape,
                    data: match c {
                        Data::Raw(r) => TensorData::Raw(r),
                        Data::Typed(c) => TensorData::Typed(c.as_ref()),
                    },
                })
                .collect(),
            outputs: self.json.outputs.iter().map(|o| o.name.as_str()).collect(),
        }
    }
}

/// The scenes of an (uncompressed) inference request body for the served model, as the
/// endpoint reads them (for tests and fuzzing; `headers` may carry
/// `Inference-Header-Content-Length`).
pub fn scenes(
    dims: &crate::model::ServedModel,
    headers: &HeaderMap,
    body: &[u8],
) -> Result<Vec<evadrive_engine::ValidScene>, ServeError> {
    let parsed = Parsed::new(headers, body)?;
    kserve::scenes_of(dims, &parsed.request(kserve::MODEL_NAME, ""))
}

/// `$inference_request` (the parts this model reads; other fields and parameters are ignored).
#[derive(Deserialize)]
pub(super) struct JsonRequest<'a> {
    #[serde(default)]
    pub(super) id: String,
    #[serde(default)]
    pub(super) parameters: RequestParameters,
    #[serde(borrow)]
    inputs: Vec<JsonInput<'a>>,
    #[serde(default)]
    pub(super) outputs: Vec<JsonOutput>,
}

#[derive(Default, Deserialize)]
pub(super) struct RequestParameters {
    /// Microseconds (Triton's reserved parameter; tritonclient's `timeout=`).
    pub(super) timeout: Option<u64>,
    pub(super) binary_data_output: Option<bool>,
}

#[derive(Deserialize)]
struct JsonInput<'a> {
    name: String,
    datatype: String,
    shape: Vec<i64>,
    #[serde(default)]
    parameters: InputParameters,
    #[serde(borrow, default)]
    data: Option<&'a RawValue>,
}

#[derive(Default, Deserialize)]
struct InputParameters {
    binary_data_size: Option<u64>,
    shared_memory_region: Option<String>,
}

#[derive(Deserialize)]
pub(super) struct JsonOutput {
    name: String,
    #[serde(default)]
    pub(super) parameters: OutputParameters,
}

#[derive(Default, Deserialize)]
pub(super) struct OutputParameters {
    pub(super) binary_data: Option<bool>,
    shared_memory_region: Option<String>,
    classification: Option<u64>,
}

enum Data<'a> {
    Raw(&'a [u8]),
    Typed(Option<kv::InferTensorContents>),
}

/// Each input's data: its slice of the binary section, or its JSON values read into the
/// contents field of its datatype (what the core reads for typed gRPC contents).
fn typed_contents<'a>(
    req: &JsonRequest,
    mut binary: &'a [u8],
) -> Result<Vec<Data<'a>>, ServeError> {
    for o in &req.outputs {
        let field = || format!("outputs[{}]", echo(&o.name));
        if o.parameters.shared_memory_region.is_some() {
            return Err(ServeError::invalid(
                field(),
                "shared memory is not supported",
            ));
        }
        if o.parameters.classification.unwrap_or(0) != 0 {
            return Err(ServeError::invalid(
                field(),
                "classification is not supported",
            ));
        }
    }
    let mut out = Vec::with_capacity(req.inputs.len());
    for i in &req.inputs {
        let field = format!("inputs[{}]", echo(&i.name));
        if i.parameters.shared_memory_region.is_some() {
            return Err(ServeError::invalid(
                field,
                "shared memory is not supported; send JSON data or binary tensor data",
            ));
        }
        out.push(match (i.parameters.binary_data_size, i.data) {
            (Some(_), Some(_)) => {
                return Err(ServeError::invalid(
                    field,
                    "has both data and binary_data_size",
                ))
            }
            (Some(n), None) => {
                let n = usize::try_from(n).unwrap_or(usize::MAX);
                if n > binary.len() {
                    return Err(ServeError::invalid(
                        field,
                        format!(
                            "binary_data_size {n}, but {} bytes of binary data are left",
                            binary.len()
                        ),
                    ));
                }
                let (this, rest) = binary.split_at(n);
                binary = rest;
                Data::Raw(this)
            }
            (None, Some(raw)) => Data::Typed(Some(json_contents(&field, &i.datatype, raw)?)),
            (None, None) => {
                return Err(ServeError::invalid(
                    field,
                    "has neither data nor parameters.binary_data_size",
                ))
            }
        });
    }
    if !binary.is_empty() {
        return Err(ServeError::invalid(
            "binary data",
            format!("{} bytes past the inputs' binary_data_size", binary.len()),
        ));
    }
    Ok(out)
}

/// JSON `data` of a datatype the model reads, in its contents field; other datatypes get empty
/// contents (the core refuses them by name).
fn json_contents(
    field: &str,
    datatype: &str,
    raw: &RawValue,
) -> Result<kv::InferTensorContents, ServeError> {
    let mut c = kv::InferTensorContents::default();
    let read = match datatype {
        "FP32" => flatten(raw, &mut c.fp32_contents),
        "INT32" => flatten(raw, &mut c.int_contents),
        "INT64" => flatten(raw, &mut c.int64_contents),
        "UINT64" => flatten(raw, &mut c.uint64_contents),
        "FP16" => {
            return Err(ServeError::invalid(
                field,
                "FP16 has no JSON form; send it as binary tensor data (binary_data_size)",
            ))
        }
        _ => return Ok(c),
    };
    read.map_err(|e| {
        ServeError::invalid(
            format!("{field}.data"),
            format!("{datatype}: {}", shorten(&e.to_string())),
        )
    })?;
    Ok(c)
}

fn flatten<T: JsonNumber>(raw: &RawValue, out: &mut Vec<T>) -> serde_json::Result<()> {
    use serde::de::DeserializeSeed;
    let mut de = serde_json::Deserializer::from_str(raw.get());
    Flat(out).deserialize(&mut de)?;
    de.end()
}

/// A number type tensor data is read into from JSON.
trait JsonNumber: Sized {
    const WHAT: &'static str;
    fn from_i64(v: i64) -> Option<Self>;
    fn from_u64(v: u64) -> Option<Self>;
    fn from_f64(v: f64) -> Option<Self>;
}

impl JsonNumber for f32 {
    const WHAT: &'static str = "an FP32 number";
    fn from_i64(v: i64) -> Option<Self> {
        Some(v as f32)
    }
    fn from_u64(v: u64) -> Option<Self> {
        Some(v as f32)
    }
    fn from_f64(v: f64) -> Option<Self> {
        Some(v as f32) // the core refuses what is not finite as f32
    }
}

macro_rules! json_int {
    ($t:ty, $what:literal) => {
        impl JsonNumber for $t {
            const WHAT: &'static str = $what;
            fn from_i64(v: i64) -> Option<Self> {
                <$t>::try_from(v).ok()
            }
            fn from_u64(v: u64) -> Option<Self> {
                <$t>::try_from(v).ok()
            }
            fn from_f64(_: f64) -> Option<Self> {
                None
            }
        }
    };
}
json_int!(i32, "an INT32 integer");
json_int!(i64, "an INT64 integer");
json_int!(u64, "a UINT64 integer");

/// Reads a number or a nested array of numbers, row major, into one flat vector.
struct Flat<'v, T>(&'v mut Vec<T>);

impl<'de, T: JsonNumber> serde::de::DeserializeSeed<'de> for Flat<'_, T> {
    type Value = ();
    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de, T: JsonNumber> serde::de::Visitor<'de> for Flat<'_, T> {
    type Value = ();

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{} or an array of them", T::WHAT)
    }

    fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<(), E> {
        let x = T::from_i64(v).ok_or_else(|| E::custom(format!("{v} is not {}", T::WHAT)))?;
        self.0.push(x);
        Ok(())
    }

    fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<(), E> {
        let x = T::from_u64(v).ok_or_else(|| E::custom(format!("{v} is not {}", T::WHAT)))?;
        self.0.push(x);
        Ok(())
    }

    fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<(), E> {
        let x = T::from_f64(v).ok_or_else(|| E::custom(format!("{v} is not {}", T::WHAT)))?;
        self.0.push(x);
        Ok(())
    }

    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        let out = self.0;
        while seq.next_element_seed(Flat(&mut *out))?.is_some() {}
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_json_data_flattens_row_major_and_checks_ranges() {
        let raw = RawValue::from_string("[[1, 2.5], [3e0, -4]]".into()).unwrap();
        let mut f = Vec::<f32>::new();
        flatten(&raw, &mut f).unwrap();
        assert_eq!(f, [1.0, 2.5, 3.0, -4.0]);
        let mut i = Vec::<i32>::new();
        assert!(flatten(&raw, &mut i).is_err(), "2.5 is not an integer");
        let big = RawValue::from_string("[4294967296]".into()).unwrap();
        assert!(flatten(&big, &mut Vec::<i32>::new()).is_err());
        let mut u = Vec::<u64>::new();
        flatten(
            &RawValue::from_string("[18446744073709551615]".into()).unwrap(),
            &mut u,
        )
        .unwrap();
        assert_eq!(u, [u64::MAX]);
        assert!(flatten(&RawValue::from_string("[-1]".into()).unwrap(), &mut u).is_err());
    }
}
