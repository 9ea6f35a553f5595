//! Turns wire requests into engine scenes, checking every field; errors name the field.
use evadrive_engine::{SceneRequest, ValidScene};
use evadrive_proto::planner as pb;
use evadrive_proto::wire;

use crate::errors::ServeError;
use crate::model::ServedModel;

pub fn finite(field: &str, v: &[f32]) -> Result<(), ServeError> {
    if evadrive_engine::validation::all_finite(v) {
        return Ok(());
    }
    let i = v
        .iter()
        .position(|x| !x.is_finite())
        .expect("a value is not finite");
    Err(ServeError::invalid(
        field,
        format!("element {i} is {}", v[i]),
    ))
}

fn exact_len(field: &str, v: &[f32], want: usize, shape: &str) -> Result<(), ServeError> {
    if v.len() != want {
        return Err(ServeError::invalid(
            field,
            format!("has {} values, the model needs {want} ({shape})", v.len()),
        ));
    }
    finite(field, v)
}

/// Preference weights: non-negative, finite, not all zero; normalised to sum 1.
pub fn preference(field: &str, w: [f32; 5]) -> Result<[f32; 5], ServeError> {
    finite(field, &w)?;
    if let Some(i) = w.iter().position(|&x| x < 0.0) {
        return Err(ServeError::invalid(
            field,
            format!("weight {i} is negative ({})", w[i]),
        ));
    }
    let sum: f32 = w.iter().sum();
    if sum <= 0.0 {
        return Err(ServeError::invalid(field, "all weights are zero"));
    }
    Ok(w.map(|x| x / sum))
}

pub fn preset(dims: &ServedModel, name: &str) -> Option<[f32; 5]> {
    dims.presets
        .iter()
        .find(|(n, _)| n == name)
        .map(|(_, w)| *w)
}

pub fn iterations(dims: &ServedModel, field: &str, k: u32) -> Result<usize, ServeError> {
    match k {
        0 => Ok(dims.default_iterations),
        k if k as usize <= dims.max_iterations => Ok(k as usize),
        k => Err(ServeError::invalid(
            field,
            format!("{k} is outside 1..={}", dims.max_iterations),
        )),
    }
}

pub fn guidance(dims: &ServedModel, field: &str, m: u32) -> Result<usize, ServeError> {
    match m {
        0 => Ok(dims.default_guidance),
        m if m as usize <= dims.n_candidates => Ok(m as usize),
        m => Err(ServeError::invalid(
            field,
            format!("{m} is outside 1..={}", dims.n_candidates),
        )),
    }
}

/// Decodes little-endian f32 or f16 bytes.
pub fn decode_floats(
    field: &str,
    dtype_f16: bool,
    data: &[u8],
    count: usize,
) -> Result<Vec<f32>, ServeError> {
    let width = if dtype_f16 { 2 } else { 4 };
    if data.len() != count * width {
        return Err(ServeError::invalid(
            field,
            format!(
                "has {} bytes, expected {} ({count} values of {width} bytes)",
                data.len(),
                count * width
            ),
        ));
    }
    // Written in place into one allocation (features are up to 0.5 MiB a scene).
    let mut v = vec![0.0f32; count];
    if dtype_f16 {
        // Blocks through half's slice conversion (F16C where the CPU has it, detected at run
        // time): one value at a time is ten times slower than the f32 path.
        use half::slice::HalfFloatSliceExt;
        let mut block = [half::f16::ZERO; 1024];
        for (out, bytes) in v.chunks_mut(1024).zip(data.chunks(2048)) {
            let halves = &mut block[..out.len()];
            for (h, b) in halves.iter_mut().zip(bytes.chunks_exact(2)) {
                *h = half::f16::from_le_bytes([b[0], b[1]]);
            }
            halves.convert_to_f32_slice(out);
        }
    } else {
        for (x, b) in v.iter_mut().zip(data.chunks_exact(4)) {
            *x = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
    }
    finite(field, &v)?;
    Ok(v)
}

/// The native API's request.
pub fn plan_request(dims: &ServedModel, r: &pb::PlanRequest) -> Result<ValidScene, ServeError> {
    let scene = r
        .scene
        .as_ref()
        .ok_or_else(|| ServeError::invalid("scene", "missing"))?;
    exact_len(
        "scene.ego_status",
        &scene.ego_status,
        dims.d_ego,
        &format!("[{}]", dims.d_ego),
    )?;
    exact_len(
        "scene.history",
        &scene.history,
        dims.n_history * 3,
        &format!("[{}, 3] row-major", dims.n_history),
    )?;
    let img = scene
        .image_features
        .as_ref()
        .ok_or_else(|| ServeError::invalid("scene.image_features", "missing"))?;
    if img.tokens as usize != dims.n_image_tokens || img.channels as usize != dims.d_image {
        return Err(ServeError::invalid(
            "scene.image_features",
            format!(
                "shape [{}, {}], the model needs [{}, {}]",
                img.tokens, img.channels, dims.n_image_tokens, dims.d_image
            ),
        ));
    }
    let f16 = match pb::Dtype::try_from(img.dtype) {
        Ok(pb::Dtype::F32) => false,
        Ok(pb::Dtype::F16) => true,
        _ => {
            return Err(ServeError::invalid(
                "scene.image_features.dtype",
                format!("{} is not DTYPE_F32 or DTYPE_F16", img.dtype),
            ))
        }
    };
    let image_features = decode_floats(
        "scene.image_features.data",
        f16,
        &img.data,
        dims.n_image_tokens * dims.d_image,
    )?;
    let preference = match r.preference.as_ref().and_then(|p| p.kind.as_ref()) {
        None => preset(dims, "balanced").unwrap_or([0.2; 5]),
        Some(pb::preference::Kind::Preset(p)) => {
            let name = match pb::Preset::try_from(*p).ok().and_then(wire::preset_name) {
                Some(name) => name,
                None => {
                    return Err(ServeError::invalid(
                        "preference.preset",
                        format!("unknown preset {p}"),
                    ))
                }
            };
            preset(dims, name).ok_or_else(|| {
                ServeError::invalid(
                    "preference.preset",
                    format!("the model has no preset {name}"),
                )
            })?
        }
        Some(pb::preference::Kind::Weights(w)) => {
            preference("preference.weights", [w.nc, w.dac, w.ep, w.ttc, w.c])?
        }
    };
    checked(
        dims,
        SceneRequest {
            ego_status: scene.ego_status.clone(),
            history: scene.history.clone(),
            image_features,
            preference,
            iterations: iterations(dims, "iterations", r.iterations)?,
            guidance: guidance(dims, "guidance", r.guidance)?,
            seed: r.seed,
        },
    )
}

/// The engine's check of a decoded scene against the model ([`evadrive_engine::validation`]):
/// the one place a [`ValidScene`] is made on the request path. The wire checks above come
/// first and name the wire's fields, so this refuses nothing they let through; its error
/// names the engine's field.
pub fn checked(dims: &ServedModel, scene: SceneRequest) -> Result<ValidScene, ServeError> {
    evadrive_engine::validation::validate(&dims.manifest, 0, scene)
        .map_err(|e| ServeError::invalid(e.field, e.reason))
}
