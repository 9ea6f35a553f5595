//! Prometheus metrics, served on their own HTTP port at /metrics.
use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge,
    IntGaugeVec, Opts, Registry, TextEncoder,
};

/// The `listener` label values of the connection metrics (listen/ serves one of each).
pub const LISTENERS: [&str; 3] = ["grpc", "http", "metrics"];

pub struct Metrics {
    pub registry: Registry,
    pub request_duration: HistogramVec,
    pub queue_duration: Histogram,
    pub compute_duration: HistogramVec,
    pub batch_size: Histogram,
    pub front_size: Histogram,
    pub requests: IntCounterVec,
    pub rounds: IntCounterVec,
    pub queue_depth: IntGauge,
    pub dropped: IntCounterVec,
    pub model_info: IntGaugeVec,
    pub reloads: IntCounterVec,
    pub recorded: IntCounter,
    pub record_dropped: IntCounterVec,
    pub record_deleted: IntCounter,
    /// Open connections per listener (`grpc`, `http`, `metrics`), at most --max-connections.
    pub open_connections: IntGaugeVec,
    /// Connections closed at accept because the listener was at --max-connections.
    pub refused_connections: IntCounterVec,
    /// Connections closed by a slow-client limit: `header` (--header-timeout-s), `body`
    /// (--body-timeout-s), `idle` (--idle-timeout-s).
    pub connection_timeouts: IntCounterVec,
}

const LATENCY_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0,
];

impl Metrics {
    pub fn new() -> Self {
        let registry = Registry::new();
        let hist = |name: &str, help: &str, buckets: &[f64], labels: &[&str]| {
            let v = HistogramVec::new(
                HistogramOpts::new(name, help).buckets(buckets.to_vec()),
                labels,
            )
            .unwrap();
            registry.register(Box::new(v.clone())).unwrap();
            v
        };
        let request_duration = hist(
            "evadrive_request_duration_seconds",
            "Time from admission to answer, per scene.",
            LATENCY_BUCKETS,
            &["api", "iterations"],
        );
        let queue_duration = hist(
            "evadrive_queue_duration_seconds",
            "Time a scene waited in the batching queue.",
            LATENCY_BUCKETS,
            &[],
        )
        .with_label_values(&[] as &[&str]);
        let compute_duration = hist(
            "evadrive_compute_duration_seconds",
            "Engine time per batch.",
            LATENCY_BUCKETS,
            &["backend"],
        );
        let batch_size = hist(
            "evadrive_batch_size",
            "Scenes per engine batch.",
            &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0],
            &[],
        )
        .with_label_values(&[] as &[&str]);
        let front_size = hist(
            "evadrive_pareto_front_size",
            "Pareto front size per round.",
            &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0],
            &[],
        )
        .with_label_values(&[] as &[&str]);
        let counter = |name: &str, help: &str, labels: &[&str]| {
            let v = IntCounterVec::new(Opts::new(name, help), labels).unwrap();
            registry.register(Box::new(v.clone())).unwrap();
            v
        };
        let requests = counter(
            "evadrive_requests_total",
            "Finished scene requests by API and gRPC status code.",
            &["api", "code"],
        );
        let rounds = counter(
            "evadrive_rounds_total",
            "Multi-round loop rounds computed.",
            &["iterations"],
        );
        let dropped = counter(
            "evadrive_dropped_requests_total",
            "Admitted scenes dropped before compute (deadline passed or caller gone).",
            &["reason"],
        );
        for reason in ["deadline", "cancelled"] {
            dropped.with_label_values(&[reason]);
        }
        let recorded = IntCounter::new(
            "evadrive_recorded_total",
            "Scenes written to the MCAP recording (--record).",
        )
        .unwrap();
        registry.register(Box::new(recorded.clone())).unwrap();
        let record_dropped = counter(
            "evadrive_record_dropped_total",
            "Scenes the recorder could not write (queue_full: its channel was full; write_error; \
             backoff: writes suspended after an error; stopped).",
            &["reason"],
        );
        for reason in ["queue_full", "write_error", "backoff", "stopped"] {
            record_dropped.with_label_values(&[reason]);
        }
        let reloads = counter(
            "evadrive_model_reloads_total",
            "Model reloads (SIGHUP, RepositoryModelLoad, --watch-interval-s), by result (ok, \
             failed: the old model kept serving).",
            &["result"],
        );
        for result in ["ok", "failed"] {
            reloads.with_label_values(&[result]);
        }
        let record_deleted = IntCounter::new(
            "evadrive_record_deleted_files_total",
            "Recording files deleted to keep the folder within --record-max-total-bytes.",
        )
        .unwrap();
        registry.register(Box::new(record_deleted.clone())).unwrap();
        let queue_depth =
            IntGauge::new("evadrive_queue_depth", "Scenes waiting in the queue.").unwrap();
        registry.register(Box::new(queue_depth.clone())).unwrap();
        let gauge = |name: &str, help: &str, labels: &[&str]| {
            let v = IntGaugeVec::new(Opts::new(name, help), labels).unwrap();
            registry.register(Box::new(v.clone())).unwrap();
            v
        };
        let model_info = gauge(
            "evadrive_model_info",
            "The model serving new requests (value 1); its version moves on a reload.",
            &["model", "format_version", "backend", "adapter", "version"],
        );
        let build_info = gauge(
            "evadrive_build_info",
            "The server build (value 1).",
            &["version"],
        );
        build_info
            .with_label_values(&[env!("CARGO_PKG_VERSION")])
            .set(1);
        let open_connections = gauge(
            "evadrive_open_connections",
            "Open connections per listener (grpc, http, metrics); at most --max-connections.",
            &["listener"],
        );
        let refused_connections = counter(
            "evadrive_refused_connections_total",
            "Connections closed at accept because the listener had --max-connections open.",
            &["listener"],
        );
        let connection_timeouts = counter(
            "evadrive_connection_timeouts_total",
            "Connections closed by a slow-client limit (limit: header, body, idle).",
            &["listener", "limit"],
        );
        for listener in LISTENERS {
            open_connections.with_label_values(&[listener]);
            refused_connections.with_label_values(&[listener]);
            for limit in ["header", "body", "idle"] {
                connection_timeouts.with_label_values(&[listener, limit]);
            }
        }
        // process_resident_memory_bytes, process_cpu_seconds_total, process_open_fds, ...:
        // what a soak test (loadtest --mode paced) and a memory alert watch.
        #[cfg(target_os = "linux")]
        registry
            .register(Box::new(
                prometheus::process_collector::ProcessCollector::for_self(),
            ))
            .unwrap();
        Metrics {
            registry,
            request_duration,
            queue_duration,
            compute_duration,
            batch_size,
            front_size,
            requests,
            rounds,
            queue_depth,
            dropped,
            model_info,
            reloads,
            recorded,
            record_dropped,
            record_deleted,
            open_connections,
            refused_connections,
            connection_timeouts,
        }
    }

    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .expect("text encoding never fails");
        String::from_utf8(buf).expect("prometheus text is UTF-8")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}
