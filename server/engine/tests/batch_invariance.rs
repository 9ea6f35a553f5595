//! A scene's answer is bit-identical alone, in a batch of 17 mixed scenes (other K, M, seeds,
//! preferences), and under a different thread count.

mod common;

use evadrive_engine::{BackendKind, Engine, SceneRequest};

fn check(config: &str) {
    let engine = Engine::load(common::model_dir(config), BackendKind::Cpu).unwrap();
    let m = engine.manifest().clone();
    let target = common::synthetic_request(&m, 7, 3, m.default_guidance);
    let mut batch: Vec<SceneRequest> = (0..17u64)
        .map(|i| {
            let k = 1 + (i as usize * 5) % m.max_iterations;
            let g = 1 + (i as usize * 11) % m.n_candidates;
            common::synthetic_request(&m, 100 + i, k, g)
        })
        .collect();
    batch[6] = target.clone();
    // The same scene inputs with another seed: must not leak into the target either.
    let mut twin = target.clone();
    twin.seed ^= 1;
    batch[11] = twin;

    let alone = engine.plan_requests(std::slice::from_ref(&target)).unwrap();
    let mixed = engine.plan_requests(&batch).unwrap();
    assert_eq!(alone[0], mixed[6], "{config}: alone vs. in a batch of 17");
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| engine.plan_requests(&batch).unwrap());
    assert_eq!(one_thread, mixed, "{config}: 1 thread vs. the global pool");
    assert_eq!(alone[0].rounds.len(), 3);
}

#[test]
fn batch_invariance_tiny() {
    check("tiny");
}

#[test]
fn batch_invariance_paper() {
    check("paper");
}
