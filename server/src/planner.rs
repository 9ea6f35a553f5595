//! The native `evadrive.v1.Planner` service.
use std::pin::Pin;
use std::sync::Arc;

use evadrive_proto::planner as pb;
use futures::{Stream, StreamExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::errors::{check_name, echo, ServeError, MAX_NAME_BYTES};
use crate::model::ServedModel;
use crate::queue::Delivered;
use crate::record::Origin;
use crate::service::{grpc_timeout, Admission};
use crate::telemetry::{self, RequestSpan};
use crate::validate;
use evadrive_engine::SceneResult;

pub struct PlannerService {
    pub core: Arc<Admission>,
}

const API: &str = "native";
const SERVICE: &str = "evadrive.v1.Planner";

fn trajectory(poses: &[f32]) -> pb::Trajectory {
    pb::Trajectory {
        poses: poses
            .chunks_exact(3)
            .map(|p| pb::Pose {
                x: p[0],
                y: p[1],
                heading: p[2],
            })
            .collect(),
    }
}

fn candidate(
    dims: &ServedModel,
    round: &evadrive_engine::RoundResult,
    n: usize,
    crowding: f64,
) -> pb::Candidate {
    let pose_len = dims.n_poses * 3;
    pb::Candidate {
        index: n as u32,
        trajectory: Some(trajectory(
            &round.candidates[n * pose_len..(n + 1) * pose_len],
        )),
        rewards: round.rewards[n * 5..n * 5 + 5].to_vec(),
        rank: round.ranks[n],
        crowding_distance: crowding,
    }
}

/// What a request resolved to (the model's defaults filled in), echoed in its response.
#[derive(Clone, Copy, Debug)]
pub struct Resolved {
    pub preference: [f32; 5],
    pub iterations: usize,
    pub guidance: usize,
}

impl From<&evadrive_engine::SceneRequest> for Resolved {
    fn from(s: &evadrive_engine::SceneRequest) -> Self {
        Resolved {
            preference: s.preference,
            iterations: s.iterations,
            guidance: s.guidance,
        }
    }
}

pub fn response(
    dims: &ServedModel,
    id: String,
    s: Resolved,
    d: Delivered<SceneResult>,
    all: bool,
) -> Result<pb::PlanResponse, ServeError> {
    let a = d.answer?;
    let rounds = a
        .rounds
        .iter()
        .enumerate()
        .map(|(t, r)| {
            let front = r
                .front
                .iter()
                .zip(&r.crowding)
                .map(|(&n, &c)| candidate(dims, r, n, c))
                .collect();
            let candidates = if all {
                (0..dims.n_candidates)
                    .map(|n| {
                        let c = r
                            .front
                            .iter()
                            .position(|&f| f == n)
                            .map_or(0.0, |i| r.crowding[i]);
                        candidate(dims, r, n, c)
                    })
                    .collect()
            } else {
                Vec::new()
            };
            pb::Round {
                round: t as u32,
                front,
                guidance: r.guidance.iter().map(|&g| g as u32).collect(),
                elites: r.elites.iter().map(|&e| e as u32).collect(),
                candidates,
            }
        })
        .collect();
    let last = a.rounds.last().expect("K >= 1");
    let fi = a.final_index;
    Ok(pb::PlanResponse {
        request_id: id,
        trajectory: Some(trajectory(&a.trajectory)),
        final_index: fi as u32,
        final_rewards: last.rewards[fi * 5..fi * 5 + 5].to_vec(),
        rounds,
        timing: Some(pb::Timing {
            queue_ms: d.queue.as_secs_f64() * 1e3,
            compute_ms: d.compute.as_secs_f64() * 1e3,
            batch_size: d.batch_size as u32,
        }),
        iterations: s.iterations as u32,
        guidance: s.guidance as u32,
        preference: s.preference.to_vec(),
        model_version: dims.version.clone(),
    })
}

impl PlannerService {
    /// Plans one scene; `span` (tracing on) ends with the outcome.
    async fn plan_one(
        &self,
        req: pb::PlanRequest,
        timeout: Option<std::time::Duration>,
        mut span: Option<RequestSpan>,
    ) -> Result<pb::PlanResponse, ServeError> {
        let res = self.plan_scene(req, timeout, span.as_mut()).await;
        telemetry::finish(span, &res);
        res
    }

    async fn plan_scene(
        &self,
        req: pb::PlanRequest,
        timeout: Option<std::time::Duration>,
        span: Option<&mut RequestSpan>,
    ) -> Result<pb::PlanResponse, ServeError> {
        let dims = self.core.dims();
        let checked = check_name("request_id", &req.request_id)
            .and_then(|()| validate::plan_request(&dims, &req));
        let scene = match checked {
            Ok(s) => s,
            Err(e) => {
                self.core.count(API, e.code(), 1);
                return Err(e);
            }
        };
        let (id, all) = (req.request_id.clone(), req.return_candidates);
        // What the answer echoes, taken now so the scene (0.5 MiB at the paper size) moves
        // into the queue instead of being copied.
        let resolved = Resolved::from(scene.request());
        let origin = if self.core.recorder.is_some() {
            Origin::Native(req)
        } else {
            Origin::Other
        };
        let mut served = self
            .core
            .plan_traced(API, &dims, vec![scene], timeout, origin, span.as_deref())
            .await?;
        if let Some(s) = span {
            s.begin_encode();
        }
        let d = served.answers.pop().expect("one scene, one answer");
        response(&served.dims, id, resolved, d, all)
    }
}

type PlanStreamOut = Pin<Box<dyn Stream<Item = Result<pb::PlanStreamResponse, Status>> + Send>>;

#[tonic::async_trait]
impl pb::planner_server::Planner for PlannerService {
    async fn plan(
        &self,
        request: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanResponse>, Status> {
        let timeout = grpc_timeout(request.metadata());
        let span = self.core.telemetry.as_ref().map(|t| {
            let parent = t.parent(request.metadata().as_ref());
            t.grpc(SERVICE, "Plan", API, &parent)
        });
        Ok(Response::new(
            self.plan_one(request.into_inner(), timeout, span).await?,
        ))
    }

    type PlanStreamStream = PlanStreamOut;

    async fn plan_stream(
        &self,
        request: Request<Streaming<pb::PlanRequest>>,
    ) -> Result<Response<PlanStreamOut>, Status> {
        let timeout = grpc_timeout(request.metadata());
        // Tracing on: each scene gets its own span, a child of the stream's `traceparent`.
        let parent = self
            .core
            .telemetry
            .as_ref()
            .map(|t| (t.clone(), t.parent(request.metadata().as_ref())));
        let mut incoming = request.into_inner();
        let (tx, rx) = mpsc::channel(64);
        let this = PlannerService {
            core: self.core.clone(),
        };
        tokio::spawn(async move {
            // Each scene is planned concurrently; answers go out as they finish.
            let mut pending = futures::stream::FuturesUnordered::new();
            let mut broken = None;
            let cap = this.core.dims().limits.max_stream_inflight;
            loop {
                tokio::select! {
                    // At the per-stream cap, stop reading: HTTP/2 flow control holds the client.
                    next = incoming.next(), if pending.len() < cap => match next {
                        Some(Ok(req)) => {
                            // A refused id is echoed shortened in its PlanError.
                            let id = if req.request_id.len() > MAX_NAME_BYTES {
                                echo(&req.request_id)
                            } else {
                                req.request_id.clone()
                            };
                            let span = parent
                                .as_ref()
                                .map(|(t, p)| t.grpc(SERVICE, "PlanStream", API, p));
                            let fut = this.plan_one(req, timeout, span);
                            pending.push(async move { (id, fut.await) });
                        }
                        Some(Err(status)) => {
                            broken = Some(status);
                            break;
                        }
                        None => break,
                    },
                    Some((id, res)) = pending.next(), if !pending.is_empty() => {
                        if tx.send(Ok(stream_item(id, res))).await.is_err() { return; }
                    }
                }
            }
            while let Some((id, res)) = pending.next().await {
                if tx.send(Ok(stream_item(id, res))).await.is_err() {
                    return;
                }
            }
            // The client's stream broke (e.g. a message that does not decode): answer what was
            // admitted, then end with the status that says why.
            if let Some(status) = broken {
                let why = format!("request stream ended: {}", status.message());
                let _ = tx.send(Err(Status::new(status.code(), why))).await;
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn model_info(
        &self,
        _: Request<pb::ModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfoResponse>, Status> {
        let d = &self.core.dims();
        Ok(Response::new(pb::ModelInfoResponse {
            name: d.name.clone(),
            format_version: d.format_version as u32,
            d_model: d.d_model as u32,
            n_heads: d.n_heads as u32,
            d_ffn: d.d_ffn as u32,
            n_candidates: d.n_candidates as u32,
            n_poses: d.n_poses as u32,
            n_history: d.n_history as u32,
            n_image_tokens: d.n_image_tokens as u32,
            d_image: d.d_image as u32,
            d_ego: d.d_ego as u32,
            n_stage1_layers: d.n_stage1_layers as u32,
            n_decoder_layers: d.n_decoder_layers as u32,
            objectives: d.objectives.clone(),
            presets: d
                .presets
                .iter()
                .map(|(n, w)| pb::PresetWeights {
                    name: n.clone(),
                    weights: w.to_vec(),
                })
                .collect(),
            default_iterations: d.default_iterations as u32,
            max_iterations: d.max_iterations as u32,
            default_guidance: d.default_guidance as u32,
            backend: self.core.backend.clone(),
            max_batch: d.limits.max_batch as u32,
            max_queue: d.limits.max_queue as u32,
            max_message_bytes: d.limits.max_message_bytes as u64,
            tau: d.tau,
            r#loop: match d.loop_kind {
                evadrive_engine::Loop::Elitist => "elitist".into(),
                evadrive_engine::Loop::Paper => "paper".into(),
            },
            n_elite: d.n_elite as u32,
            tau_preference: d.tau_preference,
            model_version: d.version.clone(),
            elite_step: d.elite_step,
            offspring_step: d.offspring_step,
        }))
    }
}

fn stream_item(id: String, res: Result<pb::PlanResponse, ServeError>) -> pb::PlanStreamResponse {
    let result = match res {
        Ok(r) => pb::plan_stream_response::Result::Response(r),
        Err(e) => pb::plan_stream_response::Result::Error(pb::PlanError {
            request_id: id,
            code: e.code() as i32,
            message: e.to_string(),
        }),
    };
    pb::PlanStreamResponse {
        result: Some(result),
    }
}
