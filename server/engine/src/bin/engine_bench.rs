//! engine-bench: per-scene planning time at the paper configuration, FLOPs per scene from the
//! configuration, achieved GFLOP/s against the GEMM kernel's own rate on the head's layer
//! shapes (measured in the same run), and, given the PyTorch reference's JSON, the speed-up.
//!
//!     cargo run --release -p evadrive-engine --bin engine-bench -- --model models/paper \
//!         [--batches 1,8,32] [--iterations 1,2,3,4] [--min-time 0.5] [--sweeps 2] [--json OUT] \
//!         [--precision f32,bf16] [--torch TORCH.json --markdown BENCH.md]
//!
//! `--precision` lists the CPU backend's modes to time, all in this run (the bf16 mode's kernel
//! is the best the machine has, or `EVADRIVE_CPU_ISA`'s); PyTorch JSONs are matched by their
//! `dtype` (float32 for f32, bfloat16 autocast for bf16).

#[path = "shared/flops.rs"]
mod flops;
#[path = "shared/request.rs"]
mod request;
#[path = "shared/timing.rs"]
mod timing;

use evadrive_engine::backend::cpu::bf16;
use evadrive_engine::{BackendKind, Engine, Model, Precision, SceneRequest};
use flops::flops;
use rayon::prelude::*;
use request::request;
use timing::{loadavg, time_it};

struct Args {
    model: String,
    batches: Vec<usize>,
    iterations: Vec<usize>,
    min_time: f64,
    sweeps: usize,
    json: Option<String>,
    torch: Vec<String>,
    markdown: Option<String>,
    precisions: Vec<Precision>,
}

fn args() -> Args {
    let mut a = Args {
        model: "models/paper".into(),
        batches: vec![1, 8, 32],
        iterations: vec![1, 2, 3, 4],
        min_time: 0.5,
        sweeps: 2,
        json: None,
        torch: Vec::new(),
        markdown: None,
        precisions: vec![Precision::F32],
    };
    let list = |s: &str| {
        s.split(',')
            .map(|x| x.parse().expect("integer list"))
            .collect()
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "--help" || flag == "-h" {
            print!("{USAGE}");
            std::process::exit(0);
        }
        let v = it
            .next()
            .unwrap_or_else(|| usage_error(&format!("{flag} needs a value")));
        match flag.as_str() {
            "--model" => a.model = v,
            "--batches" => a.batches = list(&v),
            "--iterations" => a.iterations = list(&v),
            "--min-time" => a.min_time = v.parse().unwrap(),
            "--sweeps" => a.sweeps = v.parse().unwrap(),
            "--json" => a.json = Some(v),
            "--torch" => a.torch.push(v),
            "--markdown" => a.markdown = Some(v),
            "--precision" => {
                a.precisions = v
                    .split(',')
                    .map(|x| x.parse().expect("f32 or bf16"))
                    .collect()
            }
            f => usage_error(&format!("unknown flag {f}")),
        }
    }
    a
}

const USAGE: &str =
    "engine-bench: per-scene planning time of the CPU backend, its GFLOP/s and its \
share of faer's GEMM rate measured in the same run

usage: engine-bench [--model DIR (models/paper)] [--batches 1,8,32] [--iterations 1,2,3,4]
                    [--min-time 0.5] [--sweeps 2] [--precision f32,bf16] [--json OUT]
                    [--torch TORCH.json ...] [--markdown BENCH.md]
";

fn usage_error(msg: &str) -> ! {
    eprint!("engine-bench: {msg}\n\n{USAGE}");
    std::process::exit(2)
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// faer's rate on `[m, k] x [k, n]` (row-major activations, `W^T` as stored), all cores: one
/// product split by faer (`Par::rayon`), and one sequential product per core (the engine's way).
fn gemm_rate(m: usize, k: usize, n: usize, min_time: f64) -> (f64, f64) {
    use faer::linalg::matmul::matmul;
    use faer::{Accum, MatMut, MatRef, Par};
    let threads = rayon::current_num_threads();
    let a = vec![0.5f32; m * k];
    let w = vec![0.25f32; n * k];
    let run = |dst: &mut [f32], par: Par| {
        matmul(
            MatMut::from_row_major_slice_mut(dst, m, n),
            Accum::Replace,
            MatRef::from_row_major_slice(&a, m, k),
            MatRef::from_row_major_slice(&w, n, k).transpose(),
            1.0,
            par,
        )
    };
    let mut dst = vec![0.0f32; m * n];
    let t = time_it(min_time / 4.0, || run(&mut dst, Par::rayon(threads)));
    let split = 2.0 * (m * n * k) as f64 / t / 1e9;
    let mut dsts: Vec<Vec<f32>> = (0..threads).map(|_| vec![0.0f32; m * n]).collect();
    let t = time_it(min_time / 4.0, || {
        dsts.par_iter_mut().for_each(|d| run(d, Par::Seq))
    });
    let per_core = 2.0 * (threads * m * n * k) as f64 / t / 1e9;
    (split, per_core)
}

/// The bf16 kernel's rate on `[m, k] x [k, n]` (weights packed once, activations rounded to
/// bfloat16 in every call, as the engine runs it), one sequential product per core.
fn bf16_gemm_rate(isa: bf16::Isa, m: usize, k: usize, n: usize, min_time: f64) -> f64 {
    let threads = rayon::current_num_threads();
    let a = vec![0.5f32; m * k];
    let w = vec![0.25f32; n * k];
    let b = bf16::PackedB::from_weight(&w, k, n, isa).expect("a bf16 kernel");
    let mut dsts: Vec<Vec<f32>> = (0..threads).map(|_| vec![0.0f32; m * n]).collect();
    let t = time_it(min_time / 4.0, || {
        dsts.par_iter_mut()
            .for_each(|d| bf16::gemm(d, n, &a, m, k, &b))
    });
    2.0 * (threads * m * n * k) as f64 / t / 1e9
}

const NOTES: &str = "
Targets (issue 3) at K = 2, batch 8: >= 60% of the GEMM rate, >= 1.5x PyTorch; batch-1 K = 2
within 1.3x of the per-scene time at batch 8 (last column).

Notes:
- The GEMM rate is faer 0.24's `matmul` (AVX-512 kernels on this machine) on the head's
  layer shapes, both as one product split over the cores and as one sequential product per core
  (how the engine runs them); the reference is the better of the two per shape.
- faer 0.24.4 bug worked around: `MatMut::from_row_major_slice_with_stride_mut` swaps the two
  strides (it builds a column-major view of a row-major slice), so products through it write out
  of bounds (seen as heap corruption / SIGSEGV in the AVX-512 micro-kernels). The engine builds its
  views with `from_raw_parts` after its own bounds check.
- Work split: each scene's 64 candidates run as 4 blocks of 16 (128 query rows), each block start
  to finish on one core with sequential products; rayon spreads (scene, block) pairs. Shapes are
  fixed by the model, so results are bit-identical whatever the batch or thread count.
- What keeps the engine below the GEMM rate: the attention products have a 32-wide inner
  dimension (scores `Q_j K_j^T`) or output (`P V_j`), which the kernels run well below peak; about
  3.3 M softmax exponentials per scene and round; layer norms; and the remainder tiles of faer's
  96-row micro-kernel on 256-wide outputs (256 = 96 + 96 + 64). Weights are stored transposed
  and shared keys transposed per request, so the layer products run without packing.
- Variance: when other jobs share the 2 vCPUs, the GEMM reference of a run has ranged from 185
  to 322 GFLOP/s in one day (412 quiet), so compare numbers only within one run.
  PyTorch's OpenMP threads suffer far more than rayon's work stealing when another process takes
  a core (batch 1, K = 1: 32 ms in a quiet moment earlier, much slower in a loaded one), so its
  K != 2 points, measured once, are pessimistic; the K = 2 points are the best of two runs.
- PyTorch numbers come from `python -m evadrive.bench_reference` (the reference module in float32,
  `torch.set_num_threads(2)`; `--dtype bfloat16`: the same module under
  `torch.autocast(\"cpu\", torch.bfloat16)`), run by `bench.sh` on the same machine just before
  the Rust run; each precision is compared with PyTorch in the same dtype.
- bf16 (issue 15, models/README.md §18): layer products in bfloat16 with float32 accumulation on
  AMX tiles (`asm!` micro-kernels: 32 x 32 output blocks, four accumulator tiles) or AVX512-BF16
  (`vdpbf16ps`, 8 x 32 blocks), weights packed once at load; on a CPU with neither the mode is
  the float32 path (`f32-fallback`). `EVADRIVE_CPU_ISA=emulated` times the portable kernel with
  the same arithmetic, which is a correctness tool (plain scalar float32), not a fast path. The
  bf16 GEMM column includes rounding the activations to bfloat16 in every product, as the engine
  runs it. Chosen over oneDNN (`libdnnl-dev` behind a feature): no C++ dependency in the static
  binary and the container, and a fixed summation order we control (batch invariance); the two
  were not measured against each other on AMX hardware (the machine this table was made on has
  none, see Machine above).
";

struct Point {
    precision: Precision,
    batch: usize,
    k: usize,
    ms_scene: f64,
    gflops: f64,
}

fn main() {
    let a = args();
    let load_before = loadavg();
    let model = Model::load(&a.model).expect("model");
    let engines: Vec<(Precision, Engine)> = a
        .precisions
        .iter()
        .map(|&p| {
            let e = Engine::from_model_with(&model, BackendKind::Cpu, p).expect("engine");
            (p, e)
        })
        .collect();
    let m = engines[0].1.manifest().clone();
    let threads = rayon::current_num_threads();
    let cpu = cpu_model();
    println!("machine: {cpu}, {threads} threads (rayon)");
    let caps = bf16::caps();
    let isa = bf16::select();
    println!(
        "bf16 units: amx {} ({}), avx512-bf16 {}; bf16 kernel: {}",
        caps.amx,
        if caps.amx { "granted" } else { caps.amx_note },
        caps.avx512bf16,
        isa.label()
    );
    for (p, e) in &engines {
        println!(
            "precision {}: backend {} ({})",
            p.label(),
            e.backend_name(),
            e.adapter()
        );
    }
    let bf16_isa =
        (a.precisions.contains(&Precision::Bf16) && isa != bf16::Isa::F32).then_some(isa);

    // Each sweep measures the GEMM shapes, then every point; the machine is shared, so the
    // sweeps spread each point over time and the best of them is kept (fastest time, best rate).
    let shapes = [(512, 256, 256), (512, 256, 1024), (512, 1024, 256)];
    // (m, k, n, faer split, faer per core, bf16 kernel per core)
    let mut gemm_rows: Vec<(usize, usize, usize, f64, f64, f64)> = shapes
        .iter()
        .map(|&(mm, k, n)| (mm, k, n, 0.0, 0.0, 0.0))
        .collect();
    let (once, per_round) = flops(&m);
    let mut grid: Vec<(usize, usize, usize)> = Vec::new();
    for e in 0..engines.len() {
        for &b in &a.batches {
            for &k in &a.iterations {
                grid.push((e, b, k));
            }
        }
    }
    let mut best = vec![f64::INFINITY; grid.len()];
    for sweep in 0..a.sweeps {
        for row in gemm_rows.iter_mut() {
            let (split, per_core) = gemm_rate(row.0, row.1, row.2, a.min_time);
            println!(
                "sweep {sweep} gemm {}x{}x{}: {split:.1} GFLOP/s (one product, {threads} threads), \
                 {per_core:.1} GFLOP/s (one per core)",
                row.0, row.1, row.2
            );
            row.3 = row.3.max(split);
            row.4 = row.4.max(per_core);
            if let Some(isa) = bf16_isa {
                let r = bf16_gemm_rate(isa, row.0, row.1, row.2, a.min_time);
                println!(
                    "sweep {sweep} bf16 gemm {}x{}x{} ({}): {r:.1} GFLOP/s (one per core)",
                    row.0,
                    row.1,
                    row.2,
                    isa.label()
                );
                row.5 = row.5.max(r);
            }
        }
        for (i, &(e, b, k)) in grid.iter().enumerate() {
            let (p, engine) = &engines[e];
            let reqs: Vec<SceneRequest> = (0..b).map(|s| request(&m, s, k)).collect();
            let scenes = engine.validate_all(reqs).expect("valid");
            let t = time_it(a.min_time, || {
                engine.plan(&scenes).expect("no device fault");
            });
            best[i] = best[i].min(t);
            println!(
                "sweep {sweep} {:4} batch {b:3}  K {k}  {:8.2} ms/scene",
                p.label(),
                t * 1e3 / b as f64
            );
        }
    }
    // The reference rate: the better way to run the head's shapes on all cores.
    let gemm_ref = gemm_rows.iter().map(|r| r.3.max(r.4)).sum::<f64>() / gemm_rows.len() as f64;
    let points: Vec<Point> = grid
        .iter()
        .zip(&best)
        .map(|(&(e, b, k), &t)| {
            let gflops = (once + k as f64 * per_round) * b as f64 / t / 1e9;
            let precision = engines[e].0;
            println!(
                "best {:4} batch {b:3}  K {k}  {:8.2} ms/scene  {gflops:6.1} GFLOP/s  {:5.1}% of faer f32 GEMM",
                precision.label(),
                t * 1e3 / b as f64,
                100.0 * gflops / gemm_ref
            );
            Point {
                precision,
                batch: b,
                k,
                ms_scene: t * 1e3 / b as f64,
                gflops,
            }
        })
        .collect();

    let load_after = loadavg();
    // Several PyTorch runs (bench.sh runs it before and after this one): per point, the fastest.
    let torch: Vec<serde_json::Value> = a
        .torch
        .iter()
        .map(|p| {
            serde_json::from_str(&std::fs::read_to_string(p).expect("torch json")).expect("json")
        })
        .collect();
    let torch_dtype = |p: Precision| match p {
        Precision::F32 => "float32",
        Precision::Bf16 => "bfloat16",
    };
    let torch_ms = |p: Precision, b: usize, k: usize| -> Option<f64> {
        torch
            .iter()
            .filter(|t| t["dtype"].as_str().unwrap_or("float32") == torch_dtype(p))
            .filter_map(|t| {
                t["points"].as_array()?.iter().find_map(|p| {
                    (p["batch"].as_u64()? == b as u64 && p["iterations"].as_u64()? == k as u64)
                        .then(|| Some(p["ms_min"].as_f64()? / b as f64))
                        .flatten()
                })
            })
            .reduce(f64::min)
    };
    let ms = |pr: Precision, b: usize, k: usize| {
        points
            .iter()
            .find(|p| p.precision == pr && p.batch == b && p.k == k)
            .map(|p| p.ms_scene)
    };
    // The issue-15 ratios at K = 2, batch 8, from this run.
    let summary = match (ms(Precision::F32, 8, 2), ms(Precision::Bf16, 8, 2)) {
        (Some(f), Some(h)) => {
            let torch_bf16 = torch_ms(Precision::Bf16, 8, 2);
            let line = format!(
                "K = 2, batch 8: bf16 {h:.2} ms/scene, f32 {f:.2} ms/scene: bf16 is {:.2}x f32; \
                 PyTorch bf16 autocast {}: bf16 is {}; bf16 batch 1 / batch 8 per scene {}",
                f / h,
                torch_bf16.map_or("-".into(), |t| format!("{t:.2} ms/scene")),
                torch_bf16.map_or("-".into(), |t| format!("{:.2}x PyTorch", t / h)),
                ms(Precision::Bf16, 1, 2).map_or("-".into(), |b1| format!("{:.2}", b1 / h))
            );
            println!("{line}");
            Some(line)
        }
        _ => None,
    };

    if let Some(path) = &a.json {
        let pts: Vec<serde_json::Value> = points
            .iter()
            .map(|p| serde_json::json!({"precision": p.precision.label(), "batch": p.batch, "iterations": p.k, "ms_per_scene": p.ms_scene, "gflops": p.gflops}))
            .collect();
        let v = serde_json::json!({"implementation": "evadrive-engine cpu", "cpu": cpu, "threads": threads,
            "bf16_kernel": bf16_isa.map(|i| i.label()), "gemm_gflops": gemm_ref, "flops_once": once, "flops_per_round": per_round, "points": pts});
        std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).expect("write json");
    }

    if let Some(path) = &a.markdown {
        let mut md = String::new();
        md.push_str("# evadrive-engine CPU benchmark (paper configuration)\n\n");
        md.push_str("Reproduce: `server/engine/bench.sh` (runs the PyTorch reference, then this table).\n\n");
        md.push_str(&format!(
            "Machine: {cpu}, {threads} threads (rayon; PyTorch with `--threads {}`); precisions {}; \
             bf16 units: AMX: {}; AVX512-BF16: {}; bf16 kernel `{}`.\n\n",
            torch
                .first()
                .and_then(|t| t["threads"].as_u64())
                .unwrap_or(0),
            a.precisions
                .iter()
                .map(|p| p.label())
                .collect::<Vec<_>>()
                .join(", "),
            if caps.amx { "yes" } else { caps.amx_note },
            if caps.avx512bf16 { "yes" } else { "no" },
            isa.label()
        ));
        if let Some(line) = &summary {
            md.push_str(&format!("**{line}.**\n\n"));
        }
        md.push_str(&format!(
            "Load average (1, 5, 15 min) before / after the Rust run: {load_before} / {load_after}. \
             Times are the fastest repetition over two sweeps (Rust; GEMM rates the best of the sweeps) and the fastest `ms_min` over the PyTorch runs (PyTorch ran before and, for K = 2, again after the Rust run), which keeps another process's burst out of them; the load averages say how quiet the machine was.\n\n"
        ));
        md.push_str(&format!(
            "FLOPs per scene (what the engine executes, multiply-add = 2): {:.3} GFLOP once per request + \
             {:.3} GFLOP per round (formula in `src/bin/engine_bench.rs::flops`).\n\n",
            once / 1e9,
            per_round / 1e9
        ));
        let torch_gemm = |dtype: &str, mm: usize, k: usize, n: usize| -> String {
            torch
                .iter()
                .filter(|t| t["dtype"].as_str() == Some(dtype))
                .filter_map(|t| {
                    t["gemm"].as_array()?.iter().find_map(|g| {
                        (g["m"].as_u64()? == mm as u64
                            && g["k"].as_u64()? == k as u64
                            && g["n"].as_u64()? == n as u64)
                            .then(|| g["gflops"].as_f64())
                            .flatten()
                    })
                })
                .reduce(f64::max)
                .map_or("-".into(), |g| format!("{g:.1} GFLOP/s"))
        };
        md.push_str(&format!(
            "GEMM rate (same run, all cores; bf16 kernel `{}`; PyTorch `torch.matmul` from its JSON):\n\n\
             | shape m x k x n | faer f32, one product split | faer f32, one per core | bf16 kernel, one per core | torch f32 | torch bf16 |\n|---|---|---|---|---|---|\n",
            bf16_isa.map_or("none", |i| i.label())
        ));
        for (mm, k, n, s, p, h) in &gemm_rows {
            md.push_str(&format!(
                "| {mm} x {k} x {n} | {s:.1} GFLOP/s | {p:.1} GFLOP/s | {} | {} | {} |\n",
                if *h > 0.0 {
                    format!("{h:.1} GFLOP/s")
                } else {
                    "-".into()
                },
                torch_gemm("float32", *mm, *k, *n),
                torch_gemm("bfloat16", *mm, *k, *n),
            ));
        }
        md.push_str(&format!(
            "\nReference GEMM rate (mean of the better column): **{gemm_ref:.1} GFLOP/s**.\n\n"
        ));
        md.push_str("| precision | batch | K | Rust ms/scene | GFLOP/s | % of faer f32 GEMM | torch ms/scene (same dtype) | speed-up | batch-1 / batch-8 per scene |\n|---|---|---|---|---|---|---|---|---|\n");
        for p in &points {
            let t = torch_ms(p.precision, p.batch, p.k);
            let ratio = match (ms(p.precision, 1, p.k), ms(p.precision, 8, p.k)) {
                (Some(b1), Some(b8)) if p.batch == 1 => format!("{:.2}", b1 / b8),
                _ => String::new(),
            };
            md.push_str(&format!(
                "| {} | {} | {} | {:.2} | {:.1} | {:.0}% | {} | {} | {} |\n",
                p.precision.label(),
                p.batch,
                p.k,
                p.ms_scene,
                p.gflops,
                100.0 * p.gflops / gemm_ref,
                t.map_or("-".into(), |t| format!("{t:.2}")),
                t.map_or("-".into(), |t| format!("{:.2}x", t / p.ms_scene)),
                ratio
            ));
        }
        md.push_str(NOTES);
        std::fs::write(path, md).expect("write markdown");
        println!("wrote {path}");
    }
}
