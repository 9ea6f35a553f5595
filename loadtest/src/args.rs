//! The command line of `evadrive-loadtest`: the modes, the arrival processes, every flag, and
//! the check that the target is one the user named (loopback unless --allow-remote).
use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Parser, ValueEnum};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    /// Requests at a target rate, each on its own task; none waits on an earlier answer.
    Open,
    /// A fixed number of callers, each sending its next request when the last is answered.
    Closed,
    /// A soak: --vehicles periodic --hz planners (each with its own phase) for --soak-seconds,
    /// reported per --window-seconds, with the drift of p50, p99 and server RSS.
    Paced,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Arrivals {
    Constant,
    Poisson,
}

#[derive(Parser, Debug)]
#[command(
    name = "evadrive-loadtest",
    version,
    about = "Load generator for the EvaDrive planning service",
    // A flag given twice takes its last value, so a script (tests/readme) can shorten a
    // command it copies by appending `--duration 1`.
    args_override_self = true
)]
pub struct Args {
    /// gRPC address of the server. Only loopback unless --allow-remote.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub addr: String,
    /// The server's metrics address (/metrics is scraped during each point); "none" to skip.
    #[arg(long, default_value = "127.0.0.1:9090")]
    pub metrics_addr: String,
    /// Allow a non-loopback --addr (you named the address you mean to load).
    #[arg(long)]
    pub allow_remote: bool,
    #[arg(long, value_enum, default_value = "open")]
    pub mode: Mode,
    #[arg(long, value_enum, default_value = "poisson")]
    pub arrivals: Arrivals,
    /// Open loop: target rates in requests/s, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "5,10")]
    pub rates: Vec<f64>,
    /// Closed loop: concurrencies, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,4")]
    pub concurrency: Vec<usize>,
    /// Iteration counts K, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,4")]
    pub ks: Vec<u32>,
    /// Guidance M (0: the model's default).
    #[arg(long, default_value_t = 0)]
    pub guidance: u32,
    /// Seconds of load per point (a point ends at this or at --max-requests, whichever first).
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// Most requests per point.
    #[arg(long, default_value_t = 2000)]
    pub max_requests: u64,
    /// Unmeasured seconds before each point.
    #[arg(long, default_value_t = 1.0)]
    pub warmup: f64,
    /// Deadline of each request in seconds; later answers count as DEADLINE_EXCEEDED.
    #[arg(long, default_value_t = 10.0)]
    pub deadline: f64,
    /// Scenes from an MCAP recording (file or folder); default: the default scene set.
    #[arg(long)]
    pub recording: Option<PathBuf>,
    /// Folder of the default scene set (`<model>.safetensors`).
    #[arg(long)]
    pub scenes: Option<PathBuf>,
    /// gRPC connections the requests are spread over.
    #[arg(long, default_value_t = 4)]
    pub connections: usize,
    /// Where results.json, results.csv and plot.svg go.
    #[arg(long, default_value = "loadtest-out")]
    pub out: PathBuf,
    /// Seed of the arrival process.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Paced: vehicles, each a periodic planner at --hz with its own phase.
    #[arg(long, default_value_t = 20)]
    pub vehicles: usize,
    /// Paced: planning rate per vehicle (Hz).
    #[arg(long, default_value_t = 10.0)]
    pub hz: f64,
    /// Paced: length of the soak in seconds (a multiple of --window-seconds).
    #[arg(long, default_value_t = 60.0)]
    pub soak_seconds: f64,
    /// Paced: seconds per reported window.
    #[arg(long, default_value_t = 10.0)]
    pub window_seconds: f64,
    /// Paced: seconds between /metrics scrapes (RSS, queue depth, counters).
    #[arg(long, default_value_t = 0.1)]
    pub sample_seconds: f64,
    /// Paced: the first seconds (allocator and cache growth) are reported but left out of
    /// every slope.
    #[arg(long, default_value_t = 60.0)]
    pub drift_warmup_seconds: f64,
    /// Paced: a latency slope is a drift only from this many percent of its mean per hour.
    #[arg(long, default_value_t = 5.0)]
    pub drift_latency_pct_per_h: f64,
    /// Paced: an RSS slope is a drift only from this many MiB per hour.
    #[arg(long, default_value_t = 1.0)]
    pub drift_rss_mib_per_h: f64,
    /// Paced: after the soak, an open-loop point with constant arrivals at this rate (req/s)
    /// and the same K, to compare with saturation (0: none).
    #[arg(long, default_value_t = 0.0)]
    pub saturate_rate: f64,
    /// Paced: seconds of the saturating point.
    #[arg(long, default_value_t = 20.0)]
    pub saturate_seconds: f64,
    /// Paced: before the soak, this many unmeasured seconds at --saturate-rate (the queue full),
    /// so the server's memory high-water mark is reached before the first window (0: none).
    #[arg(long, default_value_t = 0.0)]
    pub prime_seconds: f64,
    /// Paced: recompute the drift of DIR/soak.json's windows (and its plot) with this build and
    /// the --drift-* thresholds, then exit; nothing is sent.
    #[arg(long, value_name = "DIR")]
    pub reanalyze: Option<PathBuf>,
    /// Open or closed loop: redraw DIR/plot.svg from DIR/results.json with this build, then
    /// exit; nothing is sent.
    #[arg(long, value_name = "DIR", conflicts_with = "reanalyze")]
    pub replot: Option<PathBuf>,
}

pub fn check_target(addr: &str, allow_remote: bool) -> Result<()> {
    let host = addr
        .split("://")
        .last()
        .unwrap_or(addr)
        .trim_end_matches('/');
    let resolved: Vec<SocketAddr> = host
        .to_socket_addrs()
        .with_context(|| format!("cannot resolve {host:?}"))?
        .collect();
    let loopback = !resolved.is_empty() && resolved.iter().all(|a| a.ip().is_loopback());
    if !loopback && !allow_remote {
        bail!("{addr} is not a loopback address; pass --allow-remote to load a server you named");
    }
    Ok(())
}
