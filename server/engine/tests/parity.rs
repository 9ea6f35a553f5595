//! Parity, written once and run on every backend path: each against the float64 golden vectors
//! (tests/common/golden_check.rs), and the wgpu paths also against the CPU backend's discrete
//! choices. Paths: the CPU backend; wgpu through the host loop (`plan_stepwise`); wgpu's device
//! loop (`plan`). Cases: every golden case (tiny covers K = 1..4 in one mixed batch, and so does
//! stepped, tiny's sizes with format 3's steps of README §6 step 2, and gathered, stepped with
//! format 4's gather critic of README §5b); paper on
//! wgpu is one K = 2 scene (lavapipe runs the paper size slowly).

mod common;

use common::{golden_check, Golden};
use evadrive_engine::{BackendKind, Engine, SceneResult};

#[derive(Clone, Copy, PartialEq)]
enum Path {
    Cpu,
    WgpuHostLoop,
    WgpuDeviceLoop,
}

fn engine_on(config: &str, path: Path) -> Option<Engine> {
    match path {
        Path::Cpu => Some(Engine::load(common::model_dir(config), BackendKind::Cpu).unwrap()),
        #[cfg(feature = "wgpu")]
        Path::WgpuHostLoop | Path::WgpuDeviceLoop => common::wgpu_engine(config),
        #[cfg(not(feature = "wgpu"))]
        _ => None,
    }
}

fn cases(config: &str, path: Path) -> Vec<usize> {
    let golden = Golden::open(config);
    let all: Vec<usize> = (0..golden.meta_usize("n_cases")).collect();
    if config == "tiny" || config == "stepped" || config == "gathered" {
        let ks: Vec<usize> = all.iter().map(|&c| golden.request(c).iterations).collect();
        assert!(
            (1..=4).all(|k| ks.contains(&k)),
            "{config} golden cases cover K = 1..4"
        );
    }
    if config == "paper" && path != Path::Cpu {
        let c = all
            .into_iter()
            .find(|&c| golden.request(c).iterations == 2)
            .expect("a paper case with K = 2");
        return vec![c];
    }
    all
}

/// The discrete outputs must match the CPU backend exactly, round by round, up to the golden
/// file's first near-tie (after which both may legitimately diverge).
fn same_choices(golden: &Golden, cases: &[usize], got: &[SceneResult], cpu: &[SceneResult]) {
    for (i, &c) in cases.iter().enumerate() {
        let mut tied = false;
        for (t, (a, b)) in got[i].rounds.iter().zip(&cpu[i].rounds).enumerate() {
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
                got[i].final_index, cpu[i].final_index,
                "case {c}: final index vs cpu"
            );
        }
    }
}

fn parity(config: &str, path: Path) {
    let Some(engine) = engine_on(config, path) else {
        return;
    };
    let golden = Golden::open(config);
    let cases = cases(config, path);
    let requests: Vec<_> = cases.iter().map(|&c| golden.request(c)).collect();
    // All cases in one batch: parity and mixed batches at once.
    let results = match path {
        Path::WgpuHostLoop => engine.plan_stepwise(&requests),
        Path::Cpu | Path::WgpuDeviceLoop => engine.plan_requests(&requests),
    }
    .expect("valid requests");
    let (compared, total, finals) = golden_check::check(config, &golden, &cases, &results);
    // The test must be able to fail: near-ties may excuse only a few rounds.
    assert!(
        compared * 4 >= total * 3,
        "{config}: only {compared} of {total} rounds compared"
    );
    // The CPU must answer as the golden in most cases, a wgpu path in at least half (the
    // thresholds of the two files this one replaces).
    let enough = match path {
        Path::Cpu => finals * 2 > cases.len(),
        _ => finals * 2 >= cases.len(),
    };
    assert!(enough, "{config}: only {finals} answers compared");
    if path != Path::Cpu {
        let cpu = engine_on(config, Path::Cpu)
            .unwrap()
            .plan_requests(&requests)
            .unwrap();
        same_choices(&golden, &cases, &results, &cpu);
    }
}

/// One test per (model, path): the property is written once above.
macro_rules! parity_tests {
    ($($name:ident: $config:literal, $path:expr;)*) => {
        $(#[test]
        fn $name() {
            parity($config, $path);
        })*
    };
}

parity_tests! {
    tiny_cpu: "tiny", Path::Cpu;
    paper_cpu: "paper", Path::Cpu;
    tiny_wgpu_host_loop: "tiny", Path::WgpuHostLoop;
    paper_k2_wgpu_host_loop: "paper", Path::WgpuHostLoop;
    tiny_wgpu_device_loop: "tiny", Path::WgpuDeviceLoop;
    paper_k2_wgpu_device_loop: "paper", Path::WgpuDeviceLoop;
    stepped_cpu: "stepped", Path::Cpu;
    stepped_wgpu_host_loop: "stepped", Path::WgpuHostLoop;
    stepped_wgpu_device_loop: "stepped", Path::WgpuDeviceLoop;
    gathered_cpu: "gathered", Path::Cpu;
    gathered_wgpu_host_loop: "gathered", Path::WgpuHostLoop;
    gathered_wgpu_device_loop: "gathered", Path::WgpuDeviceLoop;
}
