//! One row of a soak's time series (`--mode paced`, paced.rs): a [`Window`] built from the
//! samples it gathered (soak_samples.rs), and written as JSON (soak.json, read back by
//! `--reanalyze`), CSV (soak.csv) and one log line.
use serde_json::{json, Value};

use crate::soak_samples::{LatStats, Snap, SrvAcc};

/// One row of the time series.
pub struct Window {
    pub index: u64,
    pub t0: f64,
    pub t1: f64,
    pub warmup: bool,
    pub lat: LatStats,
    pub offered_rps: f64,
    pub achieved_rps: f64,
    pub rss_mib: f64,
    pub rss_max_mib: f64,
    pub depth_mean: f64,
    pub depth_max: f64,
    pub batch_mean: f64,
    pub queue_wait_ms: f64,
    pub engine_busy: f64,
    pub cpu_cores: f64,
    pub fds: f64,
    pub threads: f64,
    pub loadavg: f64,
    pub samples: u64,
}

impl Window {
    pub fn mid(&self) -> f64 {
        (self.t0 + self.t1) / 2.0
    }
    pub fn p50(&self) -> f64 {
        self.lat.p50
    }
    pub fn p99(&self) -> f64 {
        self.lat.p99
    }
}

pub fn ratio(a: f64, b: f64) -> f64 {
    if b > 0.0 {
        a / b
    } else {
        f64::NAN
    }
}

pub fn num(x: f64) -> Value {
    if x.is_finite() {
        json!(x)
    } else {
        Value::Null
    }
}

pub const MIB: f64 = 1024.0 * 1024.0;

pub fn window(
    index: u64,
    w_s: f64,
    warm: u64,
    lat: LatStats,
    srv: &SrvAcc,
    next: &SrvAcc,
) -> Window {
    let (t0, t1) = (index as f64 * w_s, (index + 1) as f64 * w_s);
    // Counters: from this window's first sample to the next window's first (or this one's last).
    let (a, b) = (srv.first, next.first.or(srv.last));
    let d = |f: fn(&Snap) -> f64| match (a, b) {
        (Some(a), Some(b)) => f(&b) - f(&a),
        _ => f64::NAN,
    };
    let dt = d(|s| s.t);
    Window {
        index,
        t0,
        t1,
        warmup: index < warm,
        offered_rps: lat.sent as f64 / w_s,
        achieved_rps: lat.ok as f64 / w_s,
        lat,
        rss_mib: ratio(srv.rss_sum, srv.rss_n as f64) / MIB,
        rss_max_mib: if srv.rss_n > 0 {
            srv.rss_max / MIB
        } else {
            f64::NAN
        },
        depth_mean: ratio(srv.depth_sum, srv.n as f64),
        depth_max: if srv.n > 0 { srv.depth_max } else { f64::NAN },
        batch_mean: ratio(d(|s| s.batch_sum), d(|s| s.batch_count)),
        queue_wait_ms: 1e3 * ratio(d(|s| s.queue_sum), d(|s| s.queue_count)),
        engine_busy: ratio(d(|s| s.compute_sum), dt),
        cpu_cores: ratio(d(|s| s.cpu), dt),
        fds: srv.last.map(|s| s.fds).unwrap_or(f64::NAN),
        threads: srv.last.map(|s| s.threads).unwrap_or(f64::NAN),
        loadavg: srv.first.map(|s| s.loadavg).unwrap_or(f64::NAN),
        samples: srv.n,
    }
}

impl Window {
    pub fn json(&self) -> Value {
        let l = &self.lat;
        json!({
            "window": self.index, "t_start_s": self.t0, "t_end_s": self.t1, "warmup": self.warmup,
            "sent": l.sent, "ok": l.ok, "errors": l.errors,
            "offered_rps": self.offered_rps, "achieved_rps": self.achieved_rps,
            "latency_ms": {"p50": num(l.p50), "p90": num(l.p90), "p99": num(l.p99),
                           "p99.9": num(l.p999), "max": num(l.max), "mean": num(l.mean)},
            "send_lag_ms": {"p99": num(l.lag_p99), "max": num(l.lag_max)},
            "server": {
                "rss_mib": num(self.rss_mib), "rss_max_mib": num(self.rss_max_mib),
                "queue_depth_mean": num(self.depth_mean), "queue_depth_max": num(self.depth_max),
                "batch_size_mean": num(self.batch_mean), "queue_wait_mean_ms": num(self.queue_wait_ms),
                "engine_busy_fraction": num(self.engine_busy), "cpu_cores": num(self.cpu_cores),
                "open_fds": num(self.fds), "threads": num(self.threads), "samples": self.samples,
            },
            "host_loadavg_1m": num(self.loadavg),
        })
    }

    /// A window as [`Window::json`] wrote it (`--reanalyze`).
    pub fn from_json(w: &Value) -> Window {
        let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
        let (l, s) = (&w["latency_ms"], &w["server"]);
        Window {
            index: w["window"].as_u64().unwrap_or(0),
            t0: f(&w["t_start_s"]),
            t1: f(&w["t_end_s"]),
            warmup: w["warmup"].as_bool().unwrap_or(false),
            lat: LatStats {
                sent: w["sent"].as_u64().unwrap_or(0),
                ok: w["ok"].as_u64().unwrap_or(0),
                errors: serde_json::from_value(w["errors"].clone()).unwrap_or_default(),
                p50: f(&l["p50"]),
                p90: f(&l["p90"]),
                p99: f(&l["p99"]),
                p999: f(&l["p99.9"]),
                max: f(&l["max"]),
                mean: f(&l["mean"]),
                lag_p99: f(&w["send_lag_ms"]["p99"]),
                lag_max: f(&w["send_lag_ms"]["max"]),
            },
            offered_rps: f(&w["offered_rps"]),
            achieved_rps: f(&w["achieved_rps"]),
            rss_mib: f(&s["rss_mib"]),
            rss_max_mib: f(&s["rss_max_mib"]),
            depth_mean: f(&s["queue_depth_mean"]),
            depth_max: f(&s["queue_depth_max"]),
            batch_mean: f(&s["batch_size_mean"]),
            queue_wait_ms: f(&s["queue_wait_mean_ms"]),
            engine_busy: f(&s["engine_busy_fraction"]),
            cpu_cores: f(&s["cpu_cores"]),
            fds: f(&s["open_fds"]),
            threads: f(&s["threads"]),
            loadavg: f(&w["host_loadavg_1m"]),
            samples: s["samples"].as_u64().unwrap_or(0),
        }
    }

    pub const CSV_HEADER: &'static str = "window,t_start_s,t_end_s,warmup,sent,ok,errors,offered_rps,achieved_rps,p50_ms,p90_ms,p99_ms,p99_9_ms,max_ms,mean_ms,send_lag_p99_ms,send_lag_max_ms,rss_mib,rss_max_mib,queue_depth_mean,queue_depth_max,batch_mean,queue_wait_mean_ms,engine_busy,cpu_cores,open_fds,threads,host_loadavg_1m\n";

    pub fn csv(&self) -> String {
        let l = &self.lat;
        let errs: Vec<String> = l.errors.iter().map(|(c, n)| format!("{c}={n}")).collect();
        format!(
            "{},{},{},{},{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.4},{:.3},{},{},{:.2}\n",
            self.index,
            self.t0,
            self.t1,
            self.warmup,
            l.sent,
            l.ok,
            errs.join(";"),
            self.offered_rps,
            self.achieved_rps,
            l.p50,
            l.p90,
            l.p99,
            l.p999,
            l.max,
            l.mean,
            l.lag_p99,
            l.lag_max,
            self.rss_mib,
            self.rss_max_mib,
            self.depth_mean,
            self.depth_max,
            self.batch_mean,
            self.queue_wait_ms,
            self.engine_busy,
            self.cpu_cores,
            self.fds,
            self.threads,
            self.loadavg
        )
    }

    pub fn line(&self) -> String {
        let l = &self.lat;
        format!(
            "window {} [{:.0}-{:.0} s]{}: {}/{} ok{}, p50 {:.2} p99 {:.2} max {:.2} ms, rss {:.1} MiB, depth mean {:.2} max {}, busy {:.0} %, load {:.1}",
            self.index,
            self.t0,
            self.t1,
            if self.warmup { " (warm-up)" } else { "" },
            l.ok,
            l.sent,
            if l.errors.is_empty() {
                String::new()
            } else {
                format!(" {:?}", l.errors)
            },
            l.p50,
            l.p99,
            l.max,
            self.rss_mib,
            self.depth_mean,
            self.depth_max,
            100.0 * self.engine_busy,
            self.loadavg
        )
    }
}

/// The mean of the finite values.
pub fn mean(v: &[f64]) -> f64 {
    let f: Vec<f64> = v.iter().cloned().filter(|x| x.is_finite()).collect();
    ratio(f.iter().sum(), f.len() as f64)
}
