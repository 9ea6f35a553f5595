//! KServe v2 (`inference.GRPCInferenceService`): the planner as one model whose inputs and
//! outputs are tensors with a leading batch dimension B, so Triton's clients work unchanged.
//!
//! Inputs: `ego_status FP32 [B, E]`, `history FP32 [B, M_h, 3]`,
//! `image_features FP32|FP16 [B, L, D_f]`, optional `preference FP32 [B, 5]` (balanced),
//! `iterations INT32 [B]`, `guidance INT32 [B]` (0 or absent: model default),
//! `seed UINT64 [B]` (absent: 0). Outputs (the last round): `trajectory FP32 [B, P, 3]`,
//! `final_index INT32 [B]`, `final_rewards FP32 [B, 5]`, `candidates FP32 [B, N, P, 3]`,
//! `rewards FP32 [B, N, 5]`, `pareto_rank INT32 [B, N]`, `crowding_distance FP32 [B, N]`
//! (0 off the front, +inf at its boundary).
use std::collections::HashMap;
use std::sync::Arc;

use tonic::{Request, Response, Status};

use crate::errors::{check_name, echo, ServeError};
use crate::model::ModelDims;
use crate::proto::kserve as kv;
use crate::record::Origin;
use crate::service::{grpc_timeout, Core};
use crate::validate::{self, Scene};

pub const MODEL_NAME: &str = "evadrive";
const API: &str = "kserve";

pub struct KserveService {
    pub core: Arc<Core>,
    pub ready: Arc<std::sync::atomic::AtomicBool>,
}

struct Input<'a> {
    tensor: &'a kv::model_infer_request::InferInputTensor,
    raw: Option<&'a [u8]>,
}

impl Input<'_> {
    fn field(&self) -> String {
        format!("inputs[{}]", echo(&self.tensor.name))
    }

    fn check_shape(&self, want: &[usize]) -> Result<(), ServeError> {
        let got: Vec<i64> = self.tensor.shape.clone();
        if got.len() != want.len() || got.iter().zip(want).any(|(&g, &w)| g != w as i64) {
            return Err(ServeError::invalid(
                self.field(),
                format!("shape {got:?}, expected {want:?}"),
            ));
        }
        Ok(())
    }

    fn floats(&self, count: usize) -> Result<Vec<f32>, ServeError> {
        let f16 = match self.tensor.datatype.as_str() {
            "FP32" => false,
            "FP16" => true,
            t => {
                return Err(ServeError::invalid(
                    self.field(),
                    format!("datatype {t}, expected FP32 or FP16"),
                ))
            }
        };
        match self.raw {
            Some(raw) => validate::decode_floats(&self.field(), f16, raw, count),
            None => {
                let c = self
                    .tensor
                    .contents
                    .as_ref()
                    .map(|c| c.fp32_contents.as_slice())
                    .unwrap_or(&[]);
                if f16 || c.len() != count {
                    return Err(ServeError::invalid(
                        self.field(),
                        format!(
                            "{} fp32_contents, expected {count} (FP16 needs raw_input_contents)",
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
        let v: Vec<i64> = match (self.tensor.datatype.as_str(), self.raw) {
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
                .tensor
                .contents
                .as_ref()
                .map(|c| c.int_contents.iter().map(|&x| i64::from(x)).collect())
                .unwrap_or_default(),
            ("INT64", None) => self
                .tensor
                .contents
                .as_ref()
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
        let v: Vec<u64> = match (self.tensor.datatype.as_str(), self.raw) {
            ("UINT64", Some(r)) if r.len() == count * 8 => r
                .chunks_exact(8)
                .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
                .collect(),
            ("UINT64", None) => self
                .tensor
                .contents
                .as_ref()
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
fn check_request_names(req: &kv::ModelInferRequest, requested: &[&str]) -> Result<(), ServeError> {
    check_name("id", &req.id)?;
    check_name("model_name", &req.model_name)?;
    check_name("model_version", &req.model_version)?;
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

/// Splits a KServe request into validated scenes.
pub fn scenes(dims: &ModelDims, req: &kv::ModelInferRequest) -> Result<Vec<Scene>, ServeError> {
    if !req.model_name.is_empty() && req.model_name != MODEL_NAME {
        return Err(ServeError::UnknownModel(req.model_name.clone()));
    }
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
    let mut inputs = HashMap::new();
    for (i, t) in req.inputs.iter().enumerate() {
        const KNOWN: [&str; 7] = [
            "ego_status",
            "history",
            "image_features",
            "preference",
            "iterations",
            "guidance",
            "seed",
        ];
        if !KNOWN.contains(&t.name.as_str()) {
            return Err(ServeError::invalid(
                format!("inputs[{}]", echo(&t.name)),
                format!("unknown input; the model takes {KNOWN:?}"),
            ));
        }
        let raw = req.raw_input_contents.get(i).map(|r| r.as_slice());
        if inputs
            .insert(t.name.as_str(), Input { tensor: t, raw })
            .is_some()
        {
            return Err(ServeError::invalid(
                format!("inputs[{}]", echo(&t.name)),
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
            Ok(Scene {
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
            })
        })
        .collect()
}

struct Out {
    name: &'static str,
    datatype: &'static str,
    shape: Vec<i64>,
    bytes: Vec<u8>,
}

fn f32_bytes(v: impl IntoIterator<Item = f32>) -> Vec<u8> {
    v.into_iter().flat_map(f32::to_le_bytes).collect()
}

fn i32_bytes(v: impl IntoIterator<Item = i32>) -> Vec<u8> {
    v.into_iter().flat_map(i32::to_le_bytes).collect()
}

pub fn outputs(
    dims: &ModelDims,
    answers: &[crate::model::Answer],
) -> Vec<(&'static str, &'static str, Vec<i64>, Vec<u8>)> {
    let b = answers.len() as i64;
    let (n, p) = (dims.n_candidates, dims.n_poses);
    fn last(a: &crate::model::Answer) -> &evadrive_engine::RoundResult {
        a.rounds.last().expect("K >= 1")
    }
    let mut crowd = Vec::with_capacity(answers.len() * n);
    for a in answers {
        let r = last(a);
        let mut c = vec![0f32; n];
        for (&i, &d) in r.front.iter().zip(&r.crowding) {
            c[i] = d as f32;
        }
        crowd.extend(c);
    }
    let outs = vec![
        Out {
            name: "trajectory",
            datatype: "FP32",
            shape: vec![b, p as i64, 3],
            bytes: f32_bytes(answers.iter().flat_map(|a| a.trajectory.iter().copied())),
        },
        Out {
            name: "final_index",
            datatype: "INT32",
            shape: vec![b],
            bytes: i32_bytes(answers.iter().map(|a| a.final_index as i32)),
        },
        Out {
            name: "final_rewards",
            datatype: "FP32",
            shape: vec![b, 5],
            bytes: f32_bytes(answers.iter().flat_map(|a| {
                let i = a.final_index;
                last(a).rewards[i * 5..i * 5 + 5].iter().copied()
            })),
        },
        Out {
            name: "candidates",
            datatype: "FP32",
            shape: vec![b, n as i64, p as i64, 3],
            bytes: f32_bytes(
                answers
                    .iter()
                    .flat_map(|a| last(a).candidates.iter().copied()),
            ),
        },
        Out {
            name: "rewards",
            datatype: "FP32",
            shape: vec![b, n as i64, 5],
            bytes: f32_bytes(answers.iter().flat_map(|a| last(a).rewards.iter().copied())),
        },
        Out {
            name: "pareto_rank",
            datatype: "INT32",
            shape: vec![b, n as i64],
            bytes: i32_bytes(
                answers
                    .iter()
                    .flat_map(|a| last(a).ranks.iter().map(|&r| r as i32)),
            ),
        },
        Out {
            name: "crowding_distance",
            datatype: "FP32",
            shape: vec![b, n as i64],
            bytes: f32_bytes(crowd),
        },
    ];
    outs.into_iter()
        .map(|o| (o.name, o.datatype, o.shape, o.bytes))
        .collect()
}

pub const OUTPUT_NAMES: [&str; 7] = [
    "trajectory",
    "final_index",
    "final_rewards",
    "candidates",
    "rewards",
    "pareto_rank",
    "crowding_distance",
];

fn tensor_meta(
    name: &str,
    datatype: &str,
    shape: Vec<i64>,
) -> kv::model_metadata_response::TensorMetadata {
    kv::model_metadata_response::TensorMetadata {
        name: name.into(),
        datatype: datatype.into(),
        shape,
    }
}

impl KserveService {
    fn check_model(&self, name: &str) -> Result<(), Status> {
        if name != MODEL_NAME {
            return Err(ServeError::UnknownModel(name.into()).into());
        }
        Ok(())
    }
}

#[tonic::async_trait]
impl kv::grpc_inference_service_server::GrpcInferenceService for KserveService {
    async fn server_live(
        &self,
        _: Request<kv::ServerLiveRequest>,
    ) -> Result<Response<kv::ServerLiveResponse>, Status> {
        Ok(Response::new(kv::ServerLiveResponse { live: true }))
    }

    async fn server_ready(
        &self,
        _: Request<kv::ServerReadyRequest>,
    ) -> Result<Response<kv::ServerReadyResponse>, Status> {
        let ready = self.ready.load(std::sync::atomic::Ordering::Acquire);
        Ok(Response::new(kv::ServerReadyResponse { ready }))
    }

    async fn model_ready(
        &self,
        r: Request<kv::ModelReadyRequest>,
    ) -> Result<Response<kv::ModelReadyResponse>, Status> {
        self.check_model(&r.get_ref().name)?;
        let ready = self.ready.load(std::sync::atomic::Ordering::Acquire);
        Ok(Response::new(kv::ModelReadyResponse { ready }))
    }

    async fn server_metadata(
        &self,
        _: Request<kv::ServerMetadataRequest>,
    ) -> Result<Response<kv::ServerMetadataResponse>, Status> {
        Ok(Response::new(kv::ServerMetadataResponse {
            name: "evadrive".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            extensions: vec![],
        }))
    }

    async fn model_metadata(
        &self,
        r: Request<kv::ModelMetadataRequest>,
    ) -> Result<Response<kv::ModelMetadataResponse>, Status> {
        self.check_model(&r.get_ref().name)?;
        let d = &self.core.dims;
        let (n, p) = (d.n_candidates as i64, d.n_poses as i64);
        Ok(Response::new(kv::ModelMetadataResponse {
            name: MODEL_NAME.into(),
            versions: vec!["1".into()],
            platform: format!("evadrive_{}", self.core.backend),
            inputs: vec![
                tensor_meta("ego_status", "FP32", vec![-1, d.d_ego as i64]),
                tensor_meta("history", "FP32", vec![-1, d.n_history as i64, 3]),
                tensor_meta(
                    "image_features",
                    "FP32",
                    vec![-1, d.n_image_tokens as i64, d.d_image as i64],
                ),
                tensor_meta("preference", "FP32", vec![-1, 5]),
                tensor_meta("iterations", "INT32", vec![-1]),
                tensor_meta("guidance", "INT32", vec![-1]),
                tensor_meta("seed", "UINT64", vec![-1]),
            ],
            outputs: vec![
                tensor_meta("trajectory", "FP32", vec![-1, p, 3]),
                tensor_meta("final_index", "INT32", vec![-1]),
                tensor_meta("final_rewards", "FP32", vec![-1, 5]),
                tensor_meta("candidates", "FP32", vec![-1, n, p, 3]),
                tensor_meta("rewards", "FP32", vec![-1, n, 5]),
                tensor_meta("pareto_rank", "INT32", vec![-1, n]),
                tensor_meta("crowding_distance", "FP32", vec![-1, n]),
            ],
        }))
    }

    async fn model_infer(
        &self,
        request: Request<kv::ModelInferRequest>,
    ) -> Result<Response<kv::ModelInferResponse>, Status> {
        let timeout = grpc_timeout(request.metadata());
        let req = request.into_inner();
        let requested: Vec<&str> = req.outputs.iter().map(|o| o.name.as_str()).collect();
        if let Err(e) = check_request_names(&req, &requested) {
            self.core.count(API, e.code(), 1);
            return Err(e.into());
        }
        let scenes = match scenes(&self.core.dims, &req) {
            Ok(s) => s,
            Err(e) => {
                self.core.count(API, e.code(), 1);
                return Err(e.into());
            }
        };
        let delivered = self
            .core
            .plan_from(API, scenes, timeout, Origin::Kserve(req.id.clone()))
            .await?;
        let answers: Vec<_> = delivered
            .into_iter()
            .map(|d| d.answer.expect("errors returned above"))
            .collect();
        let mut outs = outputs(&self.core.dims, &answers);
        if !requested.is_empty() {
            // Each requested output is moved out once (names are unique, checked above): the
            // answer is never larger than one copy of every output.
            outs = requested
                .iter()
                .map(|name| {
                    let at = outs
                        .iter()
                        .position(|o| o.0 == *name)
                        .expect("checked above");
                    outs.swap_remove(at)
                })
                .collect();
        }
        Ok(Response::new(kv::ModelInferResponse {
            model_name: MODEL_NAME.into(),
            model_version: "1".into(),
            id: req.id,
            parameters: HashMap::new(),
            outputs: outs
                .iter()
                .map(
                    |(name, dt, shape, _)| kv::model_infer_response::InferOutputTensor {
                        name: (*name).into(),
                        datatype: (*dt).into(),
                        shape: shape.clone(),
                        parameters: HashMap::new(),
                        contents: None,
                    },
                )
                .collect(),
            raw_output_contents: outs.into_iter().map(|o| o.3).collect(),
        }))
    }
}
