//! Unit tests of the native request's validation (validate.rs) on the `tiny` model.
use evadrive_proto::planner as pb;
use evadrive_proto::wire;

use crate::test_model::{field_of, tiny};
use crate::validate::*;

/// A valid request for `tiny` (E 8, M_h 3, L 10, D_f 20).
fn request() -> pb::PlanRequest {
    let image: Vec<f32> = (0..200).map(|i| i as f32 / 7.0).collect();
    pb::PlanRequest {
        scene: Some(wire::scene(
            (0..8).map(|i| i as f32).collect(),
            vec![0.5; 9],
            10,
            20,
            &image,
        )),
        seed: 42,
        ..Default::default()
    }
}

#[test]
fn a_valid_request_takes_the_defaults() {
    let d = tiny();
    let s = plan_request(&d, &request()).unwrap();
    assert_eq!(s.ego_status, (0..8).map(|i| i as f32).collect::<Vec<_>>());
    assert_eq!(s.image_features[7], 1.0);
    assert_eq!(s.preference, preset(&d, "balanced").unwrap());
    assert_eq!((s.iterations, s.guidance, s.seed), (2, 4, 42));
}

#[test]
fn each_bad_field_is_named() {
    let d = tiny();
    type Mutation = Box<dyn Fn(&mut pb::PlanRequest)>;
    let cases: Vec<(&str, Mutation)> = vec![
        ("scene", Box::new(|r| r.scene = None)),
        (
            "scene.ego_status",
            Box::new(|r| {
                r.scene
                    .as_mut()
                    .unwrap()
                    .ego_status
                    .pop()
                    .map(|_| ())
                    .unwrap()
            }),
        ),
        (
            "scene.ego_status",
            Box::new(|r| r.scene.as_mut().unwrap().ego_status[3] = f32::NAN),
        ),
        (
            "scene.history",
            Box::new(|r| r.scene.as_mut().unwrap().history.push(0.0)),
        ),
        (
            "scene.history",
            Box::new(|r| r.scene.as_mut().unwrap().history[0] = f32::INFINITY),
        ),
        (
            "scene.image_features",
            Box::new(|r| r.scene.as_mut().unwrap().image_features = None),
        ),
        (
            "scene.image_features",
            Box::new(|r| {
                r.scene
                    .as_mut()
                    .unwrap()
                    .image_features
                    .as_mut()
                    .unwrap()
                    .tokens = 11
            }),
        ),
        (
            "scene.image_features.dtype",
            Box::new(|r| {
                r.scene
                    .as_mut()
                    .unwrap()
                    .image_features
                    .as_mut()
                    .unwrap()
                    .dtype = 99
            }),
        ),
        (
            "scene.image_features.data",
            Box::new(|r| {
                r.scene
                    .as_mut()
                    .unwrap()
                    .image_features
                    .as_mut()
                    .unwrap()
                    .data
                    .truncate(799)
            }),
        ),
        ("iterations", Box::new(|r| r.iterations = 5)),
        ("guidance", Box::new(|r| r.guidance = 17)),
        (
            "preference.weights",
            Box::new(|r| r.preference = Some(wire::weights([0.0; 5]))),
        ),
        (
            "preference.weights",
            Box::new(|r| r.preference = Some(wire::weights([1.0, -0.1, 0.0, 0.0, 0.0]))),
        ),
        (
            "preference.weights",
            Box::new(|r| r.preference = Some(wire::weights([1.0, f32::NAN, 0.0, 0.0, 0.0]))),
        ),
        (
            "preference.preset",
            Box::new(|r| {
                r.preference = Some(pb::Preference {
                    kind: Some(pb::preference::Kind::Preset(77)),
                })
            }),
        ),
    ];
    for (want, mutate) in cases {
        let mut r = request();
        mutate(&mut r);
        assert_eq!(field_of(plan_request(&d, &r).unwrap_err()), want);
    }
}

#[test]
fn weights_are_normalised_and_presets_looked_up() {
    let d = tiny();
    let mut r = request();
    r.preference = Some(wire::weights([2.0, 0.0, 2.0, 0.0, 4.0]));
    assert_eq!(
        plan_request(&d, &r).unwrap().preference,
        [0.25, 0.0, 0.25, 0.0, 0.5]
    );
    r.preference = Some(pb::Preference {
        kind: Some(pb::preference::Kind::Preset(pb::Preset::Aggressive as i32)),
    });
    assert_eq!(
        plan_request(&d, &r).unwrap().preference,
        preset(&d, "aggressive").unwrap()
    );
}

#[test]
fn iterations_and_guidance_bounds() {
    let d = tiny();
    assert_eq!(iterations(&d, "k", 0).unwrap(), d.default_iterations);
    assert_eq!(iterations(&d, "k", 4).unwrap(), 4);
    assert!(iterations(&d, "k", 5).is_err());
    assert_eq!(guidance(&d, "m", 0).unwrap(), d.default_guidance);
    assert_eq!(guidance(&d, "m", 16).unwrap(), 16);
    assert!(guidance(&d, "m", 17).is_err());
}

#[test]
fn f16_and_f32_bytes_decode_and_wrong_lengths_fail() {
    let h: Vec<u8> = [1.5f32, -2.0]
        .iter()
        .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
        .collect();
    assert_eq!(decode_floats("x", true, &h, 2).unwrap(), vec![1.5, -2.0]);
    assert_eq!(
        decode_floats("x", false, &3.0f32.to_le_bytes(), 1).unwrap(),
        vec![3.0]
    );
    assert!(decode_floats("x", false, &h, 2).is_err());
    let inf = half::f16::INFINITY.to_le_bytes();
    assert!(decode_floats("x", true, &inf, 1).is_err());
    // Across the 1024-value blocks and a partial last one: every finite f16 value, as the
    // scalar conversion gives it.
    let all: Vec<half::f16> = (0..=u16::MAX)
        .map(half::f16::from_bits)
        .filter(|h| h.is_finite())
        .collect();
    let bytes: Vec<u8> = all.iter().flat_map(|h| h.to_le_bytes()).collect();
    let got = decode_floats("x", true, &bytes, all.len()).unwrap();
    let want: Vec<f32> = all.iter().map(|h| h.to_f32()).collect();
    assert_eq!(
        got.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        want.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    );
}
