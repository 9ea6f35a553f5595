//! Command-line flags, each also settable by environment variable.
use std::net::SocketAddr;
use std::path::PathBuf;

/// `--http2-max-frame-bytes`'s default, 1 MiB: a paper-size scene (0.5 MiB) crosses in one
/// frame instead of 32 (server/BENCH.md has the paired runs behind it).
pub const DEFAULT_HTTP2_MAX_FRAME_BYTES: u32 = 1 << 20;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendChoice {
    /// A hardware GPU adapter when there is one, else the CPU.
    Auto,
    Cpu,
    Wgpu,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PrecisionChoice {
    F32,
    Bf16,
}

/// MCAP chunk compression of recordings; the official readers (Python `mcap`, the `mcap` CLI,
/// Foxglove) decode all three.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RecordCompression {
    Zstd,
    Lz4,
    None,
}

#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Exit 0 when the server on this host is SERVING, 1 otherwise: asks `/readyz` on
    /// --metrics-addr (the container's HEALTHCHECK; reads the same EVADRIVE_* variables).
    Probe {
        /// Seconds to wait for the answer.
        #[arg(long, default_value_t = 2)]
        timeout_s: u64,
    },
}

#[derive(Debug, clap::Parser)]
#[command(
    name = "evadrive-server",
    version,
    about = "gRPC planning service for the EvaDrive head"
)]
pub struct Args {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Model folder (manifest.json, actor.safetensors, critic.safetensors); the embedded
    /// default model when absent.
    #[arg(long, env = "EVADRIVE_MODEL")]
    pub model: Option<PathBuf>,
    /// gRPC listen address.
    #[arg(long, env = "EVADRIVE_ADDR", default_value = "127.0.0.1:50051")]
    pub addr: SocketAddr,
    /// Prometheus /metrics listen address.
    #[arg(long, env = "EVADRIVE_METRICS_ADDR", default_value = "127.0.0.1:9090")]
    pub metrics_addr: SocketAddr,
    /// KServe v2 HTTP/JSON listen address (Triton's REST API with the binary tensor data
    /// extension; the same token and TLS as gRPC). Off unless set (Triton uses port 8000).
    #[arg(long, env = "EVADRIVE_HTTP_ADDR")]
    pub http_addr: Option<SocketAddr>,
    #[arg(long, env = "EVADRIVE_BACKEND", value_enum, default_value = "auto")]
    pub backend: BackendChoice,
    /// The CPU backend's layer products: `f32`, or `bf16` (bfloat16 products with float32
    /// accumulation on AMX or AVX512-BF16, detected at start; the float32 path where the CPU
    /// has neither; `EVADRIVE_CPU_ISA=amx|avx512bf16|emulated|f32` forces a kernel). The kernel
    /// in use is ModelInfo's `backend` and the `evadrive_model_info` metric's labels. A GPU
    /// backend refuses `bf16`.
    #[arg(long, env = "EVADRIVE_PRECISION", value_enum, default_value = "f32")]
    pub precision: PrecisionChoice,
    /// Let `--backend wgpu` run on a software Vulkan adapter (lavapipe/llvmpipe, device type
    /// CPU), which it refuses otherwise: on a GPU machine whose container lacks the vendor's
    /// Vulkan driver it would quietly serve from the CPU. For tests and machines without a GPU.
    #[arg(long, env = "EVADRIVE_ALLOW_SOFTWARE_ADAPTER")]
    pub allow_software: bool,
    /// Most scenes in one engine batch.
    #[arg(long, env = "EVADRIVE_MAX_BATCH", default_value_t = 32)]
    pub max_batch: usize,
    /// Most scenes waiting; beyond it requests get RESOURCE_EXHAUSTED.
    #[arg(long, env = "EVADRIVE_MAX_QUEUE", default_value_t = 256)]
    pub max_queue: usize,
    /// Longest a batch waits for more scenes, in microseconds (0: never wait).
    #[arg(long, env = "EVADRIVE_MAX_QUEUE_DELAY_US", default_value_t = 2000)]
    pub max_queue_delay_us: u64,
    /// Largest accepted gRPC request message. Default: four times the model's largest valid
    /// request (one scene for the native API, --max-batch scenes for KServe), at least 1 MiB;
    /// tonic reserves a frame's declared length as it reads its header, so a tight limit is
    /// the memory bound per stream.
    #[arg(long, env = "EVADRIVE_MAX_MESSAGE_BYTES")]
    pub max_message_bytes: Option<usize>,
    /// Seconds a TLS handshake may take before the connection is dropped.
    #[arg(long, env = "EVADRIVE_TLS_HANDSHAKE_TIMEOUT_S", default_value_t = 10)]
    pub tls_handshake_timeout_s: u64,
    /// Close connections older than this many seconds (0: never), so clients rebalance
    /// across replicas; in-flight calls get --max-connection-age-grace-s to finish.
    #[arg(long, env = "EVADRIVE_MAX_CONNECTION_AGE_S", default_value_t = 1800)]
    pub max_connection_age_s: u64,
    #[arg(
        long,
        env = "EVADRIVE_MAX_CONNECTION_AGE_GRACE_S",
        default_value_t = 60
    )]
    pub max_connection_age_grace_s: u64,
    /// Most scenes of one PlanStream in flight at once; beyond it the server stops reading
    /// that stream (backpressure on it alone), so one stream cannot fill the queue.
    #[arg(long, env = "EVADRIVE_MAX_STREAM_INFLIGHT", default_value_t = 32)]
    pub max_stream_inflight: usize,
    /// Most open connections on each listener (gRPC, --http-addr, metrics); one more is
    /// accepted and closed at once, counted in evadrive_refused_connections_total{listener}
    /// and logged. 2048: three full listeners (6144 descriptors) stay well under a container's
    /// usual limit of 10 000 open files, with room for the model, recordings and the engine,
    /// while one replica behind a load balancer rarely sees more than a few hundred callers.
    #[arg(long, env = "EVADRIVE_MAX_CONNECTIONS", default_value_t = 2048,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub max_connections: u64,
    /// Seconds a caller has to send a request's headers on every listener: HTTP/1 from the
    /// accept or the head's first byte, gRPC (HTTP/2) the connection preface from the accept;
    /// then the connection is closed. 10: headers are a few hundred bytes, so a real client
    /// sends them in one round trip; HAProxy's documented `timeout http-request` is 10 s
    /// (nginx's client_header_timeout default, 60 s, leaves a slowloris six times as long).
    #[arg(long, env = "EVADRIVE_HEADER_TIMEOUT_S", default_value_t = 10,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub header_timeout_s: u64,
    /// Longest wait, in seconds, for the next piece of a request body (nginx's
    /// client_body_timeout semantics: between reads, not for the whole body, so a large body
    /// on a slow link still arrives): HTTP/1 answers 408 and closes, a gRPC call fails
    /// (PlanStream and reflection, bidirectional streams whose callers may pause, are
    /// exempt). 30: a stalled upload is seen within half a minute, while a TCP retransmit
    /// backoff on a lossy link (a few seconds) stays far inside it.
    #[arg(long, env = "EVADRIVE_BODY_TIMEOUT_S", default_value_t = 30,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub body_timeout_s: u64,
    /// Seconds a keep-alive connection may stay with no request in flight before it is
    /// closed (HTTP/1 between requests; gRPC without a call, HTTP/2 pings aside). 75: above
    /// the 60 s idle timeout of common load balancers (AWS ALB's default, nginx's upstream
    /// keepalive_timeout), so the balancer, not the server, closes its pooled connections and
    /// never sends a request onto one being closed; nginx's own keepalive_timeout is 75 too.
    /// Behind a balancer that keeps connections longer (GCP's: 600 s), set it above that.
    #[arg(long, env = "EVADRIVE_IDLE_TIMEOUT_S", default_value_t = 75,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub idle_timeout_s: u64,
    /// Most concurrent HTTP/2 streams per connection.
    #[arg(long, env = "EVADRIVE_MAX_CONCURRENT_STREAMS", default_value_t = 256)]
    pub max_concurrent_streams: u32,
    /// Largest HTTP/2 frame the server accepts (SETTINGS_MAX_FRAME_SIZE, 16 KiB to 16 MiB - 1):
    /// a scene's features (0.5 MiB at the paper size) cross in this many bytes a frame.
    #[arg(long, env = "EVADRIVE_HTTP2_MAX_FRAME_BYTES", default_value_t = DEFAULT_HTTP2_MAX_FRAME_BYTES,
          value_parser = clap::value_parser!(u32).range(16384..16_777_216))]
    pub http2_max_frame_bytes: u32,
    /// Seconds the wgpu backend waits for the device to finish one batch (one submission)
    /// before it counts as hung: a fatal device fault, so the server goes NOT_SERVING and
    /// exits non-zero, like a lost device. Must exceed the slowest batch. Default: 30 on a
    /// GPU, 600 on a CPU adapter (lavapipe).
    #[arg(long, env = "EVADRIVE_DEVICE_TIMEOUT_S",
          value_parser = clap::value_parser!(u64).range(1..))]
    pub device_timeout_s: Option<u64>,
    /// Threads the engine may use (0: all cores).
    #[arg(long, env = "EVADRIVE_THREADS", default_value_t = 0)]
    pub threads: usize,
    /// PEM certificate and key: serve TLS.
    #[arg(long, env = "EVADRIVE_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    #[arg(long, env = "EVADRIVE_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificates: require a client certificate signed by one of them (mutual TLS) on
    /// every gRPC call. Not with --http-addr (the HTTP front end does not check client
    /// certificates), so it is refused there rather than left open.
    #[arg(
        long,
        env = "EVADRIVE_TLS_CLIENT_CA",
        requires = "tls_cert",
        conflicts_with = "http_addr"
    )]
    pub tls_client_ca: Option<PathBuf>,
    /// Require `authorization: Bearer <token>` on the planning APIs (health and reflection stay open).
    #[arg(long, env = "EVADRIVE_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
    /// Record every admitted request and its answer as MCAP files in this folder.
    #[arg(long, env = "EVADRIVE_RECORD")]
    pub record: Option<PathBuf>,
    /// Start a new recording file after this many bytes (0: no size limit).
    #[arg(long, env = "EVADRIVE_RECORD_MAX_BYTES", default_value_t = 256 << 20)]
    pub record_max_bytes: u64,
    /// Chunk compression of the recording files (zstd: the smallest; lz4: the fastest).
    #[arg(
        long,
        env = "EVADRIVE_RECORD_COMPRESSION",
        value_enum,
        default_value = "zstd"
    )]
    pub record_compression: RecordCompression,
    /// Keep at most this many bytes of recordings in the folder, deleting the oldest files
    /// (0: no cap).
    #[arg(long, env = "EVADRIVE_RECORD_MAX_TOTAL_BYTES", default_value_t = 8 << 30)]
    pub record_max_total_bytes: u64,
    /// Start a new recording file after this many seconds (0: no age limit).
    #[arg(long, env = "EVADRIVE_RECORD_MAX_SECONDS", default_value_t = 3600)]
    pub record_max_seconds: u64,
    /// Requests waiting for the recording writer; beyond it they are dropped and counted in
    /// evadrive_record_dropped_total.
    #[arg(long, env = "EVADRIVE_RECORD_QUEUE", default_value_t = 1024)]
    pub record_queue: usize,
    /// Reload the model folder (or the embedded model) on SIGHUP, without downtime.
    #[arg(long, env = "EVADRIVE_RELOAD_ON_SIGHUP", default_value_t = true,
          action = clap::ArgAction::Set)]
    pub reload_on_sighup: bool,
    /// Serve KServe's model repository calls: RepositoryModelLoad of the served model reloads
    /// it from --model (behind --auth-token like the other KServe calls); RepositoryIndex.
    #[arg(long, env = "EVADRIVE_REPOSITORY_API", default_value_t = true,
          action = clap::ArgAction::Set)]
    pub repository_api: bool,
    /// Poll --model's files every this many seconds and reload when they change and hold
    /// still for one more poll (0: off).
    #[arg(long, env = "EVADRIVE_WATCH_INTERVAL_S", default_value_t = 0)]
    pub watch_interval_s: u64,
    /// Log as JSON lines.
    #[arg(long, env = "EVADRIVE_LOG_JSON")]
    pub log_json: bool,
    /// OpenTelemetry: export traces with OTLP over gRPC to this collector
    /// (e.g. http://127.0.0.1:4317; https:// for TLS with the webpki roots). A span per planning
    /// request, child of the caller's W3C `traceparent`, with queue, compute and encode spans;
    /// the trace id goes into recordings. Off (no exporter, no spans) unless set.
    #[arg(long, env = "EVADRIVE_OTLP_ENDPOINT")]
    pub otlp_endpoint: Option<String>,
    /// Fault injection for the crash-only tests: the engine panics on its Nth batch (the
    /// warm-up is batch 1). Never set in service; hidden from --help.
    #[arg(long, hide = true)]
    pub inject_engine_panic_at_batch: Option<u64>,
    /// Fault injection for the crash-only tests (wgpu backend only): the device is destroyed,
    /// as a lost one would be, before the Nth batch (the warm-up is batch 1). Never set in
    /// service; hidden from --help.
    #[arg(long, hide = true)]
    pub inject_device_fault_at_batch: Option<u64>,
}

impl Args {
    /// The slow-client limits every listener applies (`listen/`).
    pub fn listen_limits(&self) -> crate::listen::Limits {
        use std::time::Duration;
        crate::listen::Limits {
            max_connections: usize::try_from(self.max_connections).unwrap_or(usize::MAX),
            header_timeout: Duration::from_secs(self.header_timeout_s),
            body_timeout: Duration::from_secs(self.body_timeout_s),
            idle_timeout: Duration::from_secs(self.idle_timeout_s),
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    #[test]
    fn slow_client_limits_have_their_defaults_and_refuse_zero() {
        let l = super::Args::parse_from(["evadrive-server"]).listen_limits();
        let secs = |d: std::time::Duration| d.as_secs();
        assert_eq!(
            (
                l.max_connections,
                secs(l.header_timeout),
                secs(l.body_timeout),
                secs(l.idle_timeout)
            ),
            (2048, 10, 30, 75)
        );
        for flag in [
            "--max-connections",
            "--header-timeout-s",
            "--body-timeout-s",
            "--idle-timeout-s",
        ] {
            assert!(
                super::Args::try_parse_from(["evadrive-server", flag, "0"]).is_err(),
                "{flag} 0 must be refused"
            );
        }
    }
}
