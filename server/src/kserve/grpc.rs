//! The gRPC transport (`inference.GRPCInferenceService`), and the model repository calls.
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use evadrive_proto::kserve as kv;
use tonic::{Request, Response, Status};

use crate::errors::ServeError;
use crate::service::{grpc_timeout, Admission};
use crate::telemetry::{self, RequestSpan};

use super::decode::InferRequest;
use super::infer::{check_model, infer_traced, model_metadata};
use super::schema::MODEL_NAME;

const API: &str = "kserve";
const SERVICE: &str = "inference.GRPCInferenceService";

pub struct KserveService {
    pub core: Arc<Admission>,
    pub ready: Arc<std::sync::atomic::AtomicBool>,
    /// The model repository calls (`--repository-api`); `None`: they answer UNIMPLEMENTED.
    pub reloader: Option<Arc<crate::reload::Reloader>>,
}

impl KserveService {
    fn repository(&self) -> Result<&Arc<crate::reload::Reloader>, Status> {
        self.reloader.as_ref().ok_or_else(|| {
            Status::unimplemented("the model repository API is off (--repository-api false)")
        })
    }

    /// ModelInfer's answer (tracing on: `span` gets its spans; the caller ends it).
    async fn infer_response(
        &self,
        req: &kv::ModelInferRequest,
        timeout: Option<Duration>,
        span: Option<&mut RequestSpan>,
    ) -> Result<kv::ModelInferResponse, ServeError> {
        let neutral = match InferRequest::from_grpc(req) {
            Ok(r) => r,
            Err(e) => {
                self.core.count(API, e.code(), 1);
                return Err(e);
            }
        };
        let (outs, model_version) = infer_traced(&self.core, API, &neutral, timeout, span).await?;
        Ok(kv::ModelInferResponse {
            model_name: MODEL_NAME.into(),
            model_version,
            id: req.id.clone(),
            parameters: HashMap::new(),
            outputs: outs
                .iter()
                .map(|o| kv::model_infer_response::InferOutputTensor {
                    name: o.name.into(),
                    datatype: o.datatype.into(),
                    shape: o.shape.clone(),
                    parameters: HashMap::new(),
                    contents: None,
                })
                .collect(),
            raw_output_contents: outs.into_iter().map(|o| o.bytes).collect(),
        })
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
        check_model(&r.get_ref().name)?;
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
            extensions: if self.reloader.is_some() {
                vec!["model_repository".into()]
            } else {
                vec![]
            },
        }))
    }

    async fn model_metadata(
        &self,
        r: Request<kv::ModelMetadataRequest>,
    ) -> Result<Response<kv::ModelMetadataResponse>, Status> {
        check_model(&r.get_ref().name)?;
        Ok(Response::new(model_metadata(&self.core)))
    }

    async fn model_infer(
        &self,
        request: Request<kv::ModelInferRequest>,
    ) -> Result<Response<kv::ModelInferResponse>, Status> {
        let timeout = grpc_timeout(request.metadata());
        let mut span = self.core.telemetry.as_ref().map(|t| {
            let parent = t.parent(request.metadata().as_ref());
            t.grpc(SERVICE, "ModelInfer", API, &parent)
        });
        let req = request.into_inner();
        let res = self.infer_response(&req, timeout, span.as_mut()).await;
        telemetry::finish(span, &res);
        Ok(Response::new(res?))
    }

    async fn repository_index(
        &self,
        _: Request<kv::RepositoryIndexRequest>,
    ) -> Result<Response<kv::RepositoryIndexResponse>, Status> {
        self.repository()?;
        let ready = self.ready.load(std::sync::atomic::Ordering::Acquire);
        Ok(Response::new(kv::RepositoryIndexResponse {
            models: vec![kv::repository_index_response::ModelIndex {
                name: MODEL_NAME.into(),
                version: self.core.dims().version.clone(),
                state: if ready { "READY" } else { "UNAVAILABLE" }.into(),
                reason: String::new(),
            }],
        }))
    }

    /// Reloads the served model from its folder (the only model; the name must be ours). Load
    /// with a config or files in `parameters` (Triton's override) is refused: the folder is the
    /// one source of a model. Answers when the new model serves, or with the loader's message
    /// (FAILED_PRECONDITION) while the old one keeps serving.
    async fn repository_model_load(
        &self,
        r: Request<kv::RepositoryModelLoadRequest>,
    ) -> Result<Response<kv::RepositoryModelLoadResponse>, Status> {
        let reloader = self.repository()?;
        let req = r.get_ref();
        check_model(&req.model_name)?;
        if !req.parameters.is_empty() {
            return Err(Status::invalid_argument(
                "parameters (config, files) are not supported: the server reloads the model \
                 folder it was started with (--model)",
            ));
        }
        reloader.reload("repository").await.map_err(|e| {
            Status::failed_precondition(format!(
                "reload failed, the previous model keeps serving: {e}"
            ))
        })?;
        Ok(Response::new(kv::RepositoryModelLoadResponse {}))
    }

    async fn repository_model_unload(
        &self,
        r: Request<kv::RepositoryModelUnloadRequest>,
    ) -> Result<Response<kv::RepositoryModelUnloadResponse>, Status> {
        self.repository()?;
        check_model(&r.get_ref().model_name)?;
        Err(Status::failed_precondition(
            "the server serves exactly one model and does not unload it (stop the server, or \
             RepositoryModelLoad to replace it)",
        ))
    }
}
