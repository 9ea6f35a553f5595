//! The server's embedded default model (`models/demo`, no golden file) on wgpu against the CPU
//! backend: round 0 depends only on the inputs, so its stage-I poses, candidates and rewards
//! must agree within the contract's 1e-4 (relative to max) for every scene.
#![cfg(feature = "wgpu")]

mod common;

use evadrive_engine::{BackendKind, Engine};

fn rel(a: &[f32], b: &[f32]) -> f64 {
    let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs() as f64));
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .fold(0.0, f64::max)
        / scale
}

#[test]
fn demo_round0_matches_cpu() {
    let Some(gpu) = common::wgpu_engine("demo") else {
        return;
    };
    let cpu = Engine::load(common::model_dir("demo"), BackendKind::Cpu).unwrap();
    let m = cpu.manifest().clone();
    let reqs: Vec<_> = (0..6u64)
        .map(|s| common::synthetic_request(&m, 40 + s, 1 + s as usize % 2, m.default_guidance))
        .collect();
    let (a, b) = (
        gpu.plan_requests(&reqs).unwrap(),
        cpu.plan_requests(&reqs).unwrap(),
    );
    for (s, (x, y)) in a.iter().zip(&b).enumerate() {
        let (x, y) = (&x.rounds[0], &y.rounds[0]);
        for (name, u, v) in [
            ("stage1_poses", &x.stage1_poses, &y.stage1_poses),
            ("candidates", &x.candidates, &y.candidates),
            ("rewards", &x.rewards, &y.rewards),
        ] {
            let e = rel(u, v);
            assert!(e <= 1e-4, "demo scene {s}: {name} relative error {e:e}");
        }
    }
}
