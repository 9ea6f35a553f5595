//! Both attention kernels hold the contract: `main` (one workgroup per candidate, two-pass
//! softmax) forced on every call, where the loop otherwise runs `by_block` (64 rows of one scene
//! a workgroup, online softmax) for the calls with shared keys; tiny's golden cases on the device
//! loop, checked against the float64 goldens as in parity.rs. Its own test binary: the override
//! is process-wide.
#![cfg(feature = "wgpu")]

mod common;

use common::{golden_check, Golden};
use evadrive_engine::backend::wgpu::ops::force_candidate_attention;

#[test]
fn candidate_attention_holds_the_goldens() {
    force_candidate_attention(true);
    let Some(engine) = common::wgpu_engine("tiny") else {
        return;
    };
    let golden = Golden::open("tiny");
    let cases: Vec<usize> = (0..golden.meta_usize("n_cases")).collect();
    let requests: Vec<_> = cases.iter().map(|&c| golden.request(c)).collect();
    let results = engine.plan_requests(&requests).expect("valid requests");
    let (compared, total, finals) = golden_check::check("tiny", &golden, &cases, &results);
    assert!(
        compared * 4 >= total * 3,
        "only {compared} of {total} rounds compared"
    );
    assert!(finals * 2 >= cases.len(), "only {finals} answers compared");
}
