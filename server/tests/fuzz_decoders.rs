//! Property-based fuzz of every decoder a caller or a model folder reaches: random bytes and
//! random shapes into the native request decoding and validation, the KServe request parser
//! (gRPC and HTTP/JSON, which must agree), and the model loader. Each must answer with an
//! error (or a valid scene), never panic.
//! Bounded: PROPTEST_CASES (default 256 per property) keeps it to seconds in CI.
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use evadrive_server::config::{BackendChoice, PrecisionChoice};
use evadrive_server::model::{RequestLimits, ServedModel};
use evadrive_server::proto::kserve as kv;
use evadrive_server::proto::planner as pb;
use evadrive_server::{engine_adapter, kserve, kserve_http, validate};
use proptest::prelude::*;
use prost::Message;

fn tiny() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny")
}

fn dims() -> &'static ServedModel {
    static DIMS: OnceLock<ServedModel> = OnceLock::new();
    DIMS.get_or_init(|| {
        let (engine, _, _) = engine_adapter::load(
            Some(&tiny()),
            BackendChoice::Cpu,
            false,
            PrecisionChoice::F32,
        )
        .expect("tiny");
        let limits = RequestLimits {
            max_batch: 8,
            max_queue: 64,
            max_message_bytes: 1 << 20,
            max_kserve_message_bytes: 1 << 20,
            max_stream_inflight: 8,
        };
        engine_adapter::dims(&engine, limits)
    })
}

fn floats(max: usize) -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(
        prop_oneof![
            any::<f32>(),
            -100.0f32..100.0,
            Just(f32::NAN),
            Just(f32::INFINITY)
        ],
        0..max,
    )
}

prop_compose! {
    /// A PlanRequest with random sizes around the model's, random dtypes and random weights.
    fn plan_request()(
        ego in floats(12), history in floats(16), tokens in 0u32..14, channels in 0u32..24,
        dtype in -1i32..4, data in prop::collection::vec(any::<u8>(), 0..1200),
        weights in prop::collection::vec(prop_oneof![any::<f32>(), 0.0f32..1.0], 5),
        preset in -1i32..6, use_preset in any::<bool>(), iterations in 0u32..8, guidance in 0u32..40,
        seed in any::<u64>(), id in ".{0,300}",
    ) -> pb::PlanRequest {
        let kind = if use_preset {
            pb::preference::Kind::Preset(preset)
        } else {
            pb::preference::Kind::Weights(pb::Weights {
                nc: weights[0], dac: weights[1], ep: weights[2], ttc: weights[3], c: weights[4],
            })
        };
        pb::PlanRequest {
            request_id: id,
            scene: Some(pb::Scene {
                ego_status: ego,
                history,
                image_features: Some(pb::ImageFeatures { tokens, channels, dtype, data: data.into() }),
            }),
            preference: Some(pb::Preference { kind: Some(kind) }),
            iterations,
            guidance,
            seed,
            ..Default::default()
        }
    }
}

fn tensor() -> impl Strategy<Value = (kv::model_infer_request::InferInputTensor, Vec<u8>)> {
    let names = prop_oneof![
        Just("ego_status".to_string()),
        Just("history".to_string()),
        Just("image_features".to_string()),
        Just("preference".to_string()),
        Just("iterations".to_string()),
        Just("guidance".to_string()),
        Just("seed".to_string()),
        ".{0,20}",
    ];
    let types = prop_oneof![
        Just("FP32"),
        Just("FP16"),
        Just("INT32"),
        Just("INT64"),
        Just("UINT64"),
        Just("BYTES"),
        Just("FP64"),
    ];
    (
        names,
        types,
        prop::collection::vec(prop_oneof![-3i64..12, any::<i64>()], 0..5),
        prop::collection::vec(any::<u8>(), 0..900),
    )
        .prop_map(|(name, dt, shape, raw)| {
            let t = kv::model_infer_request::InferInputTensor {
                name,
                datatype: dt.to_string(),
                shape,
                ..Default::default()
            };
            (t, raw)
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(
        std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(256)))]

    #[test]
    fn native_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2000)) {
        if let Ok(req) = pb::PlanRequest::decode(bytes.as_slice()) {
            let _ = validate::plan_request(dims(), &req);
        }
    }

    #[test]
    fn native_shapes_get_a_scene_or_an_error(req in plan_request()) {
        let bytes = req.encode_to_vec();
        let back = pb::PlanRequest::decode(bytes.as_slice()).expect("round trip");
        if let Ok(scene) = validate::plan_request(dims(), &back) {
            // what validation lets through is what the engine can plan
            prop_assert_eq!(scene.image_features.len(), dims().n_image_tokens * dims().d_image);
            prop_assert!(scene.image_features.iter().all(|x| x.is_finite()));
            prop_assert!(scene.preference.iter().all(|w| w.is_finite() && *w >= 0.0));
            prop_assert!(scene.preference.iter().any(|w| *w > 0.0));
        }
    }

    #[test]
    fn kserve_requests_never_panic(
        tensors in prop::collection::vec(tensor(), 0..9), raw in any::<bool>(),
        model in prop_oneof![Just(String::new()), Just("evadrive".to_string()), ".{0,8}"],
    ) {
        let (inputs, contents): (Vec<_>, Vec<_>) = tensors.into_iter().unzip();
        let req = kv::ModelInferRequest {
            model_name: model,
            inputs,
            raw_input_contents: if raw { contents.into_iter().map(Into::into).collect() } else { Vec::new() },
            ..Default::default()
        };
        let _ = kserve::scenes(dims(), &req);
        if let Ok(back) = kv::ModelInferRequest::decode(req.encode_to_vec().as_slice()) {
            let _ = kserve::scenes(dims(), &back);
        }
    }

    #[test]
    fn kserve_http_bodies_never_panic(
        body in prop::collection::vec(any::<u8>(), 0..2000), header in prop::option::of(0usize..2100),
    ) {
        let mut headers = axum::http::HeaderMap::new();
        if let Some(n) = header {
            headers.insert(kserve_http::INFER_HEADER, n.into());
        }
        let _ = kserve_http::scenes(dims(), &headers, &body);
    }

    /// The same tensors as gRPC `raw_input_contents` and as HTTP binary tensor data (or, for
    /// FP32, JSON numbers) decode to the same scenes, or to the same error.
    #[test]
    fn kserve_http_agrees_with_grpc(
        tensors in prop::collection::vec(tensor(), 0..9), json in prop::collection::vec(any::<bool>(), 9),
    ) {
        let (inputs, contents): (Vec<_>, Vec<_>) = tensors.into_iter().unzip();
        let req = kv::ModelInferRequest {
            model_name: "evadrive".into(),
            inputs,
            raw_input_contents: contents.into_iter().map(Into::into).collect(),
            ..Default::default()
        };
        let mut header = Vec::new();
        let mut binary = Vec::new();
        for (i, (t, raw)) in req.inputs.iter().zip(&req.raw_input_contents).enumerate() {
            let mut v = serde_json::json!({"name": t.name, "datatype": t.datatype, "shape": t.shape});
            // Whole finite f32s as JSON numbers read back bit for bit; the rest as binary.
            let floats: Vec<f32> = raw.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
            if json[i] && t.datatype == "FP32" && raw.len() % 4 == 0 && floats.iter().all(|x| x.is_finite()) {
                v["data"] = serde_json::json!(floats.iter().map(|&x| f64::from(x)).collect::<Vec<_>>());
            } else {
                v["parameters"] = serde_json::json!({"binary_data_size": raw.len()});
                binary.extend_from_slice(raw);
            }
            header.push(v);
        }
        let mut body = serde_json::json!({"inputs": header}).to_string().into_bytes();
        let mut headers = axum::http::HeaderMap::new();
        headers.insert(kserve_http::INFER_HEADER, body.len().into());
        body.extend_from_slice(&binary);
        let grpc = kserve::scenes(dims(), &req).map_err(|e| e.to_string());
        let http = kserve_http::scenes(dims(), &headers, &body).map_err(|e| e.to_string());
        if binary.len() == req.raw_input_contents.iter().map(|c| c.len()).sum::<usize>() {
            prop_assert_eq!(grpc, http);
        } else {
            // Typed data is refused in other words than raw bytes; what passes is the same.
            prop_assert_eq!(grpc.ok(), http.ok());
        }
    }

    #[test]
    fn model_loader_never_panics(
        edits in prop::collection::vec((0usize..40, prop_oneof![
            Just("0".to_string()), Just("-1".to_string()), Just("1e30".to_string()),
            Just("18446744073709551615".to_string()), Just("\"x\"".to_string()), Just("null".to_string()),
            (1u64..100_000).prop_map(|v| v.to_string())]), 0..4),
        cut in prop_oneof![Just(usize::MAX), 0usize..4000],
        flip in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..4),
    ) {
        let folder = tiny();
        let manifest = std::fs::read_to_string(folder.join("manifest.json")).unwrap();
        let mut actor = std::fs::read(folder.join("actor.safetensors")).unwrap();
        let critic = std::fs::read(folder.join("critic.safetensors")).unwrap();
        // replace some numeric manifest values
        let mut m: serde_json::Value = serde_json::from_str(&manifest).unwrap();
        let keys: Vec<String> = m.as_object().unwrap().keys().cloned().collect();
        for (k, v) in &edits {
            let key = &keys[k % keys.len()];
            m[key] = serde_json::from_str(v).unwrap_or(serde_json::Value::Null);
        }
        actor.truncate(cut.min(actor.len()));
        for (i, b) in &flip {
            if !actor.is_empty() {
                let at = i.index(actor.len().min(4096));
                actor[at] ^= *b;
            }
        }
        let text = serde_json::to_vec(&m).unwrap();
        let _ = evadrive_engine::Model::from_bytes(&folder, &text, &actor, &critic);
        let _ = evadrive_engine::Model::from_bytes(&folder, &text[..text.len() / 2], &actor, &critic);
    }
}
