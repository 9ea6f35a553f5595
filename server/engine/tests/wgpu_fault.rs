//! Device faults on the wgpu backend are fatal errors of `Engine::plan`, never a hang or a
//! panic inside wgpu: a destroyed device (what a lost one looks like), a fault the device
//! reported (recorded by the uncaptured-error / device-lost handlers), and a wait that runs
//! past the device timeout. Each plan runs on its own thread under a deadline, so a hang fails
//! the test instead of stalling it.
#![cfg(feature = "wgpu")]

mod common;

use evadrive_engine::backend::wgpu::{context::AdapterPolicy, WgpuBackend};
use evadrive_engine::{Engine, Model, PlanError, SceneRequest, SceneResult};
use std::sync::{mpsc, Arc};
use std::time::Duration;

/// `engine.plan_requests(reqs)` on another thread; panics if it takes longer than `limit` (a hang).
fn plan_within(
    engine: &Arc<Engine>,
    reqs: &[SceneRequest],
    limit: Duration,
) -> Result<Vec<SceneResult>, PlanError> {
    let (tx, rx) = mpsc::channel();
    let (e, r) = (engine.clone(), reqs.to_vec());
    std::thread::spawn(move || {
        let _ = tx.send(e.plan_requests(&r));
    });
    rx.recv_timeout(limit)
        .unwrap_or_else(|e| panic!("plan did not return within {limit:?} ({e})"))
}

fn requests(m: &evadrive_engine::Manifest, n: u64) -> Vec<SceneRequest> {
    (0..n)
        .map(|s| common::synthetic_request(m, 900 + s, m.max_iterations, m.default_guidance))
        .collect()
}

fn fatal(r: Result<Vec<SceneResult>, PlanError>) -> String {
    match r {
        Err(e @ PlanError::Device(_)) => {
            assert!(e.is_fatal());
            e.to_string()
        }
        Err(e) => panic!("expected a device fault, got {e}"),
        Ok(_) => panic!("expected a device fault, got answers"),
    }
}

#[test]
fn a_lost_device_fails_every_plan_after_it() {
    let Some(engine) = common::wgpu_engine("tiny") else {
        return;
    };
    let engine = Arc::new(engine);
    let reqs = requests(engine.manifest(), 3);
    let limit = Duration::from_secs(120);
    plan_within(&engine, &reqs, limit).expect("a healthy device plans");
    assert!(!engine.is_faulted());

    assert!(engine.inject_device_fault(), "wgpu can destroy its device");
    assert!(engine.is_faulted(), "the device-lost callback recorded it");
    let first = fatal(plan_within(&engine, &reqs, limit));
    assert_eq!(first, "device fault: device lost (Destroyed)");

    // Sticky: every later plan (the host loop's too) returns the same fault at once.
    let again = fatal(plan_within(&engine, &reqs, Duration::from_secs(5)));
    assert_eq!(again, first);
    assert_eq!(
        engine.plan_stepwise(&reqs).unwrap_err().to_string(),
        first,
        "the host loop over the kernels"
    );
    // A refused request is still refused as such (not fatal).
    let mut bad = reqs[0].clone();
    bad.iterations = 0;
    let e = engine.plan_requests(&[bad]).unwrap_err();
    assert!(matches!(e, PlanError::Request(_)) && !e.is_fatal(), "{e}");
}

#[test]
fn a_device_destroyed_under_a_batch_fails_that_batch() {
    if common::wgpu_engine("tiny").is_none() {
        return;
    }
    let model = Model::load(common::model_dir("tiny")).unwrap();
    let backend = WgpuBackend::new(&model, AdapterPolicy::Any).expect("wgpu backend");
    let device = backend.net().gpu.device.clone();
    let engine = Arc::new(Engine::with_backend(&model, backend));
    let reqs = requests(engine.manifest(), 3);
    let limit = Duration::from_secs(120);
    plan_within(&engine, &reqs, limit).expect("a healthy device plans");
    // Unlike `inject_device_fault`, nothing notices until the next batch uses the device:
    // its new buffers (5 scenes: a set size not pooled yet), writes and submission fail
    // (uncaptured errors, recorded), its wait reports it.
    device.destroy();
    assert!(!engine.is_faulted());
    let msg = fatal(plan_within(&engine, &requests(engine.manifest(), 5), limit));
    eprintln!("the fault: {msg}");
    assert!(engine.is_faulted());
    assert_eq!(fatal(plan_within(&engine, &reqs, limit)), msg, "sticky");
}

#[test]
fn a_fault_the_device_reported_is_returned_before_any_work() {
    if common::wgpu_engine("tiny").is_none() {
        return;
    }
    let model = Model::load(common::model_dir("tiny")).unwrap();
    let backend = WgpuBackend::new(&model, AdapterPolicy::Any).expect("wgpu backend");
    // What the uncaptured-error and device-lost handlers do with a fault.
    backend.net().gpu.inject_fault("injected: device lost");
    let engine = Arc::new(Engine::with_backend(&model, backend));
    assert!(engine.is_faulted());
    let reqs = requests(engine.manifest(), 2);
    let msg = fatal(plan_within(&engine, &reqs, Duration::from_secs(5)));
    assert_eq!(msg, "device fault: injected: device lost");
}

#[test]
fn a_wait_past_the_device_timeout_is_a_fault_not_a_hang() {
    let Some(mut engine) = common::wgpu_engine("tiny") else {
        return;
    };
    // No submission finishes within zero time: the first wait times out.
    engine.set_device_timeout(Duration::ZERO);
    let engine = Arc::new(engine);
    let reqs = requests(engine.manifest(), 32);
    let msg = fatal(plan_within(&engine, &reqs, Duration::from_secs(120)));
    assert!(msg.contains("did not finish a submission within"), "{msg}");
    assert!(engine.is_faulted());
}
