//! The dynamic batcher: one bounded queue for every caller and both APIs, drained by a
//! dedicated engine thread (Triton's dynamic-batcher semantics).
//!
//! A batch takes every queued scene up to `max_batch` at once. It waits for more (at most
//! `max_queue_delay`) only when the batch is not full, the queue is empty, and recent arrivals
//! say another scene is likely to come within the remaining delay; otherwise the engine starts
//! at once, so it never idles while work is queued.
//!
//! Model generations: a reload bumps the queue's generation between two admissions
//! ([`Queue::advance_generation`]); each scene carries the generation it was admitted under, a
//! batch never mixes generations, and the runner is told to switch ([`BatchRunner::switch`])
//! before the first batch of a newer one, so every scene runs on the model it was admitted
//! under and the swap falls between batches.
//!
//! Engine faults are crash-only: a panic of the runner, or a [`Fatal`] it returns (a device
//! fault: lost, uncaptured error, failed readback, timed-out wait), answers its batch with
//! INTERNAL, closes the queue, answers every queued scene with UNAVAILABLE (retry elsewhere)
//! and reports the fault on [`Queue::faults`], so the server goes NOT_SERVING and exits
//! non-zero for its orchestrator to restart it, instead of serving from a broken engine.
//!
//! `runner.rs` holds the interface with the engine ([`BatchRunner`], [`Fatal`]) and what a caller
//! gets back ([`Delivered`]); `tests.rs` drives the queue with fake runners.
mod runner;
#[cfg(test)]
mod tests;

pub use runner::{BatchRunner, Delivered, Fatal};

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch};

use crate::errors::ServeError;
use crate::metrics::Metrics;

struct Job<S, A> {
    scene: S,
    generation: u64,
    enqueued: Instant,
    deadline: Option<Instant>,
    reply: oneshot::Sender<Delivered<A>>,
}

struct State<S, A> {
    jobs: VecDeque<Job<S, A>>,
    closed: bool,
    /// The generation new scenes are admitted under.
    generation: u64,
    /// Exponentially weighted mean gap between arrivals, for the "does waiting help" rule.
    mean_gap: Option<Duration>,
    last_arrival: Option<Instant>,
}

pub struct QueueLimits {
    pub max_batch: usize,
    pub max_queue: usize,
    pub max_queue_delay: Duration,
}

pub struct Queue<S, A> {
    state: Mutex<State<S, A>>,
    ready: Condvar,
    limits: QueueLimits,
    metrics: Arc<Metrics>,
    /// `Some(message)` once the engine has failed.
    fault: watch::Sender<Option<String>>,
}

/// A scene waiting for its answer; dropping it before the answer marks the caller as gone.
pub type Ticket<A> = oneshot::Receiver<Delivered<A>>;

/// What [`Queue::submit_for`] did with a request's scenes.
pub enum Admission<S, A> {
    Admitted(Vec<Ticket<A>>),
    /// Validated against a model no longer current: revalidate against the current one.
    Stale(Vec<S>),
}

impl<S, A> Admission<S, A> {
    pub fn admitted(self) -> Option<Vec<Ticket<A>>> {
        match self {
            Admission::Admitted(t) => Some(t),
            Admission::Stale(_) => None,
        }
    }
}

impl<S: Send + 'static, A: Send + 'static> Queue<S, A> {
    /// Starts the engine thread and returns the queue that feeds it.
    pub fn start<R>(
        runner: R,
        limits: QueueLimits,
        metrics: Arc<Metrics>,
    ) -> (Arc<Self>, std::thread::JoinHandle<()>)
    where
        R: BatchRunner<Scene = S, Answer = A>,
    {
        let queue = Arc::new(Queue {
            state: Mutex::new(State {
                jobs: VecDeque::new(),
                closed: false,
                generation: 0,
                mean_gap: None,
                last_arrival: None,
            }),
            ready: Condvar::new(),
            limits,
            metrics,
            fault: watch::channel(None).0,
        });
        let q = queue.clone();
        let handle = std::thread::Builder::new()
            .name("evadrive-engine".into())
            .spawn(move || q.engine_loop(runner))
            .expect("spawn the engine thread");
        (queue, handle)
    }

    /// Admits all scenes of one request or none of them (a KServe request is one batch of
    /// scenes; a partial admission would answer it half).
    pub fn submit(
        &self,
        scenes: Vec<S>,
        deadline: Option<Instant>,
    ) -> Result<Vec<Ticket<A>>, ServeError> {
        let generation = self.state.lock().unwrap().generation;
        match self.submit_for(generation, scenes, deadline)? {
            Admission::Admitted(t) => Ok(t),
            Admission::Stale(_) => Err(ServeError::Engine("the model changed".into())),
        }
    }

    /// [`Queue::submit`] for scenes validated against `generation`'s model: nothing is
    /// admitted, and the scenes come back, when a reload has made another generation current.
    pub fn submit_for(
        &self,
        generation: u64,
        scenes: Vec<S>,
        deadline: Option<Instant>,
    ) -> Result<Admission<S, A>, ServeError> {
        let mut st = self.state.lock().unwrap();
        if st.generation != generation {
            return Ok(Admission::Stale(scenes));
        }
        if st.closed {
            return Err(ServeError::ShuttingDown);
        }
        if st.jobs.len() + scenes.len() > self.limits.max_queue {
            return Err(ServeError::QueueFull {
                queued: st.jobs.len(),
                capacity: self.limits.max_queue,
            });
        }
        let now = Instant::now();
        if let Some(last) = st.last_arrival {
            let gap = now - last;
            st.mean_gap = Some(match st.mean_gap {
                Some(m) => m.mul_f64(0.8) + gap.mul_f64(0.2),
                None => gap,
            });
        }
        st.last_arrival = Some(now);
        let mut tickets = Vec::with_capacity(scenes.len());
        for scene in scenes {
            let (tx, rx) = oneshot::channel();
            st.jobs.push_back(Job {
                scene,
                generation,
                enqueued: now,
                deadline,
                reply: tx,
            });
            tickets.push(rx);
        }
        self.metrics.queue_depth.set(st.jobs.len() as i64);
        drop(st);
        self.ready.notify_one();
        Ok(Admission::Admitted(tickets))
    }

    /// Makes the next generation current: `publish` runs under the queue's lock with the new
    /// number (to publish the model admissions validate against), so no scene is admitted
    /// between the two. Returns the new generation.
    pub fn advance_generation(&self, publish: impl FnOnce(u64)) -> u64 {
        let mut st = self.state.lock().unwrap();
        st.generation += 1;
        publish(st.generation);
        let g = st.generation;
        drop(st);
        self.ready.notify_all();
        g
    }

    /// Stops admitting; the engine thread finishes every admitted scene, then exits.
    pub fn close(&self) {
        self.state.lock().unwrap().closed = true;
        self.ready.notify_all();
    }

    pub fn depth(&self) -> usize {
        self.state.lock().unwrap().jobs.len()
    }

    /// Becomes `Some(message)` when the engine fails (and stays so).
    pub fn faults(&self) -> watch::Receiver<Option<String>> {
        self.fault.subscribe()
    }

    /// The engine's failure, if it has failed.
    pub fn failed(&self) -> Option<String> {
        self.fault.borrow().clone()
    }

    /// After a fault: no more admissions, every queued scene answered UNAVAILABLE. The fault
    /// is recorded before anyone is answered, so a caller who got an error and then asks
    /// health (or [`Queue::failed`]) already sees it.
    fn fail(&self, message: String) {
        let queued: Vec<_> = {
            let mut st = self.state.lock().unwrap();
            st.closed = true;
            st.jobs.drain(..).collect()
        };
        self.metrics.queue_depth.set(0);
        self.fault.send_replace(Some(message));
        self.ready.notify_all();
        for job in queued {
            let _ = job.reply.send(Delivered {
                answer: Err(ServeError::EngineFailed),
                queue: job.enqueued.elapsed(),
                compute: Duration::ZERO,
                batch_size: 0,
            });
        }
    }

    fn engine_loop<R: BatchRunner<Scene = S, Answer = A>>(&self, mut runner: R) {
        let mut serving = 0;
        while let Some(work) = self.next_batch(serving) {
            let batch = match work {
                Work::Switch(g) => {
                    runner.switch(g);
                    serving = g;
                    continue;
                }
                Work::Batch(b) => b,
            };
            let started = Instant::now();
            let (live, dropped): (Vec<_>, Vec<_>) = batch
                .into_iter()
                .partition(|j| !j.reply.is_closed() && j.deadline.is_none_or(|d| d > started));
            for job in dropped {
                // A passed deadline also closes the reply (tonic drops the handler at the
                // deadline), so it is checked first.
                let reason = if job.deadline.is_some_and(|d| d <= started) {
                    "deadline"
                } else {
                    "cancelled"
                };
                self.metrics.dropped.with_label_values(&[reason]).inc();
                let _ = job.reply.send(Delivered {
                    answer: Err(ServeError::DeadlineExceeded),
                    queue: started - job.enqueued,
                    compute: Duration::ZERO,
                    batch_size: 0,
                });
            }
            if live.is_empty() {
                continue;
            }
            let n = live.len();
            let (scenes, meta): (Vec<_>, Vec<_>) = live
                .into_iter()
                .map(|j| (j.scene, (j.enqueued, j.reply)))
                .unzip();
            let (msg, answer) = match catch_unwind(AssertUnwindSafe(|| runner.run(scenes))) {
                Ok(Ok(answers)) => {
                    self.deliver(meta, answers, started, n);
                    continue;
                }
                Ok(Err(Fatal(msg))) => {
                    tracing::error!(error = %msg, "fatal engine fault; failing this replica");
                    let answer = format!("fatal, this replica is restarting: {msg}");
                    (msg, answer)
                }
                Err(panic) => {
                    let msg = panic_message(panic.as_ref());
                    tracing::error!(error = %msg, "the engine panicked; failing this replica");
                    let answer = format!("engine panicked: {msg}");
                    (msg, answer)
                }
            };
            self.fail(msg);
            for (_, reply) in meta {
                let _ = reply.send(Delivered {
                    answer: Err(ServeError::Engine(answer.clone())),
                    queue: Duration::ZERO,
                    compute: started.elapsed(),
                    batch_size: n,
                });
            }
            return;
        }
    }

    /// A batch's answers to their callers.
    fn deliver(
        &self,
        meta: Vec<(Instant, oneshot::Sender<Delivered<A>>)>,
        answers: Vec<Result<A, ServeError>>,
        started: Instant,
        n: usize,
    ) {
        let compute = started.elapsed();
        self.metrics.batch_size.observe(n as f64);
        for ((enqueued, reply), answer) in meta.into_iter().zip(answers) {
            let queue = started - enqueued;
            self.metrics.queue_duration.observe(queue.as_secs_f64());
            let _ = reply.send(Delivered {
                answer,
                queue,
                compute,
                batch_size: n,
            });
        }
    }

    /// Blocks until there is work (or the queue is closed and drained), then forms a batch of
    /// one generation; a switch first when the oldest queued scene, or the current generation
    /// of an empty queue, is newer than the one `serving` (so an old model is freed promptly).
    fn next_batch(&self, serving: u64) -> Option<Work<S, A>> {
        let mut st = self.state.lock().unwrap();
        while st.jobs.is_empty() {
            if st.generation != serving {
                return Some(Work::Switch(st.generation));
            }
            if st.closed {
                return None;
            }
            st = self.ready.wait(st).unwrap();
        }
        if st.jobs[0].generation != serving {
            return Some(Work::Switch(st.jobs[0].generation));
        }
        let window_end = st.jobs[0].enqueued + self.limits.max_queue_delay;
        loop {
            let now = Instant::now();
            let full = st.jobs.len() >= self.limits.max_batch;
            let remaining = window_end.saturating_duration_since(now);
            let more_likely = st.mean_gap.is_some_and(|g| g < remaining);
            if full || st.closed || remaining.is_zero() || !more_likely {
                break;
            }
            st = self.ready.wait_timeout(st, remaining).unwrap().0;
        }
        let same = st
            .jobs
            .iter()
            .take_while(|j| j.generation == serving)
            .count();
        let take = same.min(self.limits.max_batch);
        let batch: Vec<_> = st.jobs.drain(..take).collect();
        self.metrics.queue_depth.set(st.jobs.len() as i64);
        Some(Work::Batch(batch))
    }
}

/// What the engine thread does next.
enum Work<S, A> {
    Batch(Vec<Job<S, A>>),
    Switch(u64),
}

/// A panic's message: the `&str` or `String` it carried.
fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
}
