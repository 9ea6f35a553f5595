//! scaling-bench: how the CPU backend's cost grows with batch, K and N, from one run, for the
//! models a user sizes a deployment with (the demo's N = 20 and the paper's N = 64), and what
//! skipping the elite copies saves (the same loop with it off, timed alternately in the run).
//!
//!     cargo run --release -p evadrive-engine --bin scaling-bench -- \
//!         --models models/demo,models/paper --batches 1,2,4,8,16,32,64 --iterations 1,2,3,4 \
//!         --markdown server/engine/BENCH-SCALING.md --svg server/engine/bench-scaling.svg \
//!         --json server/engine/bench-scaling.json
//!
//! Times are the fastest of repeated calls (after one warm-up) in each of `--sweeps` sweeps,
//! the best sweep kept: the machine may be shared, the minimum is the least disturbed.

#[path = "shared/request.rs"]
mod request;
#[path = "shared/scaling_plot.rs"]
mod scaling_plot;
#[path = "shared/timing.rs"]
mod timing;

use evadrive_engine::{BackendKind, Engine, Loop, Model, SceneRequest};
use request::request;
use std::time::Instant;
use timing::{loadavg, time_it};

const USAGE: &str = "scaling-bench: CPU ms/scene against batch, K and N from one run, and the \
elite copies' saving

usage: scaling-bench [--models models/demo,models/paper] [--batches 1,2,4,8,16,32,64]
                     [--iterations 1,2,3,4] [--min-time 0.3] [--sweeps 2]
                     [--ab-batch 8] [--ab-iterations 2,4] [--ab-trials 40]
                     [--markdown OUT.md] [--svg OUT.svg] [--json OUT.json]
                     [--replot RUN.json --svg OUT.svg]   (redraw a run's plot, no measuring)
";

struct Args {
    models: Vec<String>,
    batches: Vec<usize>,
    iterations: Vec<usize>,
    min_time: f64,
    sweeps: usize,
    markdown: Option<String>,
    svg: Option<String>,
    json: Option<String>,
    /// The paired comparison of the elite copies' saving: batch, Ks, trials.
    ab_batch: usize,
    ab_iterations: Vec<usize>,
    ab_trials: usize,
    /// Redraw `--svg` from this run's JSON instead of measuring.
    replot: Option<String>,
}

fn usage_error(msg: &str) -> ! {
    eprint!("scaling-bench: {msg}\n\n{USAGE}");
    std::process::exit(2)
}

fn args() -> Args {
    let mut a = Args {
        models: vec!["models/demo".into(), "models/paper".into()],
        batches: vec![1, 2, 4, 8, 16, 32, 64],
        iterations: vec![1, 2, 3, 4],
        min_time: 0.3,
        sweeps: 2,
        markdown: None,
        svg: None,
        json: None,
        ab_batch: 8,
        ab_iterations: vec![2, 4],
        ab_trials: 40,
        replot: None,
    };
    let list = |s: &str| -> Vec<usize> {
        s.split(',')
            .map(|x| {
                x.parse()
                    .unwrap_or_else(|_| usage_error(&format!("{x:?} is not an integer")))
            })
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
            "--models" => a.models = v.split(',').map(String::from).collect(),
            "--batches" => a.batches = list(&v),
            "--iterations" => a.iterations = list(&v),
            "--min-time" => {
                a.min_time = v
                    .parse()
                    .unwrap_or_else(|_| usage_error("--min-time needs seconds"))
            }
            "--sweeps" => a.sweeps = list(&v)[0].max(1),
            "--markdown" => a.markdown = Some(v),
            "--svg" => a.svg = Some(v),
            "--json" => a.json = Some(v),
            "--ab-batch" => a.ab_batch = list(&v)[0].max(1),
            "--ab-iterations" => a.ab_iterations = list(&v),
            "--ab-trials" => a.ab_trials = list(&v)[0],
            "--replot" => a.replot = Some(v),
            f => usage_error(&format!("unknown flag {f}")),
        }
    }
    a
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            let name = s.lines().find(|l| l.starts_with("model name"))?;
            let flags = s.lines().find(|l| l.starts_with("flags")).unwrap_or("");
            let isa = if flags.contains("avx512f") {
                "AVX-512"
            } else if flags.contains("avx2") {
                "AVX2"
            } else {
                "no AVX2"
            };
            Some(format!("{} ({isa})", name.split(':').nth(1)?.trim()))
        })
        .unwrap_or_else(|| "unknown CPU".into());
    format!("{cpu}, {} threads (rayon)", rayon::current_num_threads())
}

/// The saving of skipping the elite copies as a paired comparison: `trials` pairs, each the
/// median of 5 calls with it on and 5 with it off (in alternating order), and the 95 % t
/// interval of the mean log ratio (off / on).
fn paired(
    name: &str,
    engine: &mut Engine,
    b: usize,
    k: usize,
    trials: usize,
) -> scaling_plot::Paired {
    let m = engine.manifest().clone();
    let reqs: Vec<SceneRequest> = (0..b).map(|s| request(&m, s, k)).collect();
    let scenes = engine.validate_all(reqs).expect("valid requests");
    let time = |engine: &mut Engine, on: bool| {
        engine.set_reuse_elites(on);
        let mut t: Vec<f64> = (0..5)
            .map(|_| {
                let s = Instant::now();
                engine.plan(&scenes).expect("cpu plans");
                s.elapsed().as_secs_f64()
            })
            .collect();
        t.sort_by(f64::total_cmp);
        t[2]
    };
    time(engine, true);
    time(engine, false);
    let logs: Vec<f64> = (0..trials.max(2))
        .map(|i| {
            let (on, off) = if i % 2 == 0 {
                let on = time(engine, true);
                (on, time(engine, false))
            } else {
                let off = time(engine, false);
                (time(engine, true), off)
            };
            (off / on).ln()
        })
        .collect();
    engine.set_reuse_elites(true);
    let p = scaling_plot::Paired::from_logs(name, b, k, &logs);
    println!(
        "paired {name} batch {b} K {k}: {:.3}x [{:.3}, {:.3}] over {} pairs",
        p.ratio, p.lo, p.hi, p.trials
    );
    p
}

/// One timed point: a model, a batch, K, and whether elite copies are skipped.
#[derive(Clone, serde::Serialize, serde::Deserialize)]
pub struct Point {
    pub model: String,
    pub n: usize,
    pub batch: usize,
    pub k: usize,
    pub reuse: bool,
    pub ms_scene: f64,
}

fn main() {
    let a = args();
    if let Some(run) = &a.replot {
        let svg = a
            .svg
            .as_deref()
            .unwrap_or_else(|| usage_error("--replot needs --svg"));
        let v: serde_json::Value = std::fs::read_to_string(run)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_else(|| usage_error(&format!("{run}: not a scaling-bench JSON")));
        let points: Vec<Point> = serde_json::from_value(v["points"].clone())
            .unwrap_or_else(|e| usage_error(&format!("{run}: {e}")));
        let machine = v["machine"].as_str().unwrap_or("unknown machine");
        scaling_plot::svg(&points, machine, svg).expect("draw the plot");
        println!("wrote {svg}");
        return;
    }
    let load_before = loadavg();
    let mut engines: Vec<(String, Engine, Vec<bool>)> = Vec::new();
    for dir in &a.models {
        let model = Model::load(dir).unwrap_or_else(|e| usage_error(&format!("{dir}: {e}")));
        let m = &model.manifest;
        let name = std::path::Path::new(dir)
            .file_name()
            .map_or(dir.clone(), |f| f.to_string_lossy().into_owned());
        // Only the elitist loop with elite_step 0 has copies to skip.
        let copies = m.loop_kind == Loop::Elitist && m.elite_step == 0.0;
        let modes = if copies {
            vec![true, false]
        } else {
            vec![true]
        };
        let engine = Engine::from_model(&model, BackendKind::Cpu).expect("cpu engine");
        engines.push((name, engine, modes));
    }
    let machine = machine();
    println!("machine: {machine}; load average before: {load_before}");
    let mut best: Vec<Point> = Vec::new();
    for sweep in 0..a.sweeps {
        let mut i = 0;
        for (name, engine, modes) in engines.iter_mut() {
            let m = engine.manifest().clone();
            for &b in &a.batches {
                for &k in &a.iterations {
                    let reqs: Vec<SceneRequest> = (0..b).map(|s| request(&m, s, k)).collect();
                    let scenes = engine.validate_all(reqs).expect("valid requests");
                    // On and off alternate inside a point, so both see the same machine.
                    for &reuse in modes.iter() {
                        engine.set_reuse_elites(reuse);
                        let t = time_it(a.min_time, || {
                            engine.plan(&scenes).expect("cpu plans");
                        });
                        let ms = t * 1e3 / b as f64;
                        println!(
                            "sweep {sweep} {name:8} batch {b:3} K {k} reuse {reuse:5} {ms:9.3} ms/scene"
                        );
                        let p = Point {
                            model: name.clone(),
                            n: m.n_candidates,
                            batch: b,
                            k,
                            reuse,
                            ms_scene: ms,
                        };
                        if sweep == 0 {
                            best.push(p);
                        } else if ms < best[i].ms_scene {
                            best[i] = p;
                        }
                        i += 1;
                    }
                    engine.set_reuse_elites(true);
                }
            }
        }
    }
    let pairs: Vec<scaling_plot::Paired> = engines
        .iter_mut()
        .filter(|(_, _, modes)| modes.len() == 2)
        .flat_map(|(name, engine, _)| {
            a.ab_iterations
                .iter()
                .map(|&k| paired(name, engine, a.ab_batch, k, a.ab_trials))
                .collect::<Vec<_>>()
        })
        .collect();
    let load_after = loadavg();
    println!("load average after: {load_after}");
    let mut md = scaling_plot::markdown(&best, &machine, &load_before, &load_after, &a.batches);
    md.push_str(&scaling_plot::paired_markdown(&pairs));
    if let Some(svg) = &a.svg {
        let name = std::path::Path::new(svg)
            .file_name()
            .map_or(svg.clone(), |f| f.to_string_lossy().into_owned());
        md.push_str(&format!("![ms/scene against batch, log-log]({name})\n\n"));
    }
    print!("{md}");
    if let Some(path) = &a.markdown {
        std::fs::write(path, &md).expect("write markdown");
        println!("wrote {path}");
    }
    if let Some(path) = &a.svg {
        scaling_plot::svg(&best, &machine, path).expect("draw the plot");
        println!("wrote {path}");
    }
    if let Some(path) = &a.json {
        let v = serde_json::json!({"machine": machine, "load_before": load_before,
            "load_after": load_after, "points": best});
        std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).expect("write json");
        println!("wrote {path}");
    }
}
