//! The writer thread: turns each [`PlanRecord`] into MCAP messages, rotates files by size and
//! age, keeps the folder within its total size cap, and backs off after a failed write.
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use evadrive_proto::planner as pb;
use evadrive_proto::recording::files_in;
use prost::Message;

use crate::metrics::Metrics;
use crate::model::ServedModel;
use crate::queue::Delivered;
use crate::retention::Retention;

use super::exact_weights::exact_weights;
use super::mcap_file::OpenFile;
use super::plan_record::{Outcome, PlanRecord};
use super::scene::scene_update;

/// Where and how to record.
#[derive(Clone, Debug)]
pub struct Options {
    pub dir: PathBuf,
    /// Start a new file once this many bytes are written (0: no size limit).
    pub max_bytes: u64,
    /// Start a new file once the current one is this old (zero: no age limit).
    pub max_age: Duration,
    /// Records waiting for the writer; beyond it they are dropped and counted.
    pub queue: usize,
    /// Cap on the folder's total recording bytes, oldest files deleted first (0: no cap).
    pub max_total_bytes: u64,
    /// Chunk compression.
    pub compression: crate::config::RecordCompression,
}

/// What the recorder sends the writer thread.
pub(super) enum Msg {
    Plan(Box<PlanRecord>),
    Stop,
}

pub(super) struct Writer {
    opts: Options,
    dims: Arc<ServedModel>,
    backend: String,
    metrics: Arc<Metrics>,
    file: Option<OpenFile>,
    files: u32,
    seq: u32,
    retention: Retention,
}

fn nanos(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH).unwrap_or_default().as_nanos() as u64
}

impl Writer {
    pub(super) fn new(
        opts: Options,
        dims: Arc<ServedModel>,
        backend: String,
        metrics: Arc<Metrics>,
    ) -> Self {
        Writer {
            retention: Retention::new(opts.max_total_bytes),
            opts,
            dims,
            backend,
            metrics,
            file: None,
            files: 0,
            seq: 0,
        }
    }

    pub(super) fn run(&mut self, rx: Receiver<Msg>) {
        loop {
            match rx.recv_timeout(Duration::from_secs(1)) {
                Ok(Msg::Plan(r)) => {
                    let n = r.requests.len() as u64;
                    if self.retention.backing_off() {
                        self.metrics
                            .record_dropped
                            .with_label_values(&["backoff"])
                            .inc_by(n);
                    } else if let Err(e) = self.write(&r) {
                        let wait = self.retention.failed();
                        tracing::error!(error = %e, backoff_s = wait.as_secs(),
                            "recording: write failed; closing the file and backing off");
                        self.metrics
                            .record_dropped
                            .with_label_values(&["write_error"])
                            .inc_by(n);
                        self.file = None;
                    } else {
                        self.retention.succeeded();
                        self.metrics.recorded.inc_by(n);
                    }
                }
                Ok(Msg::Stop) | Err(RecvTimeoutError::Disconnected) => break,
                Err(RecvTimeoutError::Timeout) => {
                    // Idle: put what is buffered on disk, and honour the age limit.
                    if let Err(e) = self.tick() {
                        tracing::error!(error = %e, "recording: flush failed");
                        self.file = None;
                    }
                }
            }
        }
        self.close_file();
    }

    fn tick(&mut self) -> anyhow::Result<()> {
        if self.due() {
            self.close_file();
        } else if let Some(f) = &mut self.file {
            f.mcap.flush()?;
        }
        Ok(())
    }

    /// Keeps the folder within `--record-max-total-bytes` (the open file is never deleted).
    fn prune(&mut self) {
        let Ok(files) = files_in(&self.opts.dir) else {
            return;
        };
        let current = self.file.as_ref().map(|f| f.path.clone());
        for path in self.retention.prune(&files, current.as_deref()) {
            tracing::info!(path = %path.display(), "recording: deleted (total size cap)");
            self.metrics.record_deleted.inc();
        }
    }

    fn due(&self) -> bool {
        let Some(f) = &self.file else { return false };
        // What is on disk plus what finish() will write, so the closed file is within one chunk
        // of --record-max-bytes (one record per file when the schemas alone exceed it).
        let size = f.size.load(std::sync::atomic::Ordering::Relaxed) + f.summary;
        (self.opts.max_bytes > 0 && size >= self.opts.max_bytes)
            || (!self.opts.max_age.is_zero() && f.opened.elapsed() >= self.opts.max_age)
    }

    fn close_file(&mut self) {
        if let Some(mut f) = self.file.take() {
            match f.mcap.finish() {
                Ok(_) => tracing::info!(path = %f.path.display(), "recording: file closed"),
                Err(e) => {
                    tracing::error!(path = %f.path.display(), error = %e, "recording: finish failed")
                }
            }
        }
    }

    fn open(&mut self) -> anyhow::Result<()> {
        let ms = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default()
            .as_millis();
        let path = self.opts.dir.join(format!(
            "evadrive-{ms}-{}-{:04}.mcap",
            std::process::id(),
            self.files
        ));
        self.files += 1;
        let f = OpenFile::create(
            path,
            self.opts.compression,
            self.opts.max_bytes,
            &self.dims,
            &self.backend,
        )?;
        tracing::info!(path = %f.path.display(), "recording: file opened");
        self.file = Some(f);
        Ok(())
    }

    fn write(&mut self, r: &PlanRecord) -> anyhow::Result<()> {
        if self.due() {
            self.close_file();
        }
        // A file opened after a reload names the model serving then.
        self.dims = r.dims.clone();
        if self.file.is_none() {
            self.open()?;
            self.prune();
        }
        let dims = r.dims.clone();
        let log_time = nanos(r.arrival);
        let publish_time = nanos(r.answered);
        for (i, (req, meta)) in r.requests.iter().zip(&r.meta).enumerate() {
            let fixed;
            let req = if r.rebuilt {
                fixed = exact_weights(req.clone(), meta.preference);
                &fixed
            } else {
                req
            };
            self.seq = self.seq.wrapping_add(1);
            let seq = self.seq;
            let f = self.file.as_mut().expect("opened above");
            let header = |channel_id, publish_time| mcap::records::MessageHeader {
                channel_id,
                sequence: seq,
                log_time,
                publish_time,
            };
            f.mcap
                .write_to_known_channel(&header(f.ch.request, log_time), &req.encode_to_vec())?;
            if let Some((trace_id, span_id)) = &r.trace {
                let channel = f.trace_channel()?;
                let t = pb::TraceContext {
                    sequence: seq,
                    trace_id: trace_id.clone(),
                    span_id: span_id.clone(),
                };
                f.mcap
                    .write_to_known_channel(&header(channel, log_time), &t.encode_to_vec())?;
            }
            let failed = |code: i32, message: String| pb::PlanError {
                request_id: req.request_id.clone(),
                code,
                message,
            };
            match &r.outcome {
                Outcome::Refused(code, msg) => {
                    let e = failed(*code, msg.clone());
                    f.mcap.write_to_known_channel(
                        &header(f.ch.error, publish_time),
                        &e.encode_to_vec(),
                    )?;
                }
                Outcome::Answered(answers) => {
                    let (answer, queue, compute, batch) = &answers[i];
                    match answer {
                        Err(e) => {
                            let e = failed(e.code() as i32, e.to_string());
                            f.mcap.write_to_known_channel(
                                &header(f.ch.error, publish_time),
                                &e.encode_to_vec(),
                            )?;
                        }
                        Ok(a) => {
                            let resp = crate::planner::response(
                                &dims,
                                req.request_id.clone(),
                                crate::planner::Resolved {
                                    preference: meta.preference,
                                    iterations: meta.iterations,
                                    guidance: meta.guidance,
                                },
                                Delivered {
                                    answer: Ok(a.clone()),
                                    queue: *queue,
                                    compute: *compute,
                                    batch_size: *batch,
                                },
                                req.return_candidates,
                            )?;
                            f.mcap.write_to_known_channel(
                                &header(f.ch.response, publish_time),
                                &resp.encode_to_vec(),
                            )?;
                            let picture = scene_update(&dims, r, meta, a, req, seq);
                            f.mcap.write_to_known_channel(
                                &header(f.ch.scene, publish_time),
                                &picture.encode_to_vec(),
                            )?;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}
