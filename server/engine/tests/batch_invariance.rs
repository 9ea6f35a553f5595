//! Batch invariance, written once and run on every backend: a scene's answer is bit-identical
//! alone and inside a batch of 17 scenes with mixed K and M (other seeds and preferences, a twin
//! with another seed), and every scene gets its own K rounds, M draws and E' elites. Then what
//! is particular to a backend: the CPU's answer does not depend on the thread count; wgpu's
//! does not depend on how the batch is split into buffer sets, and its device loop agrees with
//! the host loop over the same kernels (crowding aside: float32 on the device, float64 on the
//! host), in the elitist loop and in the paper loop.

mod common;

use evadrive_engine::{BackendKind, Engine, Manifest, SceneRequest, SceneResult};

fn batch(m: &Manifest) -> (SceneRequest, Vec<SceneRequest>) {
    let target = common::synthetic_request(m, 7, 3, m.default_guidance);
    let mut batch: Vec<SceneRequest> = (0..17u64)
        .map(|i| {
            let k = 1 + (i as usize * 5) % m.max_iterations;
            let g = 1 + (i as usize * 11) % m.n_candidates;
            common::synthetic_request(m, 100 + i, k, g)
        })
        .collect();
    batch[6] = target.clone();
    // The same scene inputs with another seed: must not leak into the target either.
    let mut twin = target.clone();
    twin.seed ^= 1;
    batch[11] = twin;
    (target, batch)
}

/// The property on one engine; returns the batch and its answers for the backend's own checks.
fn invariance(engine: &Engine, config: &str) -> (Vec<SceneRequest>, Vec<SceneResult>) {
    let m = engine.manifest().clone();
    let (target, batch) = batch(&m);
    let alone = engine.plan_requests(std::slice::from_ref(&target)).unwrap();
    let mixed = engine.plan_requests(&batch).unwrap();
    assert_eq!(alone[0], mixed[6], "{config}: alone vs. in a batch of 17");
    assert_eq!(alone[0].rounds.len(), 3);
    for (r, res) in batch.iter().zip(&mixed) {
        assert_eq!(res.rounds.len(), r.iterations, "{config}: per-scene K");
        for (t, round) in res.rounds.iter().enumerate() {
            let last = t + 1 == r.iterations;
            let want = if last { 0 } else { r.guidance };
            assert_eq!(round.guidance.len(), want, "{config}: per-scene M");
            let want = if last {
                0
            } else {
                m.n_elite.min(round.front.len())
            };
            assert_eq!(round.elites.len(), want, "{config}: E'");
        }
    }
    (batch, mixed)
}

fn cpu(config: &str) {
    let engine = Engine::load(common::model_dir(config), BackendKind::Cpu).unwrap();
    let (batch, mixed) = invariance(&engine, config);
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| engine.plan_requests(&batch).unwrap());
    assert_eq!(one_thread, mixed, "{config}: 1 thread vs. the global pool");
}

#[test]
fn tiny_cpu() {
    cpu("tiny");
}

#[test]
fn paper_cpu() {
    cpu("paper");
}

#[test]
fn stepped_cpu() {
    cpu("stepped");
}

/// Format 4's gather critic (README §5b): each scene's raster stays its own.
#[test]
fn gathered_cpu() {
    cpu("gathered");
}

#[cfg(feature = "wgpu")]
mod wgpu {
    use super::*;
    use evadrive_engine::backend::wgpu::{context::AdapterPolicy, WgpuBackend};
    use evadrive_engine::Model;

    fn same_but_crowding(a: &SceneResult, b: &SceneResult, ctx: &str) {
        assert_eq!(a.final_index, b.final_index, "{ctx}: final index");
        assert_eq!(a.trajectory, b.trajectory, "{ctx}: trajectory");
        assert_eq!(a.rounds.len(), b.rounds.len(), "{ctx}: rounds");
        for (t, (x, y)) in a.rounds.iter().zip(&b.rounds).enumerate() {
            assert_eq!(x.anchors, y.anchors, "{ctx} round {t}: anchors");
            assert_eq!(x.candidates, y.candidates, "{ctx} round {t}: candidates");
            assert_eq!(x.rewards, y.rewards, "{ctx} round {t}: rewards");
            assert_eq!(x.ranks, y.ranks, "{ctx} round {t}: ranks");
            assert_eq!(x.front, y.front, "{ctx} round {t}: front");
            assert_eq!(x.guidance, y.guidance, "{ctx} round {t}: guidance");
            assert_eq!(x.elites, y.elites, "{ctx} round {t}: elites");
            for (c, d) in x.crowding.iter().zip(&y.crowding) {
                let ok = if d.is_infinite() {
                    c == d
                } else {
                    (c - d).abs() <= 1e-5
                };
                assert!(ok, "{ctx} round {t}: crowding {c} vs {d}");
            }
        }
    }

    #[test]
    fn tiny_wgpu() {
        wgpu_paths("tiny");
    }

    /// Format 3's steps: the device loop's splice kernel reads each scene's own M.
    #[test]
    fn stepped_wgpu() {
        wgpu_paths("stepped");
    }

    /// Format 4's gather critic (README §5b): each job's reads come from its own scene's
    /// raster, on both loops.
    #[test]
    fn gathered_wgpu() {
        wgpu_paths("gathered");
    }

    fn wgpu_paths(config: &str) {
        let Some(engine) = common::wgpu_engine(config) else {
            return;
        };
        let (batch, mixed) = invariance(&engine, config);
        // Five scenes per buffer set: four sets in one submission.
        let model = Model::load(common::model_dir(config)).unwrap();
        let small = WgpuBackend::with_chunk(&model, AdapterPolicy::Any, Some(5)).unwrap();
        let split = Engine::with_backend(&model, small);
        assert_eq!(
            split.plan_requests(&batch).unwrap(),
            mixed,
            "one set vs. four sets"
        );
        let stepwise = engine.plan_stepwise(&batch).unwrap();
        for (i, (a, b)) in mixed.iter().zip(&stepwise).enumerate() {
            same_but_crowding(a, b, &format!("scene {i}: device loop vs host loop"));
        }
    }

    #[test]
    fn tiny_wgpu_paper_loop_device_vs_host() {
        if common::wgpu_engine("tiny").is_none() {
            return;
        }
        let mut model = Model::load(common::model_dir("tiny")).unwrap();
        model.manifest.loop_kind = evadrive_engine::Loop::Paper;
        model.manifest.n_elite = 0;
        let engine = Engine::from_model(&model, BackendKind::WgpuSoftware).unwrap();
        let (_, batch) = batch(&model.manifest);
        let device = engine.plan_requests(&batch).unwrap();
        let host = engine.plan_stepwise(&batch).unwrap();
        for (i, (a, b)) in device.iter().zip(&host).enumerate() {
            assert!(a.rounds.iter().all(|r| r.elites.is_empty()), "scene {i}");
            same_but_crowding(
                a,
                b,
                &format!("paper loop, scene {i}: device loop vs host loop"),
            );
        }
    }
}
