//! A KServe request, from either transport, as validated scenes: every input's name, datatype,
//! shape and values checked, errors naming the input (and the scene, for per-scene values).
use std::collections::HashMap;

use evadrive_proto::kserve as kv;

use crate::errors::{check_name, echo, ServeError};
use crate::model::ServedModel;
use crate::validate;
use evadrive_engine::{SceneRequest, ValidScene};

use super::schema::{INPUT_NAMES, MODEL_NAME, OUTPUT_NAMES};

/// A KServe v2 inference request as either transport carries it.
pub struct InferRequest<'a> {
    /// Empty: the served model (gRPC allows it; HTTP names it in the path).
    pub model_name: &'a str,
    pub model_version: &'a str,
    pub id: &'a str,
    pub inputs: Vec<InputTensor<'a>>,
    /// The outputs asked for, in order; empty: all of them.
    pub outputs: Vec<&'a str>,
}

pub struct InputTensor<'a> {
    pub name: &'a str,
    pub datatype: &'a str,
    pub shape: &'a [i64],
    pub data: TensorData<'a>,
}

/// A tensor's values as they arrived.
pub enum TensorData<'a> {
    /// Little-endian bytes, row major: gRPC `raw_input_contents`, HTTP binary tensor data.
    Raw(&'a [u8]),
    /// Typed values: gRPC `contents`, HTTP JSON `data` (read into the field of its datatype).
    Typed(Option<&'a kv::InferTensorContents>),
}

impl<'a> InferRequest<'a> {
    /// The gRPC request as the core reads it (`raw_input_contents`, when present, gives every
    /// input's data, in order).
    pub fn from_grpc(req: &'a kv::ModelInferRequest) -> Result<Self, ServeError> {
        if !req.raw_input_contents.is_empty() && req.raw_input_contents.len() != req.inputs.len() {
            return Err(ServeError::invalid(
                "raw_input_contents",
                format!(
                    "{} entries for {} inputs",
                    req.raw_input_contents.len(),
                    req.inputs.len()
                ),
            ));
        }
        Ok(InferRequest {
            model_name: &req.model_name,
            model_version: &req.model_version,
            id: &req.id,
            inputs: req
                .inputs
                .iter()
                .enumerate()
                .map(|(i, t)| InputTensor {
                    name: &t.name,
                    datatype: &t.datatype,
                    shape: &t.shape,
                    data: match req.raw_input_contents.get(i) {
                        Some(raw) => TensorData::Raw(raw),
                        None => TensorData::Typed(t.contents.as_ref()),
                    },
                })
                .collect(),
            outputs: req.outputs.iter().map(|o| o.name.as_str()).collect(),
        })
    }
}

struct Input<'a> {
    tensor: &'a InputTensor<'a>,
}

impl Input<'_> {
    fn field(&self) -> String {
        format!("inputs[{}]", echo(self.tensor.name))
    }

    fn raw(&self) -> Option<&[u8]> {
        match self.tensor.data {
            TensorData::Raw(r) => Some(r),
            TensorData::Typed(_) => None,
        }
    }

    fn contents(&self) -> Option<&kv::InferTensorContents> {
        match self.tensor.data {
            TensorData::Raw(_) => None,
            TensorData::Typed(c) => c,
        }
    }

    fn check_shape(&self, want: &[usize]) -> Result<(), ServeError> {
        let got: Vec<i64> = self.tensor.shape.to_vec();
        if got.len() != want.len() || got.iter().zip(want).any(|(&g, &w)| g != w as i64) {
            return Err(ServeError::invalid(
                self.field(),
                format!("shape {got:?}, expected {want:?}"),
            ));
        }
        Ok(())
    }

    fn floats(&self, count: usize) -> Result<Vec<f32>, ServeError> {
        let f16 = match self.tensor.datatype {
            "FP32" => false,
            "FP16" => true,
            t => {
                return Err(ServeError::invalid(
                    self.field(),
                    format!("datatype {t}, expected FP32 or FP16"),
                ))
            }
        };
        match self.raw() {
            Some(raw) => validate::decode_floats(&self.field(), f16, raw, count),
            None => {
                let c = self
                    .contents()
                    .map(|c| c.fp32_contents.as_slice())
                    .unwrap_or(&[]);
                if f16 || c.len() != count {
                    return Err(ServeError::invalid(
                        self.field(),
                        format!(
                            "{} FP32 values, expected {count} (FP16 needs raw_input_contents, \
                             or binary tensor data over HTTP)",
                            c.len()
                        ),
                    ));
                }
                validate::finite(&self.field(), c)?;
                Ok(c.to_vec())
            }
        }
    }

    fn ints(&self, count: usize) -> Result<Vec<i64>, ServeError> {
        let field = self.field();
        let bad = |n: usize| ServeError::invalid(&field, format!("{n} values, expected {count}"));
        let v: Vec<i64> = match (self.tensor.datatype, self.raw()) {
            ("INT32", Some(r)) if r.len() == count * 4 => r
                .chunks_exact(4)
                .map(|b| i64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])))
                .collect(),
            ("INT64", Some(r)) if r.len() == count * 8 => r
                .chunks_exact(8)
                .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
                .collect(),
            ("INT32" | "INT64", Some(r)) => return Err(bad(r.len())),
            ("INT32", None) => self
                .contents()
                .map(|c| c.int_contents.iter().map(|&x| i64::from(x)).collect())
                .unwrap_or_default(),
            ("INT64", None) => self
                .contents()
                .map(|c| c.int64_contents.clone())
                .unwrap_or_default(),
            (t, _) => {
                return Err(ServeError::invalid(
                    &field,
                    format!("datatype {t}, expected INT32 or INT64"),
                ))
            }
        };
        if v.len() != count {
            return Err(bad(v.len()));
        }
        Ok(v)
    }

    fn seeds(&self, count: usize) -> Result<Vec<u64>, ServeError> {
        let field = self.field();
        let v: Vec<u64> = match (self.tensor.datatype, self.raw()) {
            ("UINT64", Some(r)) if r.len() == count * 8 => r
                .chunks_exact(8)
                .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
                .collect(),
            ("UINT64", None) => self
                .contents()
                .map(|c| c.uint64_contents.clone())
                .unwrap_or_default(),
            ("UINT64", Some(r)) => {
                return Err(ServeError::invalid(
                    &field,
                    format!("{} bytes, expected {}", r.len(), count * 8),
                ))
            }
            (t, _) => {
                return Err(ServeError::invalid(
                    &field,
                    format!("datatype {t}, expected UINT64"),
                ))
            }
        };
        if v.len() != count {
            return Err(ServeError::invalid(
                &field,
                format!("{} values, expected {count}", v.len()),
            ));
        }
        Ok(v)
    }
}

fn batch_of(inputs: &HashMap<&str, Input>) -> Result<usize, ServeError> {
    let ego = inputs
        .get("ego_status")
        .ok_or_else(|| ServeError::invalid("inputs", "ego_status is missing"))?;
    match ego.tensor.shape.first() {
        Some(&b) if b >= 1 => Ok(b as usize),
        _ => Err(ServeError::invalid(
            ego.field(),
            "needs a leading batch dimension >= 1",
        )),
    }
}

/// Ids and names within [`MAX_NAME_BYTES`]; requested outputs known and without duplicates
/// (each copy would otherwise clone a whole output: a small request, a huge answer).
///
/// [`MAX_NAME_BYTES`]: crate::errors::MAX_NAME_BYTES
pub(super) fn check_request_names(req: &InferRequest) -> Result<(), ServeError> {
    check_name("id", req.id)?;
    check_name("model_name", req.model_name)?;
    check_name("model_version", req.model_version)?;
    let requested = &req.outputs;
    for (i, name) in requested.iter().enumerate() {
        if !OUTPUT_NAMES.contains(name) {
            return Err(ServeError::invalid(
                format!("outputs[{}]", echo(name)),
                format!("unknown output; the model has {OUTPUT_NAMES:?}"),
            ));
        }
        if requested[..i].contains(name) {
            return Err(ServeError::invalid(
                format!("outputs[{name}]"),
                "requested more than once",
            ));
        }
    }
    Ok(())
}

/// Splits a gRPC KServe request into validated scenes.
pub fn scenes(
    dims: &ServedModel,
    req: &kv::ModelInferRequest,
) -> Result<Vec<ValidScene>, ServeError> {
    if !req.model_name.is_empty() && req.model_name != MODEL_NAME {
        return Err(ServeError::UnknownModel(req.model_name.clone()));
    }
    scenes_of(dims, &InferRequest::from_grpc(req)?)
}

/// Splits a KServe request, from either transport, into validated scenes.
pub fn scenes_of(dims: &ServedModel, req: &InferRequest) -> Result<Vec<ValidScene>, ServeError> {
    if !req.model_name.is_empty() && req.model_name != MODEL_NAME {
        return Err(ServeError::UnknownModel(req.model_name.into()));
    }
    let mut inputs = HashMap::new();
    for t in &req.inputs {
        if !INPUT_NAMES.contains(&t.name) {
            return Err(ServeError::invalid(
                format!("inputs[{}]", echo(t.name)),
                format!("unknown input; the model takes {INPUT_NAMES:?}"),
            ));
        }
        if inputs.insert(t.name, Input { tensor: t }).is_some() {
            return Err(ServeError::invalid(
                format!("inputs[{}]", echo(t.name)),
                "given twice",
            ));
        }
    }
    let b = batch_of(&inputs)?;
    if b > dims.limits.max_batch * 4 {
        return Err(ServeError::invalid(
            "inputs",
            format!("batch {b} exceeds the limit {}", dims.limits.max_batch * 4),
        ));
    }
    let need = |name: &str| {
        inputs
            .get(name)
            .ok_or_else(|| ServeError::invalid("inputs", format!("{name} is missing")))
    };
    let ego = need("ego_status")?;
    ego.check_shape(&[b, dims.d_ego])?;
    let ego = ego.floats(b * dims.d_ego)?;
    let hist = need("history")?;
    hist.check_shape(&[b, dims.n_history, 3])?;
    let hist = hist.floats(b * dims.n_history * 3)?;
    let img = need("image_features")?;
    img.check_shape(&[b, dims.n_image_tokens, dims.d_image])?;
    let img_len = dims.n_image_tokens * dims.d_image;
    let img = img.floats(b * img_len)?;
    let prefs = match inputs.get("preference") {
        Some(p) => {
            p.check_shape(&[b, 5])?;
            p.floats(b * 5)?
        }
        None => validate::preset(dims, "balanced")
            .unwrap_or([0.2; 5])
            .repeat(b),
    };
    let per_scene_ints = |name: &str| -> Result<Vec<i64>, ServeError> {
        match inputs.get(name) {
            None => Ok(vec![0; b]),
            Some(t) => {
                if t.tensor.shape != [b as i64] && t.tensor.shape != [b as i64, 1] {
                    return Err(ServeError::invalid(
                        t.field(),
                        format!("shape {:?}, expected [{b}] or [{b}, 1]", t.tensor.shape),
                    ));
                }
                t.ints(b)
            }
        }
    };
    let ks = per_scene_ints("iterations")?;
    let ms = per_scene_ints("guidance")?;
    let seeds = match inputs.get("seed") {
        None => vec![0; b],
        Some(t) => {
            if t.tensor.shape != [b as i64] && t.tensor.shape != [b as i64, 1] {
                return Err(ServeError::invalid(
                    t.field(),
                    format!("shape {:?}, expected [{b}] or [{b}, 1]", t.tensor.shape),
                ));
            }
            t.seeds(b)?
        }
    };
    let to_u32 = |field: &str, v: i64| {
        u32::try_from(v)
            .map_err(|_| ServeError::invalid(field, format!("{v} is negative or too large")))
    };
    (0..b)
        .map(|i| {
            let w: [f32; 5] = prefs[i * 5..i * 5 + 5].try_into().unwrap();
            validate::checked(
                dims,
                SceneRequest {
                    ego_status: ego[i * dims.d_ego..(i + 1) * dims.d_ego].to_vec(),
                    history: hist[i * dims.n_history * 3..(i + 1) * dims.n_history * 3].to_vec(),
                    image_features: img[i * img_len..(i + 1) * img_len].to_vec(),
                    preference: validate::preference(&format!("inputs[preference][{i}]"), w)?,
                    iterations: validate::iterations(
                        dims,
                        &format!("inputs[iterations][{i}]"),
                        to_u32("inputs[iterations]", ks[i])?,
                    )?,
                    guidance: validate::guidance(
                        dims,
                        &format!("inputs[guidance][{i}]"),
                        to_u32("inputs[guidance]", ms[i])?,
                    )?,
                    seed: seeds[i],
                },
            )
        })
        .collect()
}
