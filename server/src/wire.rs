//! The engine's scenes as native-API requests. The message helpers themselves are
//! `evadrive_proto::wire` (re-exported here); only the conversion from the engine's
//! [`SceneRequest`] lives in the server, as the proto crate knows no engine types.
use evadrive_engine::SceneRequest;
use evadrive_proto::planner as pb;

pub use evadrive_proto::wire::*;

/// The request that plans `s` (its image features are `[tokens, channels]`).
pub fn plan_request(
    s: &SceneRequest,
    tokens: usize,
    channels: usize,
    request_id: String,
    return_candidates: bool,
) -> pb::PlanRequest {
    pb::PlanRequest {
        request_id,
        scene: Some(scene(
            s.ego_status.clone(),
            s.history.clone(),
            tokens,
            channels,
            &s.image_features,
        )),
        preference: Some(weights(s.preference)),
        iterations: s.iterations as u32,
        guidance: s.guidance as u32,
        seed: s.seed,
        return_candidates,
    }
}
