//! The outputs of an open- or closed-loop sweep: results.json, results.csv and plot.svg; and
//! `--replot`, which redraws plot.svg from a results.json measured earlier.
use std::path::Path;

use anyhow::{Context, Result};
use serde_json::{json, Value};

use crate::args::{Args, Mode};
use crate::plot;
use crate::point::{ms, point_json, throughput, Point};
use evadrive_client::pb;

pub fn write(a: &Args, info: &pb::ModelInfoResponse, points: &[Point]) -> Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let load_name = match a.mode {
        Mode::Open => "rate_rps",
        Mode::Closed | Mode::Paced => "concurrency",
    };
    let doc = json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "model": info.name, "backend": info.backend,
        "mode": format!("{:?}", a.mode).to_lowercase(),
        "arrivals": if a.mode == Mode::Open { json!(format!("{:?}", a.arrivals).to_lowercase()) } else { Value::Null },
        "load": load_name, "duration_s": a.duration, "max_requests": a.max_requests,
        "guidance": if a.guidance == 0 { info.default_guidance } else { a.guidance },
        "latency_from": if a.mode == Mode::Open { "intended send time" } else { "send time" },
        "points": points.iter().map(point_json).collect::<Vec<_>>(),
    });
    std::fs::write(
        a.out.join("results.json"),
        serde_json::to_string_pretty(&doc)?,
    )?;
    let mut csv = format!(
        "k,{load_name},sent,ok,throughput_rps,p50_ms,p90_ms,p99_ms,p99_9_ms,max_ms,errors,batch_mean,queue_mean_ms,queue_depth_max\n"
    );
    for p in points {
        let errs: Vec<String> = p.errors.iter().map(|(c, n)| format!("{c}={n}")).collect();
        csv.push_str(&format!(
            "{},{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{},{:.3},{:.3},{}\n",
            p.k,
            p.load,
            p.sent,
            p.ok,
            throughput(p),
            ms(&p.hist, 0.5),
            ms(&p.hist, 0.9),
            ms(&p.hist, 0.99),
            ms(&p.hist, 0.999),
            if p.hist.is_empty() {
                f64::NAN
            } else {
                p.hist.max() as f64 / 1e3
            },
            errs.join(";"),
            p.server.batch_mean,
            p.server.queue_mean_ms,
            p.server.depth_max
        ));
    }
    std::fs::write(a.out.join("results.csv"), csv)?;
    let series: Vec<plot::PointData> = points
        .iter()
        .map(|p| plot::PointData {
            k: p.k,
            load: p.load,
            p50: ms(&p.hist, 0.5),
            p90: ms(&p.hist, 0.9),
            p99: ms(&p.hist, 0.99),
            p999: ms(&p.hist, 0.999),
            max: if p.hist.is_empty() {
                f64::NAN
            } else {
                p.hist.max() as f64 / 1e3
            },
            throughput: throughput(p),
        })
        .collect();
    write_plot(&a.out, &doc, &series)?;
    eprintln!(
        "wrote {}/results.json, results.csv, plot.svg",
        a.out.display()
    );
    Ok(())
}

/// plot.svg in `dir`, titled from results.json's `doc`.
fn write_plot(dir: &Path, doc: &Value, series: &[plot::PointData]) -> Result<()> {
    let mode = doc["mode"].as_str().unwrap_or("?");
    let open = mode == "open";
    let title = format!(
        "evadrive-loadtest: model {}, {mode} loop{}",
        doc["model"].as_str().unwrap_or("?"),
        match doc["arrivals"].as_str() {
            Some(arr) if open => format!(" ({arr} arrivals)"),
            _ => String::new(),
        }
    );
    let load_label = if open {
        "offered rate (req/s)"
    } else {
        "concurrency"
    };
    std::fs::write(
        dir.join("plot.svg"),
        plot::svg(&title, load_label, series, open)?,
    )?;
    Ok(())
}

/// `--replot DIR`: redraws DIR/plot.svg from DIR/results.json with this build; nothing is sent
/// and results.json and results.csv stay as they are.
pub fn replot(dir: &Path) -> Result<()> {
    let path = dir.join("results.json");
    let doc: Value = serde_json::from_str(
        &std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("parsing {}", path.display()))?;
    let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    let series: Vec<plot::PointData> = doc["points"]
        .as_array()
        .context("results.json has no points")?
        .iter()
        .map(|p| {
            let lat = &p["latency_ms"];
            Ok(plot::PointData {
                k: p["k"].as_u64().context("a point without k")? as u32,
                load: f(&p["load"]),
                p50: f(&lat["p50"]),
                p90: f(&lat["p90"]),
                p99: f(&lat["p99"]),
                p999: f(&lat["p99.9"]),
                max: f(&lat["max"]),
                throughput: f(&p["throughput_rps"]),
            })
        })
        .collect::<Result<_>>()?;
    write_plot(dir, &doc, &series)?;
    eprintln!("rewrote {}/plot.svg", dir.display());
    Ok(())
}
