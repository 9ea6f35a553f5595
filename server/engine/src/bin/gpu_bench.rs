//! gpu-bench: the wgpu backend's whole-batch planning time (K rounds in one submission), per
//! configuration, K and batch size: ms per batch, scenes/s, achieved FLOP/s against the same
//! adapter's measured FP32 GEMM rate (this backend's GEMM kernel on a large square product),
//! and the Pareto step's share of the time (from extra copies of its dispatch, which is
//! idempotent: share = (t_with_extra - t) / extra / t).
//!
//!     cargo run --release -p evadrive-engine --bin gpu-bench -- --model models/paper \
//!         [--batches 1,8,32,64,128,256] [--iterations 1,2,3,4] [--min-time 1] [--cpu] \
//!         [--markdown OUT.md] [--allow-software]
//!
//! A software adapter (lavapipe) is refused unless `--allow-software`: on a GPU machine whose
//! container lacks the vendor's Vulkan driver the numbers would be lavapipe's. The adapter is
//! printed first.
//!
//! `--host` measures instead the host side of each call (everything before the wait for the
//! device and after it), bytes uploaded, and dispatches, passes and copies per round, with every
//! dispatch encoded empty (zero workgroups) so that a software adapter need not run the
//! arithmetic; `--host-compute` the same with the arithmetic.

#[path = "shared/flops.rs"]
mod flops;
#[path = "shared/request.rs"]
mod request;

use evadrive_engine::backend::wgpu::{
    context::AdapterPolicy, lab::KernelLab, CallStats, PlanOptions, WgpuBackend,
};
use evadrive_engine::loop_params::LoopParams;
use evadrive_engine::{BackendKind, Engine, Model, SceneRequest};
use request::request;
use std::fmt::Write;
use std::time::Instant;

fn list(s: &str) -> Vec<usize> {
    s.split(',')
        .map(|x| x.parse().expect("integer list"))
        .collect()
}

/// Fastest of at least 3 timed calls after a warm-up, up to `min_time` seconds.
fn time_it(min_time: f64, mut f: impl FnMut()) -> f64 {
    f();
    let (mut best, mut n, start) = (f64::INFINITY, 0, Instant::now());
    while n < 3 || (start.elapsed().as_secs_f64() < min_time && n < 100) {
        let t = Instant::now();
        f();
        best = best.min(t.elapsed().as_secs_f64());
        n += 1;
    }
    best
}

const USAGE: &str = "gpu-bench: per-scene planning time of the wgpu backend against the adapter's \
GEMM rate (and the CPU backend with --cpu)

usage: gpu-bench [--model DIR (models/paper)] [--batches 1,8,32,64,128,256] [--iterations 1,2,3,4]
                 [--min-time 1.0] [--markdown OUT] [--cpu] [--host | --host-compute]
                 [--allow-software]
";

fn usage_error(msg: &str) -> ! {
    eprint!("gpu-bench: {msg}\n\n{USAGE}");
    std::process::exit(2)
}

fn main() {
    let (mut model_dir, mut batches, mut ks) = (
        "models/paper".to_string(),
        list("1,8,32,64,128,256"),
        list("1,2,3,4"),
    );
    let (mut min_time, mut cpu, mut markdown) = (1.0f64, false, None::<String>);
    let mut host = None::<bool>;
    let mut software = false;
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        match flag.as_str() {
            "--help" | "-h" => {
                print!("{USAGE}");
                std::process::exit(0);
            }
            "--cpu" => cpu = true,
            "--host" => host = Some(false),
            "--host-compute" => host = Some(true),
            "--allow-software" => software = true,
            _ => {}
        }
        if matches!(
            flag.as_str(),
            "--cpu" | "--host" | "--host-compute" | "--allow-software"
        ) {
            continue;
        }
        let v = it
            .next()
            .unwrap_or_else(|| usage_error(&format!("{flag} needs a value")));
        match flag.as_str() {
            "--model" => model_dir = v,
            "--batches" => batches = list(&v),
            "--iterations" => ks = list(&v),
            "--min-time" => min_time = v.parse().unwrap(),
            "--markdown" => markdown = Some(v),
            f => usage_error(&format!("unknown flag {f}")),
        }
    }
    let model = Model::load(&model_dir).expect("model");
    let m = model.manifest.clone();
    let policy = if software {
        AdapterPolicy::Any
    } else {
        AdapterPolicy::NoSoftware
    };
    let gpu = WgpuBackend::new(&model, policy).unwrap_or_else(|e| {
        eprintln!("gpu-bench: {e}");
        std::process::exit(2)
    });
    let adapter = gpu.adapter().to_string();
    eprintln!("gpu-bench: adapter {adapter}");
    let params = LoopParams::new(&model);
    if let Some(compute) = host {
        host_table(
            &gpu, &params, &m, &batches, &ks, min_time, compute, markdown,
        );
        return;
    }
    let cpu_engine = cpu.then(|| Engine::from_model(&model, BackendKind::Cpu).unwrap());

    // The adapter's FP32 rate: this backend's GEMM on a product big enough to fill it.
    let lab = KernelLab::with_policy(policy).expect("kernel lab");
    let software = adapter.contains("(Cpu");
    let (gm, gk, gn) = if software {
        (512, 256, 256)
    } else {
        (8192, 1024, 1024)
    };
    let t = lab.time_gemm(gm, gk, gn, if software { 3 } else { 20 });
    let peak = 2.0 * (gm * gk * gn) as f64 / t;
    drop(lab);

    let (once, per_round) = flops::flops(&m);
    let mut out = String::new();
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    writeln!(
        out,
        "adapter: {adapter}; model {}; FP32 GEMM ({gm}x{gk}x{gn}, this backend's kernel): {:.1} \
         GFLOP/s; load average at start: {}",
        m.name,
        peak / 1e9,
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    )
    .unwrap();
    writeln!(out).unwrap();
    let cpu_col = if cpu { " cpu-faer ms |" } else { "" };
    writeln!(
        out,
        "| K | batch | ms/batch | scenes/s | GFLOP/s | % of GEMM rate | Pareto share |{cpu_col}"
    )
    .unwrap();
    writeln!(
        out,
        "|---|---|---|---|---|---|---|{}",
        if cpu { "---|" } else { "" }
    )
    .unwrap();
    print!("{out}");
    for &k in &ks {
        for &b in &batches {
            let reqs: Vec<SceneRequest> = (0..b).map(|s| request(&m, s, k)).collect();
            let reqs = evadrive_engine::validation::validate_all(&m, reqs).expect("valid");
            let t0 = time_it(min_time, || {
                gpu.plan(&params, &reqs).expect("no device fault");
            });
            let extra = 8;
            let t1 = time_it(min_time / 2.0, || {
                gpu.plan_profiled(&params, &reqs, extra)
                    .expect("no device fault");
            });
            let share = ((t1 - t0) / extra as f64 / t0).clamp(0.0, 1.0);
            let fl = b as f64 * (once + k as f64 * per_round);
            let cpu_ms = cpu_engine.as_ref().map(|e| {
                format!(
                    " {:.2} |",
                    1e3 * time_it(min_time, || {
                        e.plan(&reqs).unwrap();
                    })
                )
            });
            let line = format!(
                "| {k} | {b} | {:.2} | {:.0} | {:.1} | {:.0}% | {:.1}% |{}",
                t0 * 1e3,
                b as f64 / t0,
                fl / t0 / 1e9,
                100.0 * fl / t0 / peak,
                100.0 * share,
                cpu_ms.unwrap_or_default()
            );
            println!("{line}");
            writeln!(out, "{line}").unwrap();
        }
    }
    if let Some(path) = markdown {
        std::fs::write(path, out).expect("markdown");
    }
}

/// The host side of a call per K and batch: the call with the least host time among at least
/// 3 after a warm-up (up to `min_time` seconds).
#[allow(clippy::too_many_arguments)]
fn host_table(
    gpu: &WgpuBackend,
    params: &LoopParams,
    m: &evadrive_engine::Manifest,
    batches: &[usize],
    ks: &[usize],
    min_time: f64,
    compute: bool,
    markdown: Option<String>,
) {
    let opts = PlanOptions {
        pareto_repeat: 0,
        skip_compute: !compute,
    };
    let mut out = String::new();
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    writeln!(
        out,
        "adapter: {}; model {}; {}; load average at start: {}",
        gpu.adapter(),
        m.name,
        if compute {
            "with the device's arithmetic"
        } else {
            "dispatches encoded empty (host work only)"
        },
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    )
    .unwrap();
    writeln!(out).unwrap();
    writeln!(
        out,
        "| K | batch | host ms | before wait | after wait | wait ms | MiB uploaded | MiB read | \
         chunks | submits | dispatches/round | passes/round | copies/round | \
         encode dispatches/passes |"
    )
    .unwrap();
    writeln!(
        out,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    .unwrap();
    print!("{out}");
    for &k in ks {
        for &b in batches {
            let reqs: Vec<SceneRequest> = (0..b).map(|s| request(m, s, k)).collect();
            let reqs = evadrive_engine::validation::validate_all(m, reqs).expect("valid");
            let call = || {
                let (r, st) = gpu.plan_with_stats(params, &reqs, opts);
                r.expect("no device fault");
                st
            };
            call();
            let (mut best, mut n, start) = (None::<CallStats>, 0, Instant::now());
            while n < 3 || (start.elapsed().as_secs_f64() < min_time && n < 50) {
                let st = call();
                if best.as_ref().is_none_or(|b| st.host() < b.host()) {
                    best = Some(st);
                }
                n += 1;
            }
            let st = best.expect("timed");
            let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
            let per_round =
                |f: &dyn Fn(&evadrive_engine::backend::wgpu::pipelines::OpCounts) -> usize| {
                    st.round_ops
                        .iter()
                        .map(|c| f(c).to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                };
            let line = format!(
                "| {k} | {b} | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} | {:.3} | {} | {} | {} | {} | {} | {}/{} |",
                ms(st.host()),
                ms(st.host_before_wait),
                ms(st.host_after_wait),
                ms(st.wait),
                st.bytes_uploaded as f64 / (1 << 20) as f64,
                st.bytes_read as f64 / (1 << 20) as f64,
                st.chunks,
                st.submits,
                per_round(&|c| c.dispatches),
                per_round(&|c| c.passes),
                per_round(&|c| c.copies),
                st.encode_ops.dispatches,
                st.encode_ops.passes,
            );
            println!("{line}");
            writeln!(out, "{line}").unwrap();
        }
    }
    if let Some(path) = markdown {
        std::fs::write(path, out).expect("markdown");
    }
}
