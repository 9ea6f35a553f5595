//! The CPU backend's bf16 mode (issue 15): accuracy against the float64 goldens with the
//! per-output tolerances of models/README.md §18, agreement with float32 on the held-out demo
//! scenes, batch invariance and determinism within the mode, and the forced fallback.
//!
//! Every check runs on the emulated kernel (bfloat16 numerics on any machine) and on each
//! hardware kernel the machine has; a kernel the machine lacks is skipped with a visible reason.

mod common;

use common::golden_check::rel_err;
use common::Golden;
use evadrive_engine::backend::cpu::bf16::{caps, Isa};
use evadrive_engine::backend::cpu::CpuBackend;
use evadrive_engine::{BackendKind, Engine, Model, Precision, SceneRequest, SceneResult};

/// Per-output tolerances of the bf16 mode against the float64 goldens, `max|x - ref| /
/// max(max|ref|, 1)` over a round (models/README.md §18).
const TOL_STAGE1: f64 = 5e-3;
const TOL_CANDIDATES: f64 = 1.5e-2;
const TOL_REWARDS: f64 = 2e-2;

/// The kernels to test here: the emulation always, each hardware kernel where present.
fn kernels() -> Vec<Isa> {
    let mut v = vec![Isa::Emulated];
    for isa in [Isa::Amx, Isa::Avx512Bf16] {
        if isa.available() {
            v.push(isa);
        } else {
            let why = match isa {
                Isa::Amx => caps().amx_note,
                _ => "the CPU has no AVX512-BF16 (or the kernel failed its start-up self-check)",
            };
            eprintln!("\n*** SKIPPED the {} kernel: {why} ***\n", isa.label());
        }
    }
    v
}

fn engine(config: &str, isa: Isa) -> Engine {
    let model = Model::load(common::model_dir(config)).expect("model");
    let backend = CpuBackend::with_isa(&model, isa);
    assert_eq!(backend.isa(), Some(isa));
    Engine::with_backend(&model, backend)
}

/// Round 0 is always compared; a later round only while every earlier round chose the golden's
/// guidance and elites (its anchors are then the golden's up to the candidates' error; with
/// another choice they are other trajectories altogether).
fn golden(config: &str, isa: Isa) {
    let e = engine(config, isa);
    let g = Golden::open(config);
    let n = g.meta_usize("n_cases");
    let reqs: Vec<_> = (0..n).map(|c| g.request(c)).collect();
    let res = e.plan_requests(&reqs).expect("valid");
    let (mut worst, mut rounds, mut compared, mut finals) = ([0.0f64; 3], 0, 0, 0);
    for (c, r) in res.iter().enumerate() {
        let mut same_inputs = true;
        for (t, round) in r.rounds.iter().enumerate() {
            rounds += 1;
            let key = |x: &str| format!("case.{c}.round.{t}.{x}");
            if !same_inputs {
                continue;
            }
            compared += 1;
            let as_usize = |v: Vec<i64>| v.into_iter().map(|x| x as usize).collect::<Vec<_>>();
            if t + 1 < r.rounds.len() {
                let elites = if g.has(&key("elites")) {
                    as_usize(g.i64s(&key("elites")))
                } else {
                    Vec::new()
                };
                same_inputs =
                    round.guidance == as_usize(g.i64s(&key("guidance"))) && round.elites == elites;
            }
            let errs = [
                rel_err(&round.stage1_poses, &g.f64s(&key("stage1_poses"))),
                rel_err(&round.candidates, &g.f64s(&key("candidates"))),
                rel_err(&round.rewards, &g.f64s(&key("rewards"))),
            ];
            for (i, (&err, tol)) in errs
                .iter()
                .zip([TOL_STAGE1, TOL_CANDIDATES, TOL_REWARDS])
                .enumerate()
            {
                worst[i] = worst[i].max(err);
                let name = ["stage1_poses", "candidates", "rewards"][i];
                assert!(
                    err <= tol,
                    "{config} {} case {c} round {t}: {name} relative error {err:e} > {tol:e}",
                    isa.label()
                );
            }
        }
        finals +=
            usize::from(r.final_index == g.i64s(&format!("case.{c}.final_index"))[0] as usize);
    }
    eprintln!(
        "{config} bf16 {}: {compared}/{rounds} rounds compared; worst relative errors stage1 \
         {:.1e} candidates {:.1e} rewards {:.1e}; final index as the golden's in {finals}/{n}",
        isa.label(),
        worst[0],
        worst[1],
        worst[2]
    );
    assert!(compared * 2 >= rounds, "{config}: too few rounds compared");
}

#[test]
fn golden_tiny() {
    for isa in kernels() {
        golden("tiny", isa);
    }
}

/// Format 4's gather critic (README §5b): the branch runs in float32 in the bf16 mode.
#[test]
fn golden_gathered() {
    for isa in kernels() {
        golden("gathered", isa);
    }
}

#[test]
fn golden_paper() {
    for isa in kernels() {
        golden("paper", isa);
    }
}

/// The 100 held-out demo scenes (models/scenes/demo.safetensors), preset `balanced`, the
/// manifest's default K and M. The scenes carry the fine features (models/README.md §16); a
/// coarse model reads each token's first `d_image` of them.
fn held_out(m: &evadrive_engine::Manifest) -> Vec<SceneRequest> {
    use safetensors::SafeTensors;
    let bytes = std::fs::read(common::repo().join("models/scenes/demo.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let f32s = |name: &str| -> Vec<f32> {
        st.tensor(name)
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    };
    let w = m.presets["balanced"].map(|x| x as f32);
    (0..100)
        .map(|s| SceneRequest {
            ego_status: f32s(&format!("scene.{s}.ego_status")),
            history: f32s(&format!("scene.{s}.history")),
            image_features: {
                let all = f32s(&format!("scene.{s}.image_features"));
                let width = all.len() / m.n_image_tokens;
                all.chunks_exact(width)
                    .flat_map(|token| token[..m.d_image].to_vec())
                    .collect()
            },
            preference: w,
            iterations: m.default_iterations,
            guidance: m.default_guidance,
            seed: 1000 + s as u64,
        })
        .collect()
}

/// How often bf16 answers float32's plan (and its index, and the same final front) on the
/// held-out scenes: the served gather demo (its gather branch runs in f32; demo-v5, the same
/// critic before stage 5, measured 98/100 plans within 0.25 m, index 96/100) and the coarse
/// demo-v4 (98/100, index 94/100); the bound is 95.
#[test]
fn held_out_agreement_with_f32() {
    for model in ["demo", "previous/demo-v4"] {
        agreement(model, 95);
    }
}

fn agreement(model: &str, min_close: usize) {
    let f32_engine = Engine::load(common::model_dir(model), BackendKind::Cpu).unwrap();
    let reqs = held_out(f32_engine.manifest());
    let want = f32_engine.plan_requests(&reqs).unwrap();
    for isa in kernels() {
        let got = engine(model, isa).plan_requests(&reqs).unwrap();
        let finals = got
            .iter()
            .zip(&want)
            .filter(|(a, b)| a.final_index == b.final_index)
            .count();
        let fronts = got
            .iter()
            .zip(&want)
            .filter(|(a, b)| a.rounds.last().map(|r| &r.front) == b.rounds.last().map(|r| &r.front))
            .count();
        let worst_traj = got
            .iter()
            .zip(&want)
            .filter(|(a, b)| a.final_index == b.final_index)
            .map(|(a, b)| {
                let r: Vec<f64> = b.trajectory.iter().map(|&v| v as f64).collect();
                rel_err(&a.trajectory, &r)
            })
            .fold(0.0, f64::max);
        // The answer a caller drives: format 3's steps (models/README.md §6 step 2) leave near
        // copies of one plan with near-equal rewards, so the index may differ where the plan
        // does not (demo: index 94/100, plan within 0.25 m 98/100; format 2's loop 99 and 97).
        let close = got
            .iter()
            .zip(&want)
            .filter(|(a, b)| {
                let apart = a
                    .trajectory
                    .chunks_exact(3)
                    .zip(b.trajectory.chunks_exact(3));
                apart
                    .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
                    .fold(0.0, f32::max)
                    < 0.25
            })
            .count();
        eprintln!(
            "{model} held-out, bf16 {}: final index as float32's in {finals}/100 scenes, last front \
             in {fronts}/100; worst trajectory relative error where the index agrees {worst_traj:.1e}; \
             answer within 0.25 m of float32's in {close}/100",
            isa.label()
        );
        assert!(
            close >= min_close,
            "{model} {}: answer within 0.25 m of float32's in {close}/100",
            isa.label()
        );
    }
}

fn invariance(config: &str, isa: Isa) {
    let e = engine(config, isa);
    let m = e.manifest().clone();
    let target = common::synthetic_request(&m, 7, 3, m.default_guidance);
    let mut batch: Vec<SceneRequest> = (0..9u64)
        .map(|i| {
            let k = 1 + (i as usize * 5) % m.max_iterations;
            common::synthetic_request(&m, 100 + i, k, 1 + (i as usize * 11) % m.n_candidates)
        })
        .collect();
    batch[4] = target.clone();
    let alone = e.plan_requests(std::slice::from_ref(&target)).unwrap();
    let mixed = e.plan_requests(&batch).unwrap();
    assert_eq!(
        alone[0],
        mixed[4],
        "{config} {}: alone vs. in a batch",
        isa.label()
    );
    let again = e.plan_requests(&batch).unwrap();
    assert_eq!(again, mixed, "{config} {}: not deterministic", isa.label());
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| e.plan_requests(&batch).unwrap());
    assert_eq!(
        one_thread,
        mixed,
        "{config} {}: 1 thread vs. the pool",
        isa.label()
    );
}

#[test]
fn batch_invariance_and_determinism() {
    for isa in kernels() {
        invariance("tiny", isa);
        invariance("paper", isa);
        invariance("gathered", isa);
    }
}

fn plan_all(e: &Engine, config: &str) -> Vec<SceneResult> {
    let m = e.manifest().clone();
    let reqs: Vec<_> = (0..3u64)
        .map(|s| common::synthetic_request(&m, 300 + s, 2, m.default_guidance))
        .collect();
    let _ = config;
    e.plan_requests(&reqs).unwrap()
}

/// Forcing the fallback: the bf16 mode without a bf16 kernel is the float32 mode, bit for bit,
/// and says so; a forced kernel the machine lacks falls back to the next one down.
#[test]
fn forced_fallback() {
    let f32_engine = Engine::load(common::model_dir("paper"), BackendKind::Cpu).unwrap();
    assert_eq!(f32_engine.adapter(), "cpu");
    let fallback = engine("paper", Isa::F32);
    assert_eq!(fallback.adapter(), "cpu bf16 f32-fallback");
    assert_eq!(plan_all(&fallback, "paper"), plan_all(&f32_engine, "paper"));

    // The variable as an operator sets it (this test alone reads it in this binary).
    let model = Model::load(common::model_dir("paper")).unwrap();
    for (value, want) in [
        ("f32", Isa::F32),
        ("emulated", Isa::Emulated),
        ("avx512bf16", Isa::Avx512Bf16.or_fallback()),
        ("amx", Isa::Amx.or_fallback()),
    ] {
        std::env::set_var("EVADRIVE_CPU_ISA", value);
        let e = Engine::from_model_with(&model, BackendKind::Cpu, Precision::Bf16).unwrap();
        std::env::remove_var("EVADRIVE_CPU_ISA");
        assert_eq!(e.adapter(), format!("cpu bf16 {}", want.label()), "{value}");
        eprintln!("EVADRIVE_CPU_ISA={value}: {}", e.adapter());
    }
    // Without AVX512-BF16 a forced avx512bf16 is the float32 path.
    if !caps().avx512bf16 {
        assert_eq!(Isa::Avx512Bf16.or_fallback(), Isa::F32);
    }
    if !caps().amx {
        assert_ne!(Isa::Amx.or_fallback(), Isa::Amx);
    }
    // bf16 is a CPU mode.
    assert!(Engine::from_model_with(&model, BackendKind::WgpuSoftware, Precision::Bf16).is_err());
}
