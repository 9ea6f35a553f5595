//! The request path's steps outside the engine, timed in process, and the f16 wire form.
use std::time::Instant;

use evadrive_engine::{Engine, ValidScene};
use evadrive_server::proto::planner as pb;

use crate::median;

/// Median microseconds of `f` over `reps` calls (after one warm-up).
fn micros(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e6
            })
            .collect(),
    )
}

/// The request path's work outside the engine, in process (median microseconds): what the
/// client and the server each do to one request and its answer.
pub fn split(
    engine: &Engine,
    one: &ValidScene,
    resp: &pb::PlanResponse,
    f16: bool,
) -> Vec<(&'static str, f64)> {
    use prost::Message;
    use std::hint::black_box;
    let m = engine.manifest();
    let limits = evadrive_server::model::RequestLimits {
        max_batch: 32,
        max_queue: 256,
        max_message_bytes: 64 << 20,
        max_kserve_message_bytes: 64 << 20,
        max_stream_inflight: 8,
    };
    let served = evadrive_server::engine_adapter::dims(engine, limits);
    let build = || {
        let mut r = evadrive_server::wire::plan_request(
            one,
            m.n_image_tokens,
            m.d_image,
            String::new(),
            false,
        );
        if f16 {
            as_f16(&mut r);
        }
        r
    };
    let req = build();
    let wire = prost::bytes::Bytes::from(req.encode_to_vec());
    let resp_bytes = resp.encode_to_vec();
    let reps = 200;
    vec![
        (
            "client: build + encode the request",
            micros(reps, || {
                black_box(build().encode_to_vec());
            }),
        ),
        (
            // From `Bytes`, as tonic hands it over: the features stay a slice of it.
            "server: decode the request (prost)",
            micros(reps, || {
                black_box(pb::PlanRequest::decode(black_box(wire.clone())).unwrap());
            }),
        ),
        (
            "server: validate (features decoded, checked, ValidScene)",
            micros(reps, || {
                black_box(
                    evadrive_server::validate::plan_request(&served, black_box(&req)).unwrap(),
                );
            }),
        ),
        (
            "server: encode the answer (prost)",
            micros(reps, || {
                black_box(resp.encode_to_vec());
            }),
        ),
        (
            "client: decode the answer",
            micros(reps, || {
                black_box(pb::PlanResponse::decode(black_box(&resp_bytes[..])).unwrap());
            }),
        ),
    ]
}

/// The request's image features sent as f16 (half the bytes; the scene's values are exact in
/// f16, so the server plans what the engine alone plans).
pub fn as_f16(req: &mut pb::PlanRequest) {
    let img = req
        .scene
        .as_mut()
        .and_then(|s| s.image_features.as_mut())
        .expect("a scene with image features");
    use half::slice::HalfFloatSliceExt;
    let floats: Vec<f32> = img
        .data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let mut halves = vec![half::f16::ZERO; floats.len()];
    halves.convert_from_f32_slice(&floats);
    img.data = halves
        .iter()
        .flat_map(|h| h.to_le_bytes())
        .collect::<Vec<u8>>()
        .into();
    img.dtype = pb::Dtype::F16 as i32;
}
