//! One measured point of a sweep (a K and a rate or concurrency): the load after an unmeasured
//! warm-up, with the server's view from /metrics, and its summary as a log line and as JSON.
use std::collections::BTreeMap;
use std::net::SocketAddr;

use anyhow::Result;
use hdrhistogram::Histogram;
use serde_json::{json, Value};

use crate::args::{Args, Arrivals, Mode};
use crate::load::Load;
use crate::metrics;

/// What one point measured.
pub struct Point {
    pub k: u32,
    pub load: f64,
    pub hist: Histogram<u64>,
    pub ok: u64,
    pub sent: u64,
    pub errors: BTreeMap<String, u64>,
    pub elapsed: f64,
    pub server: metrics::Delta,
}

/// One measured point (open or closed loop) after `--warmup` unmeasured seconds, with the
/// server's view from /metrics.
#[allow(clippy::too_many_arguments)]
pub async fn point(
    load: &Load,
    a: &Args,
    mode: Mode,
    arrivals: Arrivals,
    k: u32,
    l: f64,
    max: u64,
    duration: f64,
    metrics_addr: Option<SocketAddr>,
) -> Result<Point> {
    let closed = mode == Mode::Closed;
    if a.warmup > 0.0 {
        if closed {
            load.closed(k, l as usize, u64::MAX, a.warmup).await;
        } else {
            load.open(k, l, arrivals, u64::MAX, a.seed, a.warmup).await;
        }
    }
    let sampler = metrics_addr.map(metrics::Sampler::start);
    let before = match metrics_addr {
        Some(m) => Some(metrics::scrape(m).await?),
        None => None,
    };
    let (s, sent, elapsed) = if closed {
        load.closed(k, l as usize, max, duration).await
    } else {
        load.open(k, l, arrivals, max, a.seed, duration).await
    };
    let server = match (metrics_addr, before) {
        (Some(m), Some(b)) => {
            let after = metrics::scrape(m).await?;
            let depth = match sampler {
                Some(s) => s.stop().await,
                None => Vec::new(),
            };
            metrics::Delta::between(&b, &after, &depth)
        }
        _ => metrics::Delta::default(),
    };
    Ok(Point {
        k,
        load: l,
        hist: s.hist,
        ok: s.ok,
        sent,
        errors: s.errors,
        elapsed,
        server,
    })
}

pub fn ms(h: &Histogram<u64>, q: f64) -> f64 {
    if h.is_empty() {
        f64::NAN
    } else {
        h.value_at_quantile(q) as f64 / 1e3
    }
}

pub fn summary_line(p: &Point, mode: Mode) -> String {
    format!(
        "K={} {}={}: {} sent, {} ok, {:.1}/s; p50 {:.1} p90 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} ms; errors {:?}; server batch mean {:.2}, queue mean {:.2} ms, depth max {}",
        p.k,
        if mode == Mode::Open { "rate" } else { "concurrency" },
        p.load,
        p.sent,
        p.ok,
        throughput(p),
        ms(&p.hist, 0.5),
        ms(&p.hist, 0.9),
        ms(&p.hist, 0.99),
        ms(&p.hist, 0.999),
        if p.hist.is_empty() { f64::NAN } else { p.hist.max() as f64 / 1e3 },
        p.errors,
        p.server.batch_mean,
        p.server.queue_mean_ms,
        p.server.depth_max,
    )
}

pub fn throughput(p: &Point) -> f64 {
    if p.elapsed > 0.0 {
        p.ok as f64 / p.elapsed
    } else {
        0.0
    }
}

pub fn point_json(p: &Point) -> Value {
    let num = |x: f64| if x.is_finite() { json!(x) } else { Value::Null };
    json!({
        "k": p.k, "load": p.load, "sent": p.sent, "ok": p.ok, "elapsed_s": p.elapsed,
        "throughput_rps": throughput(p),
        "latency_ms": {
            "p50": num(ms(&p.hist, 0.5)), "p90": num(ms(&p.hist, 0.9)),
            "p99": num(ms(&p.hist, 0.99)), "p99.9": num(ms(&p.hist, 0.999)),
            "max": num(if p.hist.is_empty() { f64::NAN } else { p.hist.max() as f64 / 1e3 }),
            "mean": num(if p.hist.is_empty() { f64::NAN } else { p.hist.mean() / 1e3 }),
        },
        "errors": p.errors,
        "server": p.server.json(),
    })
}
