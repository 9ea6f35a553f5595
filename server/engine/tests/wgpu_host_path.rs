//! The device loop's host side (issue #20): what one call uploads (the scenes' inputs written
//! once into the set's mapped upload buffer, only the `(K - 1) M N` Gumbel draws a scene uses,
//! kernel parameters only when a set first meets a batch shape), its dispatches and passes per
//! round, one submit per chunk; repeated calls on the reused buffers give the same bits. And
//! `BackendKind::Wgpu` refuses a software adapter unless allowed.
#![cfg(feature = "wgpu")]

mod common;

use evadrive_engine::backend::wgpu::context::{is_software, probe, AdapterPolicy};
use evadrive_engine::backend::wgpu::pipelines::OpCounts;
use evadrive_engine::backend::wgpu::{PlanOptions, WgpuBackend};
use evadrive_engine::loop_params::LoopParams;
use evadrive_engine::{BackendKind, Engine, Manifest, Model, SceneRequest, ValidScene};

fn batch(m: &Manifest) -> Vec<SceneRequest> {
    [(3, 2), (1, 4), (2, 7), (4, 1), (2, 16)]
        .iter()
        .enumerate()
        .map(|(i, &(k, g))| common::synthetic_request(m, 40 + i as u64, k, g))
        .collect()
}

/// Bytes one chunk's inputs take: per scene image features, ego, history, the critic's vector,
/// its row map entry, 16 settings words and the anchors; per round and scene `c_t` and the
/// diffusion noise; the Gumbel draws the scene uses.
fn input_bytes(m: &Manifest, reqs: &[ValidScene]) -> u64 {
    let span = m.n_candidates * m.n_poses * 3;
    let s = reqs.len();
    let rounds = reqs.iter().map(|r| r.iterations).max().unwrap();
    let per_scene =
        m.n_image_tokens * m.d_image + m.d_ego + m.n_history * 3 + m.d_critic + 1 + 16 + span;
    let draws: usize = reqs
        .iter()
        .map(|r| (r.iterations - 1) * r.guidance * m.n_candidates)
        .sum();
    (4 * (s * per_scene + rounds * s * (m.d_model + span) + draws)) as u64
}

/// Dispatches, passes and copies of a round: `OpCounts`.
fn r(dispatches: usize, passes: usize, copies: usize) -> OpCounts {
    OpCounts {
        dispatches,
        passes,
        copies,
    }
}

/// Dispatches in a round of the tiny configuration (2 stage-I layers, 1 decoder layer) before
/// the elitist splice, and of the paper configuration (2 and 2). Per round: anchor init 1
/// (both layers), the stage-I keys and values of A0 1 (in the paper configuration with layer
/// 0's queries: d = 256 is a multiple of the tile width; tiny's d = 32 is not), per stage-I
/// layer 5 (queries, attention, output, FFN up, down: the down product's split-K slices are
/// summed by the next GEMM), the pose head 1 (with stage II's Z),
/// MHCA_S 3, per decoder layer 5, output head 2, critic 2, Pareto 1. Issue #20 asks for 30
/// or fewer; before it, 42 (tiny) and 49 (paper).
const TINY: usize = 26;
const PAPER: usize = 30;
/// A tiny round `t >= 1` that skips the elite copies (tiny's `elite_step` is 0; backend/wgpu/
/// reuse.rs): two passes of the network (the Pareto step aside), each with its two gathers and
/// three scatters, the spill's gate, the splice and the Pareto step. The spill's dispatches run
/// no workgroups unless a scene has fewer elites than `n_elite`.
const TINY_REUSE: usize = 2 * (TINY - 1 + 5) + 3;

#[test]
fn bytes_dispatches_and_passes_per_call() {
    if common::wgpu_engine("tiny").is_none() {
        return;
    }
    let model = Model::load(common::model_dir("tiny")).unwrap();
    let m = model.manifest.clone();
    let params = LoopParams::new(&model);
    let gpu = WgpuBackend::new(&model, AdapterPolicy::Any).unwrap();
    let reqs = evadrive_engine::validation::validate_all(&m, batch(&m)).unwrap();
    let want = input_bytes(&m, &reqs);
    let opts = PlanOptions::default();

    let (first, st1) = gpu.plan_with_stats(&params, &reqs, opts);
    let first = first.unwrap();
    // The first call on a set builds its recording: the parameter blob goes up once.
    assert!(
        st1.bytes_uploaded > want,
        "{} vs {want}",
        st1.bytes_uploaded
    );
    let (second, st2) = gpu.plan_with_stats(&params, &reqs, opts);
    assert_eq!(
        second.unwrap(),
        first,
        "the same batch again on reused buffers"
    );
    assert_eq!(
        st2.bytes_uploaded, want,
        "inputs only: parameters and bind groups cached"
    );
    assert_eq!((st2.chunks, st2.submits), (1, 1));

    // tiny is elitist: rounds t >= 1 add the splice dispatch. Issue #20 item 4: layer norms in
    // the next GEMM's prologue, the pointwise steps in GEMM prologues and epilogues, the
    // stage-I keys and values of A0 stacked, the FFN's split-K slices added by the next GEMM
    // (no dispatch of their own), and no copy: each round's network writes its rows of the
    // histories, so every round goes on in the encoding's one pass (a pass is counted where it
    // starts). Before: 42 and 45 dispatches in 4 passes with 6 copies a round.
    assert_eq!(st2.encode_ops, r(8, 1, 0), "scene encoding");
    assert_eq!(
        st2.round_ops,
        vec![
            r(TINY, 0, 0),
            r(TINY_REUSE, 0, 0),
            r(TINY_REUSE, 0, 0),
            r(TINY_REUSE, 0, 0)
        ],
        "dispatches, passes and copies per round"
    );
    // Running every slot: one pass of the network and the splice.
    let full = LoopParams {
        reuse_elites: false,
        ..params.clone()
    };
    let (same, st) = gpu.plan_with_stats(&full, &reqs, opts);
    assert_eq!(same.unwrap(), first, "the same answers with every slot run");
    assert_eq!(
        st.round_ops,
        vec![
            r(TINY, 0, 0),
            r(TINY + 1, 0, 0),
            r(TINY + 1, 0, 0),
            r(TINY + 1, 0, 0)
        ],
        "dispatches, passes and copies per round, every slot run"
    );
    // Before issue #20's host path: every scene uploaded k_max N N Gumbel floats.
    let old_gumbel = (reqs.len() * m.max_iterations * m.n_candidates * m.n_candidates * 4) as u64;
    let new_gumbel: u64 = reqs
        .iter()
        .map(|r| ((r.iterations - 1) * r.guidance * m.n_candidates * 4) as u64)
        .sum();
    assert!(new_gumbel * 4 < old_gumbel);

    // Two scenes per set: three chunks, one submit each, one wait; same bits.
    let split = WgpuBackend::with_chunk(&model, AdapterPolicy::Any, Some(2)).unwrap();
    let (got, st) = split.plan_with_stats(&params, &reqs, opts);
    assert_eq!(got.unwrap(), first, "three sets vs one");
    assert_eq!((st.chunks, st.submits), (3, 3));
    // Sets come back from the pool in another order, so each of the two 2-scene sets meets
    // both chunk shapes once; from the third call on, both are cached.
    split.plan_with_stats(&params, &reqs, opts).0.unwrap();
    let (_, st) = split.plan_with_stats(&params, &reqs, opts);
    let mut sorted = reqs.clone();
    sorted.sort_by_key(|r| std::cmp::Reverse(r.iterations));
    let want: u64 = sorted.chunks(2).map(|c| input_bytes(&m, c)).sum();
    assert_eq!(st.bytes_uploaded, want);

    // Other shapes through the same sets (the recordings are cached by shape).
    for n in [1, 3, 5] {
        let (a, _) = gpu.plan_with_stats(&params, &reqs[..n], opts);
        let (b, _) = split.plan_with_stats(&params, &reqs[..n], opts);
        assert_eq!(a.unwrap(), b.unwrap(), "{n} scenes");
    }
}

/// The paper configuration's counts, from a call with every dispatch encoded empty (the
/// arithmetic would take seconds a round on lavapipe).
#[test]
fn paper_dispatches_per_round() {
    if common::wgpu_engine("tiny").is_none() {
        return;
    }
    let model = Model::load(common::model_dir("paper")).unwrap();
    let m = model.manifest.clone();
    let params = LoopParams::new(&model);
    let gpu = WgpuBackend::new(&model, AdapterPolicy::Any).unwrap();
    let reqs: Vec<SceneRequest> = (0..2)
        .map(|i| common::synthetic_request(&m, 7 + i, 3, 8))
        .collect();
    let reqs = evadrive_engine::validation::validate_all(&m, reqs).unwrap();
    let opts = PlanOptions {
        skip_compute: true,
        ..PlanOptions::default()
    };
    let (got, st) = gpu.plan_with_stats(&params, &reqs, opts);
    got.unwrap();
    assert_eq!(st.encode_ops, r(8, 1, 0), "scene encoding");
    assert_eq!(
        st.round_ops,
        vec![r(PAPER, 0, 0), r(PAPER, 0, 0), r(PAPER, 0, 0)],
        "dispatches, passes and copies per round (before: 49 in 4 passes, 6 copies)"
    );
}

#[test]
fn software_adapter_needs_permission() {
    if common::wgpu_engine("tiny").is_none() {
        return;
    }
    if std::env::var("EVADRIVE_ALLOW_SOFTWARE_ADAPTER").is_ok() {
        eprintln!("EVADRIVE_ALLOW_SOFTWARE_ADAPTER is set: the refusal is not tested");
        return;
    }
    match probe(AdapterPolicy::NoSoftware) {
        Some(info) => {
            assert!(!is_software(&info));
            let e = Engine::load(common::model_dir("tiny"), BackendKind::Wgpu).unwrap();
            eprintln!("hardware adapter: {}", e.adapter());
        }
        None => {
            let err = Engine::load(common::model_dir("tiny"), BackendKind::Wgpu)
                .err()
                .expect("a software adapter refused");
            let text = err.to_string();
            assert!(
                text.contains("software") && text.contains("--allow-software"),
                "{text}"
            );
            let sw = Engine::load(common::model_dir("tiny"), BackendKind::WgpuSoftware).unwrap();
            assert!(sw.adapter().contains("Cpu"), "{}", sw.adapter());
        }
    }
}
