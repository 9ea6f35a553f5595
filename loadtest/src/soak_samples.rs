//! What a soak (`--mode paced`, paced.rs) gathers while it runs: per-window client-side
//! latency and send-lag histograms ([`Acc`], summarised into [`LatStats`] once a window has
//! settled), and the server's /metrics samples of each window ([`Snap`], [`SrvAcc`]).
use std::collections::BTreeMap;

use hdrhistogram::Histogram;

use crate::metrics::Scrape;

pub fn lat_hist() -> Histogram<u32> {
    Histogram::new_with_bounds(1, 120_000_000, 3).unwrap()
}

#[derive(Default)]
pub struct WinAcc {
    hist: Option<Histogram<u32>>,
    lag: Option<Histogram<u32>>,
    sent: u64,
    ok: u64,
    errors: BTreeMap<String, u64>,
}

/// One window's client-side numbers.
#[derive(Clone, Default)]
pub struct LatStats {
    pub sent: u64,
    pub ok: u64,
    pub errors: BTreeMap<String, u64>,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    pub mean: f64,
    pub lag_p99: f64,
    pub lag_max: f64,
}

pub fn q<T: hdrhistogram::Counter>(h: &Histogram<T>, p: f64) -> f64 {
    if h.is_empty() {
        f64::NAN
    } else {
        h.value_at_quantile(p) as f64 / 1e3
    }
}

impl WinAcc {
    pub fn summary(self) -> LatStats {
        let h = self.hist.unwrap_or_else(lat_hist);
        let l = self.lag.unwrap_or_else(lat_hist);
        LatStats {
            sent: self.sent,
            ok: self.ok,
            errors: self.errors,
            p50: q(&h, 0.5),
            p90: q(&h, 0.9),
            p99: q(&h, 0.99),
            p999: q(&h, 0.999),
            max: if h.is_empty() {
                f64::NAN
            } else {
                h.max() as f64 / 1e3
            },
            mean: if h.is_empty() {
                f64::NAN
            } else {
                h.mean() / 1e3
            },
            lag_p99: q(&l, 0.99),
            lag_max: if l.is_empty() {
                f64::NAN
            } else {
                l.max() as f64 / 1e3
            },
        }
    }
}

pub struct Acc {
    pub open: BTreeMap<u64, WinAcc>,
    pub done: BTreeMap<u64, LatStats>,
    /// Every answer after the warm-up windows.
    pub total: Histogram<u64>,
    pub warm_windows: u64,
    /// Answers whose window was already summarised (should stay 0).
    pub late: u64,
}

impl Acc {
    pub fn sent(&mut self, w: u64, lag_us: u64) {
        let a = self.open.entry(w).or_default();
        a.sent += 1;
        a.lag
            .get_or_insert_with(lat_hist)
            .saturating_record(lag_us.max(1));
    }

    pub fn answered(&mut self, w: u64, us: u64, res: Result<(), tonic::Code>) {
        let Some(a) = self.open.get_mut(&w) else {
            self.late += 1;
            return;
        };
        match res {
            Ok(()) => {
                a.ok += 1;
                a.hist.get_or_insert_with(lat_hist).saturating_record(us);
                if w >= self.warm_windows {
                    self.total.saturating_record(us);
                }
            }
            Err(code) => *a.errors.entry(format!("{code:?}")).or_insert(0) += 1,
        }
    }

    /// Summarises the windows before `upto`.
    pub fn finalize(&mut self, upto: u64) -> Vec<(u64, LatStats)> {
        let keys: Vec<u64> = self.open.range(..upto).map(|(k, _)| *k).collect();
        let mut out = Vec::new();
        for k in keys {
            let s = self.open.remove(&k).unwrap().summary();
            self.done.insert(k, s.clone());
            out.push((k, s));
        }
        out
    }
}

/// The server numbers of one scrape.
#[derive(Clone, Copy, Debug)]
pub struct Snap {
    pub t: f64,
    pub rss: f64,
    pub cpu: f64,
    pub depth: f64,
    pub fds: f64,
    pub threads: f64,
    pub batch_sum: f64,
    pub batch_count: f64,
    pub queue_sum: f64,
    pub queue_count: f64,
    pub compute_sum: f64,
    pub loadavg: f64,
}

pub fn loadavg() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(f64::NAN)
}

impl Snap {
    pub fn of(s: &Scrape, t: f64) -> Snap {
        let g = |n: &str| {
            s.get(n)
                .map(|m| m.values().sum::<f64>())
                .unwrap_or(f64::NAN)
        };
        Snap {
            t,
            rss: g("process_resident_memory_bytes"),
            cpu: g("process_cpu_seconds_total"),
            depth: g("evadrive_queue_depth"),
            fds: g("process_open_fds"),
            threads: g("process_threads"),
            batch_sum: g("evadrive_batch_size_sum"),
            batch_count: g("evadrive_batch_size_count"),
            queue_sum: g("evadrive_queue_duration_seconds_sum"),
            queue_count: g("evadrive_queue_duration_seconds_count"),
            compute_sum: g("evadrive_compute_duration_seconds_sum"),
            loadavg: loadavg(),
        }
    }
}

/// A window's server-side samples.
#[derive(Default, Clone)]
pub struct SrvAcc {
    pub first: Option<Snap>,
    pub last: Option<Snap>,
    pub n: u64,
    pub depth_sum: f64,
    pub depth_max: f64,
    pub rss_sum: f64,
    pub rss_n: u64,
    pub rss_max: f64,
}

impl SrvAcc {
    pub fn add(&mut self, s: Snap) {
        self.first.get_or_insert(s);
        self.last = Some(s);
        self.n += 1;
        if s.depth.is_finite() {
            self.depth_sum += s.depth;
            self.depth_max = self.depth_max.max(s.depth);
        }
        if s.rss.is_finite() {
            self.rss_sum += s.rss;
            self.rss_n += 1;
            self.rss_max = self.rss_max.max(s.rss);
        }
    }
}
