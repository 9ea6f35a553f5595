//! The load itself: the scenes and connections requests are sent over ([`Load`]), the open loop
//! (intended send times from the arrival process) and the closed loop (fixed concurrency), and
//! the per-request outcome ([`Shared`]).
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use rand::SeedableRng;
use rand_distr::Distribution;

use crate::args::Arrivals;
use evadrive_client::{self as ec, pb};

pub struct Shared {
    pub hist: Histogram<u64>,
    pub ok: u64,
    pub errors: BTreeMap<String, u64>,
    pub last_done: Instant,
}

impl Shared {
    /// Latencies in microseconds, 1 us to 120 s, 3 significant digits.
    pub fn new() -> Self {
        Shared {
            hist: Histogram::new_with_bounds(1, 120_000_000, 3).unwrap(),
            ok: 0,
            errors: BTreeMap::new(),
            last_done: Instant::now(),
        }
    }
}

pub type Clients = Arc<Vec<ec::Planner>>;

pub fn record(shared: &Mutex<Shared>, from: Instant, res: Result<(), tonic::Code>) {
    let now = Instant::now();
    let us = now.saturating_duration_since(from).as_micros().max(1) as u64;
    let mut s = shared.lock().unwrap();
    s.last_done = s.last_done.max(now);
    match res {
        Ok(()) => {
            s.ok += 1;
            s.hist.saturating_record(us);
        }
        Err(code) => *s.errors.entry(format!("{code:?}")).or_insert(0) += 1,
    }
}

pub async fn send(
    c: &mut ec::Planner,
    req: pb::PlanRequest,
    deadline: Duration,
) -> Result<(), tonic::Code> {
    let mut r = tonic::Request::new(req);
    r.set_timeout(deadline);
    match tokio::time::timeout(deadline + Duration::from_secs(1), c.plan(r)).await {
        Ok(Ok(_)) => Ok(()),
        Ok(Err(s)) => Err(s.code()),
        Err(_) => Err(tonic::Code::DeadlineExceeded),
    }
}

pub struct Load {
    pub clients: Clients,
    pub scenes: Arc<Vec<ec::NamedScene>>,
    pub guidance: u32,
    pub deadline: Duration,
}

impl Load {
    pub fn share(&self) -> Arc<Load> {
        Arc::new(Load {
            clients: self.clients.clone(),
            scenes: self.scenes.clone(),
            guidance: self.guidance,
            deadline: self.deadline,
        })
    }

    pub fn request(&self, i: u64, k: u32) -> pb::PlanRequest {
        let s = &self.scenes[(i % self.scenes.len() as u64) as usize];
        pb::PlanRequest {
            request_id: format!("load-{i}"),
            scene: Some(s.scene.clone()),
            preference: None,
            iterations: k,
            guidance: self.guidance,
            seed: i,
            return_candidates: false,
        }
    }

    pub fn client(&self, i: u64) -> ec::Planner {
        self.clients[(i % self.clients.len() as u64) as usize].clone()
    }

    /// Open loop: intended send times from the arrival process; each request on its own task;
    /// latency from its intended send time.
    pub async fn open(
        &self,
        k: u32,
        rate: f64,
        arrivals: Arrivals,
        max: u64,
        seed: u64,
        duration: f64,
    ) -> (Shared, u64, f64) {
        let shared = Arc::new(Mutex::new(Shared::new()));
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ (k as u64) << 32 ^ rate.to_bits());
        let exp = rand_distr::Exp::new(rate).expect("rate > 0");
        let start = Instant::now() + Duration::from_millis(20);
        let end = start + Duration::from_secs_f64(duration);
        let mut intended = start;
        let mut tasks = Vec::new();
        let mut i = 0u64;
        while intended < end && i < max {
            tokio::time::sleep_until(intended.into()).await;
            let mut c = self.client(i);
            let req = self.request(i, k);
            let sh = shared.clone();
            let deadline = self.deadline;
            let at = intended;
            tasks.push(tokio::spawn(async move {
                let r = send(&mut c, req, deadline).await;
                record(&sh, at, r);
            }));
            i += 1;
            let gap = match arrivals {
                Arrivals::Constant => 1.0 / rate,
                Arrivals::Poisson => exp.sample(&mut rng),
            };
            intended += Duration::from_secs_f64(gap);
        }
        for t in tasks {
            let _ = t.await;
        }
        let s = Arc::try_unwrap(shared).ok().unwrap().into_inner().unwrap();
        let elapsed = s.last_done.saturating_duration_since(start).as_secs_f64();
        (s, i, elapsed)
    }

    /// Closed loop: `n` callers, each waiting for its answer before the next send.
    pub async fn closed(&self, k: u32, n: usize, max: u64, duration: f64) -> (Shared, u64, f64) {
        let shared = Arc::new(Mutex::new(Shared::new()));
        let start = Instant::now();
        let end = start + Duration::from_secs_f64(duration);
        let next = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let mut workers = Vec::new();
        for _ in 0..n {
            let next = next.clone();
            let shared = shared.clone();
            let this = self.share();
            workers.push(tokio::spawn(async move {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if i >= max || Instant::now() >= end {
                        break;
                    }
                    let mut c = this.client(i);
                    let at = Instant::now();
                    let r = send(&mut c, this.request(i, k), this.deadline).await;
                    record(&shared, at, r);
                }
            }));
        }
        for w in workers {
            let _ = w.await;
        }
        let s = Arc::try_unwrap(shared).ok().unwrap().into_inner().unwrap();
        // Every request a caller started was awaited, so sent = answered + failed.
        let sent = s.ok + s.errors.values().sum::<u64>();
        let elapsed = s.last_done.saturating_duration_since(start).as_secs_f64();
        (s, sent, elapsed)
    }
}
