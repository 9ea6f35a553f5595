//! `evadrive-loadtest`: open-loop (constant or Poisson arrivals, latency from the intended send
//! time, so coordinated omission is avoided) or closed-loop (fixed concurrency) load against the
//! planning service, swept over the iteration count K and the rate or concurrency. Writes JSON,
//! CSV and an SVG plot; scrapes the server's batch-size and queue metrics per point.
//! `--mode paced` is a soak instead (paced.rs): periodic planners, per-window time series and
//! the drift of latency and memory (drift.rs), plotted by soak_plot.rs.
//!
//! The modules: args.rs (the command line), load.rs (the open and closed loops), point.rs (one
//! measured point), sweep_outputs.rs (results.json, .csv, plot.svg, `--replot`), plot.rs (the
//! plotters drawing); the soak: paced.rs (its run), soak_samples.rs (what it gathers),
//! soak_window.rs (the time series), soak_analysis.rs (drift, `--reanalyze`), soak_plot.rs.
mod args;
mod drift;
mod load;
mod metrics;
mod paced;
mod plot;
mod point;
mod soak_analysis;
mod soak_plot;
mod soak_samples;
mod soak_window;
mod sweep_outputs;

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use clap::Parser;

use crate::args::{check_target, Args, Mode};
use crate::load::Load;
use crate::point::{point, summary_line};
use evadrive_client::{self as ec, pb};

#[tokio::main]
async fn main() {
    if let Err(e) = run(Args::parse()).await {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}

async fn run(a: Args) -> Result<()> {
    if let Some(dir) = &a.reanalyze {
        return soak_analysis::reanalyze(dir, &a);
    }
    if let Some(dir) = &a.replot {
        return sweep_outputs::replot(dir);
    }
    check_target(&a.addr, a.allow_remote)?;
    if a.ks.is_empty() || a.ks.contains(&0) {
        bail!("--ks must list iteration counts >= 1");
    }
    let loads: Vec<f64> = match a.mode {
        Mode::Open => {
            if a.rates.iter().any(|&r| !(r > 0.0 && r.is_finite())) {
                bail!("--rates must be positive");
            }
            a.rates.clone()
        }
        Mode::Closed => {
            if a.concurrency.contains(&0) {
                bail!("--concurrency must be >= 1");
            }
            a.concurrency.iter().map(|&c| c as f64).collect()
        }
        Mode::Paced => {
            if !(a.saturate_rate >= 0.0 && a.saturate_rate.is_finite()) {
                bail!("--saturate-rate must be >= 0");
            }
            Vec::new()
        }
    };
    if !(a.duration > 0.0 && a.duration <= 600.0) {
        bail!("--duration must be in (0, 600] seconds");
    }
    let mut clients = Vec::new();
    for _ in 0..a.connections.max(1) {
        clients.push(ec::planner(ec::connect(&a.addr).await?));
    }
    let info = clients[0]
        .clone()
        .model_info(pb::ModelInfoRequest {})
        .await
        .map_err(|s| anyhow!(ec::describe_status(&s)))?
        .into_inner();
    let scenes = match &a.recording {
        Some(r) => ec::recorded_scenes(r)?,
        None => ec::default_scenes(
            &a.scenes
                .clone()
                .unwrap_or_else(|| ec::default_scene_dir(&info.name)),
            &info.name,
        )?,
    };
    let metrics_addr: Option<SocketAddr> = if a.metrics_addr == "none" {
        None
    } else {
        let m: SocketAddr = a
            .metrics_addr
            .parse()
            .with_context(|| format!("--metrics-addr {:?}", a.metrics_addr))?;
        if !a.allow_remote
            && !matches!(m.ip(), IpAddr::V4(ip) if ip.is_loopback())
            && !m.ip().is_loopback()
        {
            bail!("--metrics-addr {m} is not loopback; pass --allow-remote");
        }
        Some(m)
    };
    let load = Load {
        clients: Arc::new(clients),
        scenes: Arc::new(scenes),
        guidance: a.guidance,
        deadline: Duration::from_secs_f64(a.deadline),
    };
    if a.mode == Mode::Paced {
        return paced::run(&load, &a, &info, metrics_addr).await;
    }
    eprintln!(
        "model {} ({} scenes), {:?} loop, K {:?}, {} {:?}, {} s or {} requests per point",
        info.name,
        load.scenes.len(),
        a.mode,
        a.ks,
        if a.mode == Mode::Open {
            "rates"
        } else {
            "concurrency"
        },
        loads,
        a.duration,
        a.max_requests
    );
    let mut points = Vec::new();
    for &k in &a.ks {
        for &l in &loads {
            let p = point(
                &load,
                &a,
                a.mode,
                a.arrivals,
                k,
                l,
                a.max_requests,
                a.duration,
                metrics_addr,
            )
            .await?;
            eprintln!("{}", summary_line(&p, a.mode));
            points.push(p);
        }
    }
    sweep_outputs::write(&a, &info, &points)
}
