//! The wgpu backend against the golden vectors and the CPU backend: tiny at K = 1..4 (every
//! case, one mixed batch), paper at K = 2 for one scene; through the host loop
//! (`plan_stepwise`) and the device loop (`plan`).
#![cfg(feature = "wgpu")]

mod common;

use common::{golden_check, Golden};
use evadrive_engine::{BackendKind, Engine, SceneResult};

/// The discrete outputs must match the CPU backend exactly, round by round, up to the golden
/// file's first near-tie (after which both may legitimately diverge).
fn same_choices(golden: &Golden, cases: &[usize], gpu: &[SceneResult], cpu: &[SceneResult]) {
    for (i, &c) in cases.iter().enumerate() {
        let mut tied = false;
        for (t, (a, b)) in gpu[i].rounds.iter().zip(&cpu[i].rounds).enumerate() {
            if golden.i64s(&format!("case.{c}.round.{t}.tie"))[0] != 0 {
                tied = true;
                break;
            }
            assert_eq!(a.ranks, b.ranks, "case {c} round {t}: ranks vs cpu");
            assert_eq!(a.front, b.front, "case {c} round {t}: front vs cpu");
            assert_eq!(
                a.guidance, b.guidance,
                "case {c} round {t}: guidance vs cpu"
            );
            assert_eq!(a.elites, b.elites, "case {c} round {t}: elites vs cpu");
        }
        if !tied {
            assert_eq!(
                gpu[i].final_index, cpu[i].final_index,
                "case {c}: final index vs cpu"
            );
        }
    }
}

fn run(config: &str, cases: &[usize], stepwise: bool) {
    let Some(engine) = common::wgpu_engine(config) else {
        return;
    };
    let golden = Golden::open(config);
    let requests: Vec<_> = cases.iter().map(|&c| golden.request(c)).collect();
    let results = if stepwise {
        engine.plan_stepwise(&requests)
    } else {
        engine.plan_requests(&requests)
    }
    .expect("valid requests");
    let (compared, total, finals) = golden_check::check(config, &golden, cases, &results);
    assert!(
        compared * 4 >= total * 3,
        "{config}: only {compared} of {total} rounds compared"
    );
    assert!(
        finals * 2 >= cases.len(),
        "{config}: only {finals} answers compared"
    );
    let cpu = Engine::load(common::model_dir(config), BackendKind::Cpu).unwrap();
    same_choices(
        &golden,
        cases,
        &results,
        &cpu.plan_requests(&requests).unwrap(),
    );
}

fn tiny_cases() -> Vec<usize> {
    let golden = Golden::open("tiny");
    let cases: Vec<usize> = (0..golden.meta_usize("n_cases")).collect();
    let ks: Vec<usize> = cases
        .iter()
        .map(|&c| golden.request(c).iterations)
        .collect();
    assert!(
        (1..=4).all(|k| ks.contains(&k)),
        "tiny golden cases cover K = 1..4"
    );
    cases
}

/// The first paper case with K = 2 (one scene: lavapipe runs the paper size slowly).
fn paper_case() -> Vec<usize> {
    let golden = Golden::open("paper");
    let c = (0..golden.meta_usize("n_cases"))
        .find(|&c| golden.request(c).iterations == 2)
        .expect("a paper case with K = 2");
    vec![c]
}

#[test]
fn tiny_stepwise() {
    run("tiny", &tiny_cases(), true);
}

#[test]
fn paper_k2_stepwise() {
    run("paper", &paper_case(), true);
}

#[test]
fn tiny_device_loop() {
    run("tiny", &tiny_cases(), false);
}

#[test]
fn paper_k2_device_loop() {
    run("paper", &paper_case(), false);
}
