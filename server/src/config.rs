//! Command-line flags, each also settable by environment variable.
use std::net::SocketAddr;
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendChoice {
    /// A hardware GPU adapter when there is one, else the CPU.
    Auto,
    Cpu,
    Wgpu,
}

#[derive(Debug, clap::Parser)]
#[command(
    name = "evadrive-server",
    version,
    about = "gRPC planning service for the EvaDrive head"
)]
pub struct Args {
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
    #[arg(long, env = "EVADRIVE_BACKEND", value_enum, default_value = "auto")]
    pub backend: BackendChoice,
    /// Most scenes in one engine batch.
    #[arg(long, env = "EVADRIVE_MAX_BATCH", default_value_t = 32)]
    pub max_batch: usize,
    /// Most scenes waiting; beyond it requests get RESOURCE_EXHAUSTED.
    #[arg(long, env = "EVADRIVE_MAX_QUEUE", default_value_t = 256)]
    pub max_queue: usize,
    /// Longest a batch waits for more scenes, in microseconds (0: never wait).
    #[arg(long, env = "EVADRIVE_MAX_QUEUE_DELAY_US", default_value_t = 2000)]
    pub max_queue_delay_us: u64,
    /// Largest accepted gRPC message.
    #[arg(long, env = "EVADRIVE_MAX_MESSAGE_BYTES", default_value_t = 64 << 20)]
    pub max_message_bytes: usize,
    /// Most concurrent HTTP/2 streams per connection.
    #[arg(long, env = "EVADRIVE_MAX_CONCURRENT_STREAMS", default_value_t = 256)]
    pub max_concurrent_streams: u32,
    /// Threads the engine may use (0: all cores).
    #[arg(long, env = "EVADRIVE_THREADS", default_value_t = 0)]
    pub threads: usize,
    /// PEM certificate and key: serve TLS.
    #[arg(long, env = "EVADRIVE_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    #[arg(long, env = "EVADRIVE_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Require `authorization: Bearer <token>` on the planning APIs (health and reflection stay open).
    #[arg(long, env = "EVADRIVE_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
    /// Record every admitted request and its answer as MCAP files in this folder.
    #[arg(long, env = "EVADRIVE_RECORD")]
    pub record: Option<PathBuf>,
    /// Start a new recording file after this many bytes (0: no size limit).
    #[arg(long, env = "EVADRIVE_RECORD_MAX_BYTES", default_value_t = 256 << 20)]
    pub record_max_bytes: u64,
    /// Start a new recording file after this many seconds (0: no age limit).
    #[arg(long, env = "EVADRIVE_RECORD_MAX_SECONDS", default_value_t = 3600)]
    pub record_max_seconds: u64,
    /// Requests waiting for the recording writer; beyond it they are dropped and counted in
    /// evadrive_record_dropped_total.
    #[arg(long, env = "EVADRIVE_RECORD_QUEUE", default_value_t = 1024)]
    pub record_queue: usize,
    /// Log as JSON lines.
    #[arg(long, env = "EVADRIVE_LOG_JSON")]
    pub log_json: bool,
}
