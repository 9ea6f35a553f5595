//! The one place the server touches the engine crate: loading, sizes, and batch planning.
use std::path::Path;

use evadrive_engine::{
    BackendKind, DeviceFault, Engine, Model, Precision, SceneRequest, ValidScene,
};

use crate::config::{BackendChoice, PrecisionChoice};
use crate::errors::ServeError;
use crate::model::{RequestLimits, ServedModel};
use evadrive_engine::SceneResult;

/// Loads `folder`, or the embedded default model when there is none; returns the engine, the
/// backend's name and the adapter it runs on. `--backend wgpu` takes a software adapter only
/// with `allow_software`.
pub fn load(
    folder: Option<&Path>,
    choice: BackendChoice,
    allow_software: bool,
    precision: PrecisionChoice,
) -> anyhow::Result<(Engine, String, String)> {
    let precision = match precision {
        PrecisionChoice::F32 => Precision::F32,
        PrecisionChoice::Bf16 => Precision::Bf16,
    };
    let kind = match choice {
        BackendChoice::Auto => BackendKind::Auto,
        BackendChoice::Cpu => BackendKind::Cpu,
        BackendChoice::Wgpu if allow_software => BackendKind::WgpuSoftware,
        BackendChoice::Wgpu => BackendKind::Wgpu,
    };
    let model = match folder {
        Some(f) => Model::load(f),
        None => {
            use crate::model::embedded as e;
            let label = Path::new("<embedded>").join(e::NAME);
            Model::from_bytes(&label, e::MANIFEST, e::ACTOR, e::CRITIC)
        }
    }
    .map_err(|e| anyhow::anyhow!("loading the model: {e}"))?;
    let engine = Engine::from_model_with(&model, kind, precision)
        .map_err(|e| anyhow::anyhow!("--backend {choice:?} --precision {precision:?}: {e}"))?;
    let name = engine.backend_name().to_string();
    let adapter = engine.adapter();
    Ok((engine, name, adapter))
}

pub fn dims(engine: &Engine, limits: RequestLimits) -> ServedModel {
    let m = engine.manifest();
    ServedModel {
        presets: m
            .presets
            .iter()
            .map(|(k, w)| (k.clone(), w.map(|x| x as f32)))
            .collect(),
        manifest: m.clone(),
        generation: 0,
        limits,
    }
}

/// Plans a batch of scenes validated at admission (`validate.rs`, `kserve/decode.rs`): the
/// engine checks nothing again.
///
/// A device fault is `Err`: fatal for the engine (every later batch would fail the same way),
/// so the runner fails the replica (see `queue`).
pub fn plan(
    engine: &Engine,
    scenes: Vec<ValidScene>,
) -> Result<Vec<Result<SceneResult, ServeError>>, DeviceFault> {
    Ok(engine.plan(&scenes)?.into_iter().map(Ok).collect())
}

/// A realistic scene for the warm-up batch: moving forward at 8 m/s, non-negative features.
pub fn warmup_scene(d: &ServedModel, seed: u64) -> ValidScene {
    let mut ego = vec![0.0; d.d_ego];
    ego[1] = 1.0;
    ego[4] = 8.0;
    let history = (0..d.n_history)
        .flat_map(|i| [8.0 * 0.5 * (i as f32 + 1.0 - d.n_history as f32), 0.0, 0.0])
        .collect();
    let image_features = (0..d.n_image_tokens * d.d_image)
        .map(|i| ((i * 7919) % 13) as f32 / 13.0)
        .collect();
    let scene = SceneRequest {
        ego_status: ego,
        history,
        image_features,
        preference: [0.2; 5],
        iterations: d.max_iterations,
        guidance: d.default_guidance,
        seed,
    };
    crate::validate::checked(d, scene).expect("the warm-up scene fits the model")
}
