//! What both transports share beyond decoding: the inference itself (queue, recording,
//! counting, the outputs asked for) and the model's metadata.
use std::time::Duration;

use evadrive_proto::kserve as kv;

use crate::errors::ServeError;
use crate::record::Origin;
use crate::service::Admission;
use crate::telemetry::RequestSpan;

use super::decode::{check_request_names, scenes_of, InferRequest};
use super::encode::{outputs, OutputTensor};
use super::schema::MODEL_NAME;

/// The transport-neutral inference: checks names, validates the tensors into scenes, plans
/// them through the shared queue (recorded as a KServe request, counted under `api`), and
/// returns the requested outputs in the order asked (all of them when none was named), with
/// the version of the model that planned them (the responses' `model_version`). `timeout` is
/// the caller's deadline, if any. With a `span`, queue and compute spans go to it, and its
/// `encode` span starts once the answers are in (the caller ends it with the request).
pub async fn infer_traced(
    core: &Admission,
    api: &'static str,
    req: &InferRequest<'_>,
    timeout: Option<Duration>,
    span: Option<&mut RequestSpan>,
) -> Result<(Vec<OutputTensor>, String), ServeError> {
    let dims = core.dims();
    let scenes = match check_request_names(req).and_then(|()| scenes_of(&dims, req)) {
        Ok(s) => s,
        Err(e) => {
            core.count(api, e.code(), 1);
            return Err(e);
        }
    };
    let served = core
        .plan_traced(
            api,
            &dims,
            scenes,
            timeout,
            Origin::Kserve(req.id.to_string()),
            span.as_deref(),
        )
        .await?;
    if let Some(s) = span {
        s.begin_encode();
    }
    let answers: Vec<_> = served
        .answers
        .into_iter()
        .map(|d| d.answer.expect("errors returned above"))
        .collect();
    let mut outs = outputs(&served.dims, &answers);
    if !req.outputs.is_empty() {
        // Each requested output is moved out once (names are unique, checked above): the
        // answer is never larger than one copy of every output.
        outs = req
            .outputs
            .iter()
            .map(|name| {
                let at = outs
                    .iter()
                    .position(|o| o.name == *name)
                    .expect("checked above");
                outs.swap_remove(at)
            })
            .collect();
    }
    Ok((outs, served.dims.version.clone()))
}

/// Refuses any model but ours (NOT_FOUND).
pub fn check_model(name: &str) -> Result<(), ServeError> {
    if name != MODEL_NAME {
        return Err(ServeError::UnknownModel(name.into()));
    }
    Ok(())
}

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

/// The model's metadata (both transports answer it).
pub fn model_metadata(core: &Admission) -> kv::ModelMetadataResponse {
    let d = &core.dims();
    let (n, p) = (d.n_candidates as i64, d.n_poses as i64);
    kv::ModelMetadataResponse {
        name: MODEL_NAME.into(),
        versions: vec![d.version.clone()],
        platform: format!("evadrive_{}", core.backend),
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
    }
}
