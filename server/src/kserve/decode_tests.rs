//! Unit tests of KServe decoding (decode.rs): every input's name, datatype, shape and values,
//! from raw bytes and from typed contents, on the `tiny` model (E 8, M_h 3, L 10, D_f 20).
use evadrive_proto::kserve as kv;
use kv::model_infer_request::{InferInputTensor, InferRequestedOutputTensor};

use super::decode::{check_request_names, scenes, InferRequest};
use crate::errors::ServeError;
use crate::test_model::{field_of, tiny};

fn f32_bytes(v: impl IntoIterator<Item = f32>) -> Vec<u8> {
    v.into_iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn tensor(name: &str, datatype: &str, shape: &[i64]) -> InferInputTensor {
    InferInputTensor {
        name: name.into(),
        datatype: datatype.into(),
        shape: shape.to_vec(),
        ..Default::default()
    }
}

/// A valid raw request of `b` scenes: scene i's features are i + their index / 1000.
fn raw_request(b: usize) -> kv::ModelInferRequest {
    let val = |i: usize, n: usize| (0..n).map(move |j| i as f32 + j as f32 / 1000.0);
    let bi = b as i64;
    kv::ModelInferRequest {
        inputs: vec![
            tensor("ego_status", "FP32", &[bi, 8]),
            tensor("history", "FP32", &[bi, 3, 3]),
            tensor("image_features", "FP32", &[bi, 10, 20]),
            tensor("iterations", "INT32", &[bi]),
            tensor("seed", "UINT64", &[bi]),
        ],
        raw_input_contents: vec![
            f32_bytes((0..b).flat_map(|i| val(i, 8))),
            f32_bytes((0..b).flat_map(|i| val(i, 9))),
            f32_bytes((0..b).flat_map(|i| val(i, 200))),
            (0..b)
                .flat_map(|i| (1 + i as i32 % 4).to_le_bytes())
                .collect(),
            (0..b)
                .flat_map(|i| (100 + i as u64).to_le_bytes())
                .collect(),
        ]
        .into_iter()
        .map(Into::into)
        .collect(),
        ..Default::default()
    }
}

#[test]
fn a_raw_batch_splits_into_scenes() {
    let d = tiny();
    let s = scenes(&d, &raw_request(3)).unwrap();
    assert_eq!(s.len(), 3);
    assert_eq!(s[2].ego_status[1], 2.001);
    assert_eq!(s[1].history.len(), 9);
    assert_eq!(s[2].image_features[199], 2.199);
    assert_eq!(
        s.iter().map(|x| x.iterations).collect::<Vec<_>>(),
        [1, 2, 3]
    );
    assert_eq!(s[2].seed, 102);
    // Absent inputs take the model's defaults.
    assert_eq!(s[0].guidance, d.default_guidance);
    assert_eq!(
        s[0].preference,
        crate::validate::preset(&d, "balanced").unwrap()
    );
}

#[test]
fn typed_contents_decode_as_raw_bytes_do() {
    let d = tiny();
    let raw = raw_request(2);
    let mut typed = raw.clone();
    typed.raw_input_contents.clear();
    for (t, bytes) in typed.inputs.iter_mut().zip(&raw.raw_input_contents) {
        let mut c = kv::InferTensorContents::default();
        match t.datatype.as_str() {
            "FP32" => {
                c.fp32_contents = bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                    .collect()
            }
            "INT32" => {
                c.int_contents = bytes
                    .chunks_exact(4)
                    .map(|b| i32::from_le_bytes(b.try_into().unwrap()))
                    .collect()
            }
            "UINT64" => {
                c.uint64_contents = bytes
                    .chunks_exact(8)
                    .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
                    .collect()
            }
            other => panic!("{other}"),
        }
        t.contents = Some(c);
    }
    assert_eq!(scenes(&d, &typed).unwrap(), scenes(&d, &raw).unwrap());
}

#[test]
fn fp16_image_features_are_widened() {
    let d = tiny();
    let mut r = raw_request(1);
    r.inputs[2].datatype = "FP16".into();
    r.raw_input_contents[2] = (0..200)
        .flat_map(|j| half::f16::from_f32(j as f32 / 8.0).to_le_bytes())
        .collect();
    let s = scenes(&d, &r).unwrap();
    assert_eq!(s[0].image_features[9], 9.0 / 8.0);
}

#[test]
fn each_bad_input_is_named() {
    let d = tiny();
    type Mutation = Box<dyn Fn(&mut kv::ModelInferRequest)>;
    let cases: Vec<(&str, Mutation)> = vec![
        (
            "inputs[bogus]",
            Box::new(|r| r.inputs[3].name = "bogus".into()),
        ),
        (
            "inputs[history]",
            Box::new(|r| r.inputs[0].name = "history".into()),
        ),
        (
            "inputs",
            Box::new(|r| {
                r.inputs.remove(1);
                r.raw_input_contents.remove(1);
            }),
        ),
        (
            "inputs[ego_status]",
            Box::new(|r| r.inputs[0].shape = vec![0, 8]),
        ),
        (
            "inputs[history]",
            Box::new(|r| r.inputs[1].shape = vec![2, 9]),
        ),
        (
            "inputs[image_features]",
            Box::new(|r| r.inputs[2].datatype = "FP64".into()),
        ),
        (
            "inputs[image_features]",
            Box::new(|r| {
                let c = &mut r.raw_input_contents[2];
                c.truncate(c.len() - 1);
            }),
        ),
        (
            "inputs[ego_status]",
            Box::new(|r| patch(&mut r.raw_input_contents[0], 0, &f32::NAN.to_le_bytes())),
        ),
        (
            "inputs[iterations]",
            Box::new(|r| r.inputs[3].datatype = "FP32".into()),
        ),
        (
            "inputs[iterations][1]",
            Box::new(|r| patch(&mut r.raw_input_contents[3], 4, &9i32.to_le_bytes())),
        ),
        (
            "inputs[iterations]",
            Box::new(|r| patch(&mut r.raw_input_contents[3], 0, &(-1i32).to_le_bytes())),
        ),
        ("inputs[seed]", Box::new(|r| r.inputs[4].shape = vec![3])),
        (
            "inputs[seed]",
            Box::new(|r| r.inputs[4].datatype = "INT64".into()),
        ),
        (
            "raw_input_contents",
            Box::new(|r| {
                r.raw_input_contents.pop();
            }),
        ),
    ];
    for (want, mutate) in cases {
        let mut r = raw_request(2);
        mutate(&mut r);
        assert_eq!(field_of(scenes(&d, &r).unwrap_err()), want, "case {want}");
    }
}

#[test]
fn a_bad_preference_names_its_scene() {
    let d = tiny();
    let mut r = raw_request(2);
    r.inputs.push(tensor("preference", "FP32", &[2, 5]));
    r.raw_input_contents
        .push(f32_bytes([0.2, 0.2, 0.2, 0.2, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0]).into());
    assert_eq!(
        field_of(scenes(&d, &r).unwrap_err()),
        "inputs[preference][1]"
    );
}

#[test]
fn batches_beyond_the_limit_and_other_models_are_refused() {
    let d = tiny();
    let big = raw_request(d.limits.max_batch * 4 + 1);
    assert_eq!(field_of(scenes(&d, &big).unwrap_err()), "inputs");
    let mut other = raw_request(1);
    other.model_name = "resnet".into();
    assert!(matches!(
        scenes(&d, &other),
        Err(ServeError::UnknownModel(_))
    ));
}

#[test]
fn requested_outputs_must_be_known_and_distinct() {
    let out = |names: &[&str]| kv::ModelInferRequest {
        outputs: names
            .iter()
            .map(|n| InferRequestedOutputTensor {
                name: n.to_string(),
                ..Default::default()
            })
            .collect(),
        ..Default::default()
    };
    let check =
        |r: &kv::ModelInferRequest| check_request_names(&InferRequest::from_grpc(r).unwrap());
    assert!(check(&out(&["trajectory", "rewards"])).is_ok());
    assert_eq!(
        field_of(check(&out(&["nope"])).unwrap_err()),
        "outputs[nope]"
    );
    assert_eq!(
        field_of(check(&out(&["trajectory", "trajectory"])).unwrap_err()),
        "outputs[trajectory]"
    );
    let mut long = out(&[]);
    long.id = "x".repeat(10_000);
    assert_eq!(field_of(check(&long).unwrap_err()), "id");
}

/// `c` with `with` written at byte `at` (raw contents are immutable `Bytes` on the wire type).
fn patch(c: &mut prost::bytes::Bytes, at: usize, with: &[u8]) {
    let mut v = c.to_vec();
    v[at..at + with.len()].copy_from_slice(with);
    *c = v.into();
}
