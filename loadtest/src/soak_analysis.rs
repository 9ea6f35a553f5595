//! A soak's verdict over its windows (`--mode paced`, paced.rs): the drift of p50, p99 and RSS
//! after the warm-up (drift.rs), the plot's title, and `--reanalyze`, which recomputes both for
//! a soak.json measured earlier.
use anyhow::{Context, Result};
use serde_json::{json, Value};

use crate::args::Args;
use crate::drift::Drift;
use crate::soak_window::{mean, Window};

/// The drift of p50, p99 and RSS over the windows after the warm-up.
pub fn drifts(windows: &[Window], latency_pct: f64, rss_mib: f64, seed: u64) -> Vec<Drift> {
    let fit: Vec<&Window> = windows.iter().filter(|w| !w.warmup).collect();
    let t: Vec<f64> = fit.iter().map(|w| w.mid()).collect();
    let mut drifts = Vec::new();
    for (name, f) in [
        ("p50_ms", Window::p50 as fn(&Window) -> f64),
        ("p99_ms", Window::p99),
    ] {
        let y: Vec<f64> = fit.iter().map(|w| f(w)).collect();
        let thr = latency_pct / 100.0 * mean(&y);
        drifts.push(Drift::fit(
            name,
            "ms",
            &t,
            &y,
            thr,
            format!("{latency_pct} %/h of the mean"),
            seed,
        ));
    }
    let rss: Vec<f64> = fit.iter().map(|w| w.rss_mib).collect();
    drifts.push(Drift::fit(
        "rss_mib",
        "MiB",
        &t,
        &rss,
        rss_mib,
        format!("{rss_mib} MiB/h"),
        seed,
    ));
    drifts.into_iter().flatten().collect()
}

pub fn plot_title(doc: &Value) -> String {
    let g = |k: &str| {
        doc[k]
            .as_f64()
            .map(|x| x.to_string())
            .unwrap_or_else(|| "?".into())
    };
    format!(
        "evadrive-loadtest soak: model {}, K={}, {} vehicles x {} Hz = {} req/s, {} s in {} s windows",
        doc["model"].as_str().unwrap_or("?"),
        g("k"),
        g("vehicles"),
        g("hz"),
        g("target_rps"),
        g("soak_s"),
        g("window_s")
    )
}

/// `--reanalyze DIR`: recomputes the drift of DIR/soak.json's windows with this build (and
/// --drift-* thresholds) and rewrites its "drift" and soak.svg; the windows stay as measured.
pub fn reanalyze(dir: &std::path::Path, a: &Args) -> Result<()> {
    let path = dir.join("soak.json");
    let mut doc: Value = serde_json::from_str(
        &std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?,
    )?;
    let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    let windows: Vec<Window> = doc["windows"]
        .as_array()
        .context("soak.json has no windows")?
        .iter()
        .map(Window::from_json)
        .collect();
    let seed = doc["seed"].as_u64().unwrap_or(a.seed);
    let drifts = drifts(
        &windows,
        a.drift_latency_pct_per_h,
        a.drift_rss_mib_per_h,
        seed,
    );
    for d in &drifts {
        eprintln!("{}", d.line());
    }
    doc["drift"] = Value::Object(drifts.iter().map(|d| (d.name.clone(), d.json())).collect());
    doc["reanalyzed_by"] = json!(std::env::args().collect::<Vec<_>>().join(" "));
    std::fs::write(&path, serde_json::to_string_pretty(&doc)?)?;
    let warm_s = f(&doc["drift_warmup_s"]);
    let target = f(&doc["target_rps"]);
    std::fs::write(
        dir.join("soak.svg"),
        crate::soak_plot::svg(&plot_title(&doc), &windows, &drifts, warm_s, target)?,
    )?;
    eprintln!("rewrote {} (drift) and soak.svg", path.display());
    Ok(())
}
