//! `--mode paced`: a soak at a planner's rate. Each of `--vehicles` callers is a periodic
//! `--hz` planner with its own phase (uniform in one period, from `--seed`): vehicle v sends at
//! phase_v + n / hz, never waiting on its earlier answers, so latency is measured from that
//! intended time (coordinated omission avoided, as in the open loop). Requests are grouped in
//! `--window-seconds` windows by intended send time; per window: sent, answered, errors by
//! code, latency percentiles, the scheduler's send lag, and from the server's /metrics (scraped
//! every `--sample-seconds`) RSS, queue depth, batch size, queue wait, engine busy fraction,
//! CPU, open fds and threads. Then the drift of p50, p99 and RSS (drift.rs), optionally a
//! saturating open-loop point at the same K for comparison, and soak.json, soak.csv, soak.svg.
//!
//! What a soak gathers is in soak_samples.rs, its time series in soak_window.rs, its drift and
//! `--reanalyze` in soak_analysis.rs, its picture in soak_plot.rs.
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use hdrhistogram::Histogram;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

use crate::args::{Args, Arrivals, Mode};
use crate::load::{send, Load};
use crate::metrics::{self, Scrape};
use crate::point::{point, point_json, summary_line, throughput, Point};
use crate::soak_analysis::{drifts, plot_title};
use crate::soak_samples::{loadavg, q, Acc, Snap, SrvAcc};
use crate::soak_window::{mean, num, ratio, window, Window, MIB};
use evadrive_client::pb;

/// Window histograms are summarised and dropped once every request of theirs has answered or
/// timed out: this long after the window's end on top of the request deadline.
const SETTLE_S: f64 = 2.0;

pub async fn run(
    load: &Load,
    a: &Args,
    info: &pb::ModelInfoResponse,
    metrics_addr: Option<SocketAddr>,
) -> Result<()> {
    if a.ks.len() != 1 {
        bail!("--mode paced takes one K (e.g. --ks 2)");
    }
    let k = a.ks[0];
    if a.vehicles == 0 || !(a.hz > 0.0 && a.hz <= 1000.0) {
        bail!("--vehicles must be >= 1 and --hz in (0, 1000]");
    }
    let w_s = a.window_seconds;
    if w_s.is_nan() || w_s < 0.5 {
        bail!("--window-seconds must be >= 0.5");
    }
    if a.sample_seconds.is_nan() || a.sample_seconds < 0.01 || a.sample_seconds > w_s {
        bail!("--sample-seconds must be in [0.01, --window-seconds]");
    }
    for (name, v) in [
        ("--prime-seconds", a.prime_seconds),
        ("--saturate-seconds", a.saturate_seconds),
    ] {
        if !(0.0..=600.0).contains(&v) {
            bail!("{name} must be in [0, 600]");
        }
    }
    let n_windows = (a.soak_seconds / w_s).round() as u64;
    if n_windows < 1 || (n_windows as f64 * w_s - a.soak_seconds).abs() > 1e-6 {
        bail!("--soak-seconds must be a positive multiple of --window-seconds");
    }
    let warm = (a.drift_warmup_seconds / w_s).ceil().max(0.0) as u64;
    if n_windows < warm + 4 {
        bail!("the soak needs at least 4 windows after --drift-warmup-seconds for the slopes");
    }
    let per_window = (w_s / a.sample_seconds).round().max(1.0) as u64;
    let sample_s = w_s / per_window as f64;
    let period = 1.0 / a.hz;
    let mut rng = rand::rngs::StdRng::seed_from_u64(a.seed);
    let phases: Vec<f64> = (0..a.vehicles)
        .map(|_| rng.random_range(0.0..period))
        .collect();
    let target = a.vehicles as f64 * a.hz;
    eprintln!(
        "model {} ({} scenes), paced: {} vehicles x {} Hz = {} req/s, K {k}, {} s in {} windows of {} s (first {} excluded from the slopes), scrape every {:.2} s",
        info.name,
        load.scenes.len(),
        a.vehicles,
        a.hz,
        target,
        a.soak_seconds,
        n_windows,
        w_s,
        warm,
        sample_s
    );
    // Priming: the server's worst case (its queue full) before the soak, so the allocator's
    // high-water mark is reached before any window, and RSS growth in the soak is not the first
    // stall that queues more scenes than ever before.
    let prime = if a.prime_seconds > 0.0 {
        if a.saturate_rate <= 0.0 {
            bail!("--prime-seconds needs --saturate-rate (the priming rate)");
        }
        let rss = |s: &Scrape| {
            s.get("process_resident_memory_bytes")
                .and_then(|m| m.values().next().copied())
                .unwrap_or(f64::NAN)
                / MIB
        };
        let before = match metrics_addr {
            Some(m) => rss(&metrics::scrape(m).await?),
            None => f64::NAN,
        };
        let p = point(
            load,
            a,
            Mode::Open,
            Arrivals::Constant,
            k,
            a.saturate_rate,
            u64::MAX,
            a.prime_seconds,
            metrics_addr,
        )
        .await?;
        tokio::time::sleep(Duration::from_secs(1)).await;
        let after = match metrics_addr {
            Some(m) => rss(&metrics::scrape(m).await?),
            None => f64::NAN,
        };
        eprintln!(
            "primed: {}; RSS {before:.1} -> {after:.1} MiB",
            summary_line(&p, Mode::Open)
        );
        json!({
            "rate_rps": a.saturate_rate, "seconds": a.prime_seconds, "arrivals": "constant",
            "sent": p.sent, "ok": p.ok, "errors": p.errors,
            "queue_depth_max": p.server.depth_max,
            "rss_mib_before": num(before), "rss_mib_after": num(after),
        })
    } else {
        Value::Null
    };
    let load_start = loadavg();
    let acc = Arc::new(Mutex::new(Acc {
        open: BTreeMap::new(),
        done: BTreeMap::new(),
        total: Histogram::new_with_bounds(1, 120_000_000, 3).unwrap(),
        warm_windows: warm,
        late: 0,
    }));
    let start = Instant::now() + Duration::from_millis(50);
    let soak = a.soak_seconds;
    let deadline = load.deadline;
    let shared = load.share();
    let mut vehicles = Vec::new();
    for (v, &phase) in phases.iter().enumerate() {
        let (acc, load) = (acc.clone(), shared.clone());
        let nv = a.vehicles as u64;
        vehicles.push(tokio::spawn(async move {
            let mut inflight = tokio::task::JoinSet::new();
            let c = load.client(v as u64);
            for n in 0u64.. {
                let t_rel = phase + n as f64 * period;
                if t_rel >= soak {
                    break;
                }
                let intended = start + Duration::from_secs_f64(t_rel);
                tokio::time::sleep_until(intended.into()).await;
                while inflight.try_join_next().is_some() {}
                let w = (t_rel / w_s) as u64;
                let lag = Instant::now().saturating_duration_since(intended);
                acc.lock().unwrap().sent(w, lag.as_micros() as u64);
                let req = load.request(n * nv + v as u64, k);
                let mut c = c.clone();
                let acc = acc.clone();
                inflight.spawn(async move {
                    let r = send(&mut c, req, deadline).await;
                    let us = Instant::now()
                        .saturating_duration_since(intended)
                        .as_micros()
                        .max(1) as u64;
                    acc.lock().unwrap().answered(w, us, r);
                });
            }
            while inflight.join_next().await.is_some() {}
        }));
    }
    // The sampler: one scrape every sample_s; the first sample of each window is its boundary
    // for the counters; it also summarises (and prints) the windows that have settled.
    let sampler = {
        let acc = acc.clone();
        let settle = deadline.as_secs_f64() + SETTLE_S;
        tokio::spawn(async move {
            let mut srv: Vec<SrvAcc> = vec![SrvAcc::default(); n_windows as usize + 1];
            let mut errors = 0u64;
            let mut j = 0u64;
            loop {
                let at = start + Duration::from_secs_f64(j as f64 * sample_s);
                tokio::time::sleep_until(at.into()).await;
                let w = (j / per_window).min(n_windows);
                if let Some(m) = metrics_addr {
                    match metrics::scrape(m).await {
                        Ok(s) => {
                            let t = Instant::now()
                                .saturating_duration_since(start)
                                .as_secs_f64();
                            srv[w as usize].add(Snap::of(&s, t));
                        }
                        Err(_) => errors += 1,
                    }
                }
                let now = Instant::now()
                    .saturating_duration_since(start)
                    .as_secs_f64();
                let upto = ((now - settle) / w_s).floor().max(0.0) as u64;
                let done = acc.lock().unwrap().finalize(upto.min(n_windows));
                for (i, l) in done {
                    let (s, nx) = (&srv[i as usize], &srv[i as usize + 1]);
                    eprintln!("{}", window(i, w_s, warm, l, s, nx).line());
                }
                if w >= n_windows && (metrics_addr.is_none() || srv[w as usize].n > 0) {
                    break;
                }
                // Behind schedule (a slow scrape): skip the missed samples.
                let behind = (now / sample_s).ceil() as u64;
                j = (j + 1).max(behind);
                if j / per_window > n_windows {
                    j = n_windows * per_window;
                }
            }
            (srv, errors)
        })
    };
    for v in vehicles {
        v.await.context("a vehicle task failed")?;
    }
    let (srv, scrape_errors) = sampler.await.context("the sampler failed")?;
    let load_end = loadavg();
    let mut acc = Arc::try_unwrap(acc)
        .ok()
        .expect("tasks done")
        .into_inner()
        .unwrap();
    for (i, l) in acc.finalize(u64::MAX) {
        let (s, nx) = (&srv[i as usize], &srv[(i as usize + 1).min(srv.len() - 1)]);
        eprintln!("{}", window(i, w_s, warm, l, s, nx).line());
    }
    let windows: Vec<Window> = (0..n_windows)
        .map(|i| {
            let l = acc.done.remove(&i).unwrap_or_default();
            window(i, w_s, warm, l, &srv[i as usize], &srv[i as usize + 1])
        })
        .collect();

    let drifts = drifts(
        &windows,
        a.drift_latency_pct_per_h,
        a.drift_rss_mib_per_h,
        a.seed,
    );
    for d in &drifts {
        eprintln!("{}", d.line());
    }
    if !drifts.iter().any(|d| d.name == "rss_mib") {
        eprintln!("no RSS slope: the server exports no process_resident_memory_bytes (or --metrics-addr none)");
    }

    // Totals.
    let sent: u64 = windows.iter().map(|w| w.lat.sent).sum();
    let ok: u64 = windows.iter().map(|w| w.lat.ok).sum();
    let mut errors: BTreeMap<String, u64> = BTreeMap::new();
    for w in &windows {
        for (c, n) in &w.lat.errors {
            *errors.entry(c.clone()).or_insert(0) += n;
        }
    }
    let h = &acc.total;
    let lat_json = json!({
        "p50": num(q(h, 0.5)), "p90": num(q(h, 0.9)), "p99": num(q(h, 0.99)),
        "p99.9": num(q(h, 0.999)), "p99.99": num(q(h, 0.9999)),
        "max": num(if h.is_empty() { f64::NAN } else { h.max() as f64 / 1e3 }),
        "mean": num(if h.is_empty() { f64::NAN } else { h.mean() / 1e3 }),
        "answers": h.len(),
    });
    // Server numbers over the measured (post-warm-up) part.
    let first = srv.get(warm as usize).and_then(|s| s.first);
    let last = srv
        .last()
        .and_then(|s| s.first)
        .or_else(|| srv.iter().rev().find_map(|s| s.last));
    let d = |f: fn(&Snap) -> f64| match (first, last) {
        (Some(a), Some(b)) => f(&b) - f(&a),
        _ => f64::NAN,
    };
    let measured: Vec<&Window> = windows.iter().filter(|w| !w.warmup).collect();
    let paced_server = json!({
        "batch_size_mean": num(ratio(d(|s| s.batch_sum), d(|s| s.batch_count))),
        "queue_wait_mean_ms": num(1e3 * ratio(d(|s| s.queue_sum), d(|s| s.queue_count))),
        "engine_busy_fraction": num(ratio(d(|s| s.compute_sum), d(|s| s.t))),
        "cpu_cores": num(ratio(d(|s| s.cpu), d(|s| s.t))),
        "queue_depth_max": num(measured.iter().map(|w| w.depth_max).filter(|v| v.is_finite()).fold(f64::NAN, f64::max)),
        "queue_depth_mean": num(mean(&measured.iter().map(|w| w.depth_mean).collect::<Vec<_>>())),
        "rss_mib_first": num(measured.first().map(|w| w.rss_mib).unwrap_or(f64::NAN)),
        "rss_mib_last": num(measured.last().map(|w| w.rss_mib).unwrap_or(f64::NAN)),
    });
    let achieved = ok as f64 / a.soak_seconds;
    eprintln!(
        "paced: {sent} sent, {ok} ok ({achieved:.1}/s of {target} target), errors {errors:?}; after warm-up p50 {:.2} p99 {:.2} p99.9 {:.2} max {:.2} ms",
        q(h, 0.5),
        q(h, 0.99),
        q(h, 0.999),
        if h.is_empty() { f64::NAN } else { h.max() as f64 / 1e3 },
    );

    // The saturating point at the same K.
    let saturating: Option<Point> = if a.saturate_rate > 0.0 {
        let p = point(
            load,
            a,
            Mode::Open,
            Arrivals::Constant,
            k,
            a.saturate_rate,
            u64::MAX,
            a.saturate_seconds,
            metrics_addr,
        )
        .await?;
        eprintln!("saturating: {}", summary_line(&p, Mode::Open));
        Some(p)
    } else {
        None
    };
    let comparison = saturating.as_ref().map(|p| {
        let tp = throughput(p);
        let sat_busy = ratio(
            p.server.compute_mean_ms * p.server.batches / 1e3,
            p.elapsed,
        );
        let sat_errors: u64 = p.errors.values().sum();
        json!({
            "paced": {
                "offered_rps": target, "answers_per_s": achieved, "latency_ms": lat_json.clone(),
                "errors": errors, "server": paced_server.clone(),
            },
            "saturating": {
                "arrivals": "constant", "offered_rps": a.saturate_rate, "answers_per_s": tp,
                "latency_ms": point_json(p)["latency_ms"].clone(),
                "errors": p.errors, "shed_fraction": ratio(sat_errors as f64, p.sent as f64),
                "server": {
                    "batch_size_mean": p.server.batch_mean, "queue_wait_mean_ms": p.server.queue_mean_ms,
                    "queue_depth_max": p.server.depth_max, "queue_depth_mean": p.server.depth_mean,
                    "engine_busy_fraction": num(sat_busy),
                },
            },
            "capacity_rps": tp,
            "utilisation": num(ratio(target, tp)),
            "utilisation_how": "paced offered rate / answers per second the saturating run sustained at the same K",
        })
    });
    if let Some(c) = &comparison {
        eprintln!(
            "utilisation: paced {target} req/s of a saturated {:.1} answers/s = {:.0} %",
            c["capacity_rps"].as_f64().unwrap_or(f64::NAN),
            100.0 * c["utilisation"].as_f64().unwrap_or(f64::NAN)
        );
    }

    // Outputs.
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let doc = json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "model": info.name, "backend": info.backend, "mode": "paced",
        "k": k, "guidance": if a.guidance == 0 { info.default_guidance } else { a.guidance },
        "vehicles": a.vehicles, "hz": a.hz, "target_rps": target, "seed": a.seed,
        "phases_s": phases, "arrivals": "periodic per vehicle (phase uniform in one period)",
        "latency_from": "intended send time", "deadline_s": a.deadline,
        "soak_s": a.soak_seconds, "window_s": w_s, "sample_s": sample_s,
        "drift_warmup_s": warm as f64 * w_s, "warmup_windows": warm, "prime": prime,
        "drift_method": "least-squares slope of the per-window values after the warm-up windows against window midpoint; 95 % CI = the union of the Student-t interval (residual standard error) and a circular moving-block bootstrap of the residuals (block n^(1/3) windows, 2000 resamples); verdict 'drift up/down' only if the CI excludes 0 and |slope| >= threshold; Theil-Sen slope for comparison",
        "host": {
            "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
            "loadavg_1m_start": num(load_start), "loadavg_1m_end": num(load_end),
        },
        "totals": {
            "sent": sent, "ok": ok, "errors": errors, "achieved_rps": achieved,
            "achieved_frac_of_target": ratio(achieved, target),
            "late_answers": acc.late, "scrape_errors": scrape_errors,
            "latency_ms_after_warmup": lat_json, "server_after_warmup": paced_server,
        },
        "drift": drifts.iter().map(|d| (d.name.clone(), d.json())).collect::<serde_json::Map<_, _>>(),
        "windows": windows.iter().map(Window::json).collect::<Vec<_>>(),
        "saturating": saturating.as_ref().map(point_json),
        "comparison": comparison,
    });
    std::fs::write(a.out.join("soak.json"), serde_json::to_string_pretty(&doc)?)?;
    let mut csv = Window::CSV_HEADER.to_string();
    for w in &windows {
        csv.push_str(&w.csv());
    }
    std::fs::write(a.out.join("soak.csv"), csv)?;
    std::fs::write(
        a.out.join("soak.svg"),
        crate::soak_plot::svg(
            &plot_title(&doc),
            &windows,
            &drifts,
            warm as f64 * w_s,
            target,
        )?,
    )?;
    eprintln!("wrote {}/soak.json, soak.csv, soak.svg", a.out.display());
    Ok(())
}
