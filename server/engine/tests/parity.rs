//! The CPU backend against the float64 golden vectors (tests/common/golden_check.rs).

mod common;

use common::{golden_check, Golden};
use evadrive_engine::{BackendKind, Engine};

fn parity(config: &str) {
    let engine = Engine::load(common::model_dir(config), BackendKind::Cpu).expect("model");
    let golden = Golden::open(config);
    let n_cases = golden.meta_usize("n_cases");
    let cases: Vec<usize> = (0..n_cases).collect();
    let requests: Vec<_> = cases.iter().map(|&c| golden.request(c)).collect();
    // All cases in one batch: parity and mixed batches at once.
    let results = engine.plan_requests(&requests).expect("valid requests");
    let (compared, total, finals) = golden_check::check(config, &golden, &cases, &results);
    // The test must be able to fail: near-ties may excuse only a few rounds.
    assert!(
        compared * 4 >= total * 3,
        "{config}: only {compared} of {total} rounds compared"
    );
    assert!(
        finals * 2 > n_cases,
        "{config}: only {finals} answers compared"
    );
}

#[test]
fn parity_tiny() {
    parity("tiny");
}

#[test]
fn parity_paper() {
    parity("paper");
}
