//! The three GEMM tile kernels (128 x 8, 64 x 64 and 128 x 128) give the same bits end to end:
//! the tiny configuration's whole device loop with every GEMM forced to one tile, then each
//! other, and as the loop chooses them (narrow heads on the 8-wide tile), with
//! every prologue and epilogue the loop uses (layer norms, write-through, the pose head's Z,
//! anchor init's folded first layer, the max-pool, the decode, the FFN's split-K slices); and
//! the vec4 loads of A and B give the bits of scalar loads; then the same for gathered (the
//! gather critic's per-pose products on strided rows, the accumulating critic products). Its
//! own test binary: the tile and load overrides are process-wide.
#![cfg(feature = "wgpu")]

mod common;

use evadrive_engine::backend::wgpu::context::AdapterPolicy;
use evadrive_engine::backend::wgpu::ops::{force_gemm_tile, force_scalar_loads};
use evadrive_engine::backend::wgpu::{PlanOptions, WgpuBackend};
use evadrive_engine::loop_params::LoopParams;
use evadrive_engine::{Model, SceneRequest};

#[test]
fn tile_kernels_agree_end_to_end() {
    if common::wgpu_engine("tiny").is_none() {
        return;
    }
    for config in ["tiny", "gathered"] {
        tiles_agree(config);
    }
}

fn tiles_agree(config: &str) {
    let model = Model::load(common::model_dir(config)).unwrap();
    let m = model.manifest.clone();
    let params = LoopParams::new(&model);
    let reqs: Vec<SceneRequest> = [(4, 3), (2, 16), (1, 1), (3, 8)]
        .iter()
        .enumerate()
        .map(|(i, &(k, g))| common::synthetic_request(&m, 90 + i as u64, k, g))
        .collect();
    let reqs = evadrive_engine::validation::validate_all(&m, reqs).unwrap();
    let plan = |tile| {
        force_gemm_tile(tile);
        // A fresh backend: recordings are cached with their tiles.
        let gpu = WgpuBackend::new(&model, AdapterPolicy::Any).unwrap();
        let out = gpu
            .plan_with_stats(&params, &reqs, PlanOptions::default())
            .0;
        force_gemm_tile(None);
        out.unwrap()
    };
    let small = plan(Some(64));
    let large = plan(Some(128));
    let narrow = plan(Some(8));
    let chosen = plan(None);
    assert!(
        small == large,
        "{config}: 64 vs 128 tile kernels differ end to end"
    );
    assert!(
        narrow == small,
        "{config}: 8 vs 64 tile kernels differ end to end"
    );
    assert!(
        chosen == small,
        "{config}: the chosen tiles vs the 64 tile differ end to end"
    );
    force_scalar_loads(true);
    let scalar = plan(None);
    force_scalar_loads(false);
    assert!(
        scalar == chosen,
        "{config}: scalar vs vec4 loads differ end to end"
    );
}
