//! Elite slots are not run (models/README.md §6: with `elite_step` 0 the splice overwrites
//! slots `n < E'` with exact copies of the previous round's elites, so the network's rows
//! there are never read). Two properties, on every backend:
//! - a candidate's rows are bit-identical whether the slots before it run or not (the round
//!   with `reused = k` equals the round with `reused = 0` from slot `k` on);
//! - the work done is what the loop asks for: `sum_t (N - E'_{t-1})` candidates per scene in
//!   the host loop (the elite copies skipped), counted by the backend itself.

mod common;

use evadrive_engine::backend::cpu::CpuBackend;
use evadrive_engine::backend::{Backend, RoundJob, SceneInput};
use evadrive_engine::{
    preference, BackendKind, Engine, Loop, Manifest, Model, Precision, SceneRequest, SceneResult,
};

/// Round 1 of three scenes with `reused = 0` and with `reused = k` for several `k`: the rows
/// from slot `k` on agree bit for bit, the skipped ones are zeros, and the backend counts
/// only the rows it ran.
fn rows_do_not_depend_on_reuse<B: Backend>(backend: &B, model: &Model, what: &str) {
    let m = &model.manifest;
    let (n, p) = (m.n_candidates, m.n_poses);
    let reqs: Vec<_> = (0..3u64)
        .map(|i| common::synthetic_request(m, 40 + i, 2, 4))
        .collect();
    let inputs: Vec<SceneInput<'_>> = reqs
        .iter()
        .map(|r| SceneInput {
            ego_status: &r.ego_status,
            history: &r.history,
            image_features: &r.image_features,
            wbar: preference::normalise(&r.preference),
        })
        .collect();
    let scenes = backend.encode_scenes(&inputs).unwrap();
    // Anchors away from the vocabulary (as a round t >= 1 sees them) and fresh noise.
    let vocab = model.actor("anchors");
    let anchors: Vec<Vec<f32>> = (0..3)
        .map(|s| {
            vocab
                .iter()
                .enumerate()
                .map(|(i, &a)| a * (1.0 + 0.01 * ((i * 7 + s) % 5) as f32))
                .collect()
        })
        .collect();
    let noise: Vec<Vec<f32>> = (0..3u64)
        .map(|s| evadrive_engine::rng::diffusion_noise(s + 9, 1, n, p))
        .collect();
    let run = |reused: &[usize]| {
        let mut jobs: Vec<RoundJob<'_, B::Scene>> = (0..3)
            .map(|s| RoundJob {
                scene: &scenes[s],
                round: 1,
                anchors: &anchors[s],
                noise: &noise[s],
                reused: reused[s],
                stage1_poses: Vec::new(),
                candidates: Vec::new(),
                rewards: Vec::new(),
            })
            .collect();
        let before = backend.candidates_run();
        backend.round(&mut jobs).unwrap();
        let ran = backend.candidates_run() - before;
        let out: Vec<[Vec<f32>; 3]> = jobs
            .into_iter()
            .map(|j| [j.stage1_poses, j.candidates, j.rewards])
            .collect();
        (out, ran)
    };
    let (full, ran) = run(&[0, 0, 0]);
    assert_eq!(ran, 3 * n as u64, "{what}: reused 0 runs every slot");
    for k in [1, 3, m.n_elite, n / 2 + 1, n - 1] {
        // Mixed reuse in one call, as a batch of scenes with different E' has.
        let reused = [k, k.saturating_sub(1), k];
        let (part, ran) = run(&reused);
        // What runs: from each job's reused slots on (the CPU starts one earlier rather than
        // run a lone candidate), or, in wgpu's host loop, from the fewest among the jobs.
        let want: usize = reused.iter().map(|&r| n - r).sum();
        let floor = 3 * (n - reused.iter().min().unwrap());
        let lone = reused.iter().filter(|&&r| n - r == 1).count();
        assert!(
            [want, want + lone, floor].contains(&(ran as usize)),
            "{what}: reused {reused:?} ran {ran} candidates, want {want}"
        );
        for s in 0..3 {
            let r = reused[s];
            for (x, (a, b)) in ["Y1", "T_pred", "r"]
                .iter()
                .zip(full[s].iter().zip(&part[s]))
            {
                let w = a.len() / n;
                assert_eq!(b.len(), a.len(), "{what}: {x} length");
                assert!(
                    b[..r * w].iter().all(|&v| v == 0.0),
                    "{what}: reused slots of {x} are zeros"
                );
                let same = a[r * w..]
                    .iter()
                    .zip(&b[r * w..])
                    .all(|(u, v)| u.to_bits() == v.to_bits());
                assert!(
                    same,
                    "{what}: {x} of slots >= {r} changed when {r} were reused"
                );
            }
        }
    }
}

/// The candidates a plan asks the network for: `N` per round, less round `t-1`'s elites
/// where the elitist loop copies them (`elite_step` 0).
fn asked(model: &Model, results: &[SceneResult]) -> u64 {
    let m = &model.manifest;
    let copies = m.loop_kind == Loop::Elitist && m.elite_step == 0.0;
    let mut total = 0;
    for res in results {
        for (t, _) in res.rounds.iter().enumerate() {
            let e = if copies && t > 0 {
                res.rounds[t - 1].elites.len()
            } else {
                0
            };
            total += (m.n_candidates - e) as u64;
        }
    }
    total
}

/// A batch of mixed K through the engine's host loop: the backend ran `asked` candidates.
fn work_counted(engine: &Engine, model: &Model, what: &str) -> u64 {
    let m = &model.manifest;
    let batch: Vec<_> = (0..9u64)
        .map(|i| common::synthetic_request(m, 70 + i, 1 + i as usize % m.max_iterations, 3))
        .collect();
    let before = engine.candidates_run();
    let results = engine.plan_stepwise(&batch).unwrap();
    let ran = engine.candidates_run() - before;
    let want = asked(model, &results);
    let all: u64 = batch
        .iter()
        .map(|r| (r.iterations * m.n_candidates) as u64)
        .sum();
    assert_eq!(ran, want, "{what}: candidates run");
    let skips = m.loop_kind == Loop::Elitist && m.elite_step == 0.0;
    assert_eq!(
        ran < all,
        skips,
        "{what}: elites skipped iff elite_step is 0"
    );
    ran
}

#[test]
fn cpu_rows_do_not_depend_on_reuse() {
    for config in ["tiny", "demo", "gathered", "paper"] {
        let model = Model::load(common::model_dir(config)).unwrap();
        for precision in [Precision::F32, Precision::Bf16] {
            let backend = CpuBackend::with_precision(&model, precision);
            let what = format!("{config} {}", backend.name());
            rows_do_not_depend_on_reuse(&backend, &model, &what);
        }
    }
}

#[test]
fn cpu_work_is_counted() {
    for config in ["tiny", "demo", "highway", "gathered", "stepped"] {
        let model = Model::load(common::model_dir(config)).unwrap();
        let engine = Engine::load(common::model_dir(config), BackendKind::Cpu).unwrap();
        let ran = work_counted(&engine, &model, config);
        // `plan` runs the same loop on the CPU.
        let m = &model.manifest;
        let batch: Vec<_> = (0..9u64)
            .map(|i| common::synthetic_request(m, 70 + i, 1 + i as usize % m.max_iterations, 3))
            .collect();
        let before = engine.candidates_run();
        let valid = engine.validate_all(batch).unwrap();
        engine.plan(&valid).unwrap();
        assert_eq!(engine.candidates_run() - before, ran, "{config}: plan");
    }
}

#[cfg(feature = "wgpu")]
#[test]
fn wgpu_rows_do_not_depend_on_reuse() {
    use evadrive_engine::backend::wgpu::{context::AdapterPolicy, WgpuBackend};
    if common::wgpu_engine("tiny").is_none() {
        return;
    }
    for config in ["tiny", "demo", "gathered"] {
        let model = Model::load(common::model_dir(config)).unwrap();
        let backend = WgpuBackend::new(&model, AdapterPolicy::Any).unwrap();
        rows_do_not_depend_on_reuse(&backend, &model, &format!("{config} wgpu"));
    }
}

#[cfg(feature = "wgpu")]
#[test]
fn wgpu_host_loop_work_is_counted() {
    for config in ["tiny", "demo"] {
        let Some(engine) = common::wgpu_engine(config) else {
            return;
        };
        let model = Model::load(common::model_dir(config)).unwrap();
        work_counted(&engine, &model, &format!("{config} wgpu host loop"));
    }
}

/// The whole loop with and without the skipping: the same answers, bit for bit, less work.
fn same_answers(mut engine: Engine, config: &str) {
    let m = engine.manifest().clone();
    let batch: Vec<_> = (0..9u64)
        .map(|i| common::synthetic_request(&m, 90 + i, 1 + i as usize % m.max_iterations, 4))
        .collect();
    let before = engine.candidates_run();
    let skipped = engine.plan_stepwise(&batch).unwrap();
    let with = engine.candidates_run() - before;
    engine.set_reuse_elites(false);
    let before = engine.candidates_run();
    let full = engine.plan_stepwise(&batch).unwrap();
    let without = engine.candidates_run() - before;
    assert_eq!(
        skipped, full,
        "{config}: answers with and without the elite copies run"
    );
    let all: u64 = batch
        .iter()
        .map(|r| (r.iterations * m.n_candidates) as u64)
        .sum();
    assert_eq!(without, all, "{config}: without reuse every slot runs");
    assert!(
        with < without,
        "{config}: reuse runs less ({with} vs {without})"
    );
}

#[test]
fn cpu_same_answers_with_and_without_reuse() {
    for config in ["tiny", "demo", "highway"] {
        for precision in [Precision::F32, Precision::Bf16] {
            let model = Model::load(common::model_dir(config)).unwrap();
            let engine =
                Engine::with_backend(&model, CpuBackend::with_precision(&model, precision));
            same_answers(engine, config);
        }
    }
}

#[cfg(feature = "wgpu")]
#[test]
fn wgpu_same_answers_with_and_without_reuse() {
    for config in ["tiny", "demo"] {
        let Some(engine) = common::wgpu_engine(config) else {
            return;
        };
        same_answers(engine, config);
    }
}

/// The device loop's work for `batch` (answers `results`) in chunks of `chunk`: per chunk
/// (scenes by descending K, stably) and round `t`, `N` per running scene, less `n_elite` where
/// the round reuses the elites and no running scene kept fewer (the spill's gate stays shut).
/// Also the chunk rounds whose spill ran, and those that reused.
fn device_asked(m: &Manifest, results: &[SceneResult], chunk: usize) -> (u64, usize, usize) {
    let copies = m.loop_kind == Loop::Elitist && m.elite_step == 0.0;
    let ne = m.n_elite.min(m.n_candidates);
    let mut order: Vec<&SceneResult> = results.iter().collect();
    order.sort_by_key(|r| std::cmp::Reverse(r.rounds.len()));
    let (mut total, mut spills, mut reusing) = (0, 0, 0);
    for c in order.chunks(chunk) {
        for t in 0..c[0].rounds.len() {
            let running: Vec<_> = c.iter().filter(|r| r.rounds.len() > t).collect();
            let reuse = copies && t > 0 && ne > 0;
            let spill = reuse && running.iter().any(|r| r.rounds[t - 1].elites.len() < ne);
            reusing += reuse as usize;
            spills += spill as usize;
            let per = if reuse && !spill {
                m.n_candidates - ne
            } else {
                m.n_candidates
            };
            total += (running.len() * per) as u64;
        }
    }
    (total, spills, reusing)
}

/// The device loop (`Engine::plan` on wgpu) with the elite copies skipped and with every slot
/// run, on a fresh backend of `chunk`-scene sets: the same answers bit for bit, the work
/// counted as `device_asked`. Reuse goes first, on zeroed buffers, so slots a shut gate left
/// unrun would show. Returns the answers and the chunk rounds whose spill ran and that reused.
#[cfg(feature = "wgpu")]
fn device_loop_reuse(
    config: &str,
    batch: &[SceneRequest],
    chunk: usize,
) -> (Vec<SceneResult>, usize, usize) {
    use evadrive_engine::backend::wgpu::{context::AdapterPolicy, WgpuBackend};
    let model = Model::load(common::model_dir(config)).unwrap();
    let m = model.manifest.clone();
    let backend = WgpuBackend::with_chunk(&model, AdapterPolicy::Any, Some(chunk)).unwrap();
    let mut engine = Engine::with_backend(&model, backend);
    let valid = engine.validate_all(batch.to_vec()).unwrap();
    let before = engine.candidates_run();
    let skipped = engine.plan(&valid).unwrap();
    let with = engine.candidates_run() - before;
    engine.set_reuse_elites(false);
    let before = engine.candidates_run();
    let full = engine.plan(&valid).unwrap();
    let without = engine.candidates_run() - before;
    // Debug prints every float exactly (the shortest text that reads back to its bits).
    assert_eq!(
        format!("{skipped:?}"),
        format!("{full:?}"),
        "{config}: device loop answers with and without the elite copies run"
    );
    let all: u64 = batch
        .iter()
        .map(|r| (r.iterations * m.n_candidates) as u64)
        .sum();
    assert_eq!(without, all, "{config}: without reuse every slot runs");
    let (want, spills, reusing) = device_asked(&m, &skipped, chunk);
    assert_eq!(with, want, "{config}: device loop candidates run");
    assert!(
        with < without,
        "{config}: reuse runs less ({with} vs {without})"
    );
    (skipped, spills, reusing)
}

#[cfg(feature = "wgpu")]
#[test]
fn wgpu_device_loop_same_answers_with_and_without_reuse() {
    if common::wgpu_engine("tiny").is_none() {
        return;
    }
    for config in ["tiny", "demo"] {
        let m = Model::load(common::model_dir(config)).unwrap().manifest;
        let batch: Vec<_> = (0..9u64)
            .map(|i| common::synthetic_request(&m, 90 + i, 1 + i as usize % m.max_iterations, 4))
            .collect();
        let (_, _, reusing) = device_loop_reuse(config, &batch, 4);
        assert!(reusing > 0, "{config}: no round reused the elites");
    }
}

/// A served model and the first salt whose scene has a round-1 front smaller than its
/// `n_elite`, found with the CPU engine, so the test follows the committed weights rather than
/// one version's seed (demo-v5 had one at salt 387; the demo of stage 5 none in 20 000).
#[cfg(feature = "wgpu")]
fn small_front_scene() -> (&'static str, Manifest, u64) {
    for (config, salts) in [("demo", 4_000u64), ("highway", 20_000)] {
        let cpu = Engine::load(common::model_dir(config), BackendKind::Cpu).unwrap();
        let m = cpu.manifest().clone();
        let found = (0..salts).find(|&salt| {
            let r = cpu
                .plan_requests(&[common::synthetic_request(&m, salt, 4, 2)])
                .unwrap();
            r[0].rounds[1].front.len() < m.n_elite
        });
        if let Some(salt) = found {
            return (config, m, salt);
        }
    }
    panic!("no demo or highway scene with a round-1 front under n_elite");
}

/// A scene whose round-1 front has fewer members than the model's `n_elite` 4: round 2 of its
/// chunk needs the spill pass for the slots the elites leave, offspring. The other chunk keeps
/// its gate shut.
#[cfg(feature = "wgpu")]
#[test]
fn wgpu_device_loop_spills_for_a_small_front() {
    if common::wgpu_engine("tiny").is_none() {
        return;
    }
    let (config, m, salt) = small_front_scene();
    let mut batch = vec![common::synthetic_request(&m, salt, 4, 2)];
    batch.extend((0..7u64).map(|i| common::synthetic_request(&m, 90 + i, 2 + i as usize % 3, 3)));
    let (results, spills, reusing) = device_loop_reuse(config, &batch, 4);
    let small = &results[0].rounds[1];
    assert!(
        small.elites.len() < m.n_elite && small.front.len() == small.elites.len(),
        "{config} salt {salt}: the test scene's round-1 front: {:?}",
        small.front
    );
    assert!(spills >= 1, "no spill ran");
    assert!(
        spills < reusing,
        "every gate opened ({spills} of {reusing})"
    );
}
