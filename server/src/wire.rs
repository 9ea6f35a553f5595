//! Native-API messages built from plain arrays: one place for the clients, the recorder, the
//! benchmarks and the tests.
use crate::proto::planner as pb;
use evadrive_engine::SceneRequest;

/// Little-endian f32 bytes, the wire form of image features.
pub fn f32_le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A scene with its `[tokens, channels]` image features sent as f32.
pub fn scene(
    ego_status: Vec<f32>,
    history: Vec<f32>,
    tokens: usize,
    channels: usize,
    image: &[f32],
) -> pb::Scene {
    pb::Scene {
        ego_status,
        history,
        image_features: Some(pb::ImageFeatures {
            tokens: tokens as u32,
            channels: channels as u32,
            dtype: pb::Dtype::F32 as i32,
            data: f32_le_bytes(image),
        }),
    }
}

pub fn weights(w: [f32; 5]) -> pb::Preference {
    pb::Preference {
        kind: Some(pb::preference::Kind::Weights(pb::Weights {
            nc: w[0],
            dac: w[1],
            ep: w[2],
            ttc: w[3],
            c: w[4],
        })),
    }
}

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
