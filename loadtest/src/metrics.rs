//! Scrapes the server's Prometheus text from /metrics (plain HTTP/1.1 over loopback) and
//! turns two scrapes into what happened between them.
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{anyhow, Context, Result};
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// Samples by name, then by label set (`{a="b"}` text, "" for none).
pub type Scrape = BTreeMap<String, BTreeMap<String, f64>>;

pub async fn scrape(addr: SocketAddr) -> Result<Scrape> {
    let text = tokio::time::timeout(Duration::from_secs(5), get(addr))
        .await
        .map_err(|_| anyhow!("scraping http://{addr}/metrics timed out"))??;
    Ok(parse(&text))
}

async fn get(addr: SocketAddr) -> Result<String> {
    let mut s = tokio::net::TcpStream::connect(addr)
        .await
        .with_context(|| {
            format!("scraping http://{addr}/metrics (pass --metrics-addr, or none)")
        })?;
    s.write_all(
        format!("GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes(),
    )
    .await?;
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).await?;
    let text = String::from_utf8_lossy(&buf).to_string();
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .ok_or_else(|| anyhow!("a malformed HTTP answer from {addr}"))?;
    Ok(body)
}

pub fn parse(text: &str) -> Scrape {
    let mut out = Scrape::new();
    for line in text.lines() {
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        let (series, value) = match line.rsplit_once(' ') {
            Some(x) => x,
            None => continue,
        };
        let Ok(v) = value.parse::<f64>() else {
            continue;
        };
        let (name, labels) = match series.find('{') {
            Some(i) => (&series[..i], &series[i..]),
            None => (series, ""),
        };
        out.entry(name.to_string())
            .or_default()
            .insert(labels.to_string(), v);
    }
    out
}

fn total(s: &Scrape, name: &str) -> f64 {
    s.get(name).map(|m| m.values().sum()).unwrap_or(0.0)
}

/// Samples `evadrive_queue_depth` every 100 ms until stopped.
pub struct Sampler {
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Vec<f64>>,
}

impl Sampler {
    pub fn start(addr: SocketAddr) -> Self {
        let (stop, mut rx) = tokio::sync::oneshot::channel();
        let task = tokio::spawn(async move {
            let mut v = Vec::new();
            loop {
                if let Ok(s) = scrape(addr).await {
                    v.push(total(&s, "evadrive_queue_depth"));
                }
                tokio::select! {
                    _ = &mut rx => break,
                    _ = tokio::time::sleep(Duration::from_millis(100)) => {}
                }
            }
            v
        });
        Sampler { stop, task }
    }

    pub async fn stop(self) -> Vec<f64> {
        let _ = self.stop.send(());
        self.task.await.unwrap_or_default()
    }
}

/// The server's view of one point.
#[derive(Default, Debug)]
pub struct Delta {
    pub batches: f64,
    pub batch_mean: f64,
    /// Batches with at most `le` scenes (cumulative, as the histogram has them).
    pub batch_le: BTreeMap<String, f64>,
    pub queue_mean_ms: f64,
    pub compute_mean_ms: f64,
    pub depth_max: f64,
    pub depth_mean: f64,
    pub requests: f64,
}

impl Delta {
    pub fn between(a: &Scrape, b: &Scrape, depth: &[f64]) -> Delta {
        let d = |n: &str| total(b, n) - total(a, n);
        let batches = d("evadrive_batch_size_count");
        let mut batch_le = BTreeMap::new();
        if let Some(m) = b.get("evadrive_batch_size_bucket") {
            for (labels, v) in m {
                let before = a
                    .get("evadrive_batch_size_bucket")
                    .and_then(|x| x.get(labels))
                    .copied()
                    .unwrap_or(0.0);
                let le = labels
                    .split("le=\"")
                    .nth(1)
                    .and_then(|x| x.split('"').next())
                    .unwrap_or("?")
                    .to_string();
                batch_le.insert(le, v - before);
            }
        }
        let ratio = |s: f64, c: f64| if c > 0.0 { s / c } else { 0.0 };
        Delta {
            batches,
            batch_mean: ratio(d("evadrive_batch_size_sum"), batches),
            batch_le,
            queue_mean_ms: 1e3
                * ratio(
                    d("evadrive_queue_duration_seconds_sum"),
                    d("evadrive_queue_duration_seconds_count"),
                ),
            compute_mean_ms: 1e3
                * ratio(
                    d("evadrive_compute_duration_seconds_sum"),
                    d("evadrive_compute_duration_seconds_count"),
                ),
            depth_max: depth.iter().cloned().fold(0.0, f64::max),
            depth_mean: ratio(depth.iter().sum(), depth.len() as f64),
            requests: d("evadrive_requests_total"),
        }
    }

    pub fn json(&self) -> Value {
        json!({
            "batches": self.batches, "batch_size_mean": self.batch_mean,
            "batch_size_le": self.batch_le, "queue_wait_mean_ms": self.queue_mean_ms,
            "compute_per_batch_mean_ms": self.compute_mean_ms,
            "queue_depth_max": self.depth_max, "queue_depth_mean": self.depth_mean,
            "requests": self.requests,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deltas_of_histograms() {
        let a = parse(
            "# HELP x\nevadrive_batch_size_bucket{le=\"1\"} 2\nevadrive_batch_size_bucket{le=\"2\"} 3\n\
             evadrive_batch_size_sum 4\nevadrive_batch_size_count 3\nevadrive_queue_depth 0\n",
        );
        let b = parse(
            "evadrive_batch_size_bucket{le=\"1\"} 2\nevadrive_batch_size_bucket{le=\"2\"} 5\n\
             evadrive_batch_size_sum 8\nevadrive_batch_size_count 5\n\
             evadrive_requests_total{api=\"native\",code=\"OK\"} 7\n",
        );
        let d = Delta::between(&a, &b, &[1.0, 3.0]);
        assert_eq!(d.batches, 2.0);
        assert_eq!(d.batch_mean, 2.0);
        assert_eq!(d.batch_le["2"], 2.0);
        assert_eq!(d.depth_max, 3.0);
        assert_eq!(d.requests, 7.0);
    }
}
