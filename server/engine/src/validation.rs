//! The one check of a scene request against a model: a [`SceneRequest`] becomes a
//! [`ValidScene`], which the loop and every backend take without checking again.

use crate::error::RequestError;
use crate::manifest::Manifest;
use crate::types::SceneRequest;

/// A [`SceneRequest`] whose shapes and ranges fit the model it was validated against
/// ([`validate`]). Only this module makes one, so holding one is the proof; it reads as the
/// request it wraps.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidScene(SceneRequest);

impl ValidScene {
    pub fn request(&self) -> &SceneRequest {
        &self.0
    }

    pub fn into_request(self) -> SceneRequest {
        self.0
    }
}

impl std::ops::Deref for ValidScene {
    type Target = SceneRequest;
    fn deref(&self) -> &SceneRequest {
        &self.0
    }
}

/// Checks one scene's shapes and ranges (`scene` is its index in the caller's batch, for the
/// error); the first problem is returned.
pub fn validate(m: &Manifest, scene: usize, r: SceneRequest) -> Result<ValidScene, RequestError> {
    let err = |field: &'static str, reason: String| RequestError {
        scene,
        field,
        reason,
    };
    let tensors: [(&'static str, &[f32], usize); 3] = [
        ("ego_status", &r.ego_status, m.d_ego),
        ("history", &r.history, m.n_history * 3),
        (
            "image_features",
            &r.image_features,
            m.n_image_tokens * m.d_image,
        ),
    ];
    for (field, data, len) in tensors {
        if data.len() != len {
            return Err(err(
                field,
                format!("has {} values, expected {len}", data.len()),
            ));
        }
        if !all_finite(data) {
            let i = data.iter().position(|v| !v.is_finite()).expect("one");
            return Err(err(field, format!("value {i} is not finite")));
        }
    }
    let w = &r.preference;
    if w.iter().any(|v| !v.is_finite() || *v < 0.0) {
        return Err(err("preference", "weights must be finite and >= 0".into()));
    }
    if w.iter().all(|v| *v == 0.0) {
        return Err(err("preference", "weights are all 0".into()));
    }
    if r.iterations == 0 || r.iterations > m.max_iterations {
        return Err(err(
            "iterations",
            format!("{} is outside 1..={}", r.iterations, m.max_iterations),
        ));
    }
    if r.guidance == 0 || r.guidance > m.n_candidates {
        return Err(err(
            "guidance",
            format!("{} is outside 1..={}", r.guidance, m.n_candidates),
        ));
    }
    Ok(ValidScene(r))
}

/// Whether every value is finite, in one pass the compiler vectorises (no early exit: the
/// features are up to 128 Ki values a scene and almost always all finite).
pub fn all_finite(v: &[f32]) -> bool {
    v.iter()
        .fold(0u32, |bad, x| bad | u32::from(!x.is_finite()))
        == 0
}

/// [`validate`] over a batch; the first invalid scene's error.
pub fn validate_all(
    m: &Manifest,
    requests: Vec<SceneRequest>,
) -> Result<Vec<ValidScene>, RequestError> {
    requests
        .into_iter()
        .enumerate()
        .map(|(i, r)| validate(m, i, r))
        .collect()
}
