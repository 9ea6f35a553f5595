//! `evadrive-client`: plan one scene, show the model, check health, replay a recording.
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, Result};
use clap::{Parser, Subcommand};

use evadrive_client as ec;

/// The subcommands, one file each in `src/cli/` (the library's modules are the other files of
/// `src/`).
mod cli {
    pub mod info;
    pub mod plan;
    pub mod replay;
}

use cli::plan::PlanArgs;
use cli::replay::ReplayOptions;

#[derive(Parser)]
#[command(
    name = "evadrive-client",
    version,
    about = "Client of the EvaDrive planning service"
)]
struct Cli {
    /// Server address (host:port, http://host:port, or https://host:port for TLS).
    #[arg(
        long,
        global = true,
        env = "EVADRIVE_SERVER",
        default_value = "127.0.0.1:50051"
    )]
    addr: String,
    /// Bearer token, when the server runs with --auth-token.
    #[arg(
        long,
        global = true,
        env = "EVADRIVE_AUTH_TOKEN",
        hide_env_values = true
    )]
    token: Option<String>,
    /// Deadline of each call, in seconds.
    #[arg(long, global = true, default_value_t = 30.0)]
    timeout: f64,
    /// TLS: trust these PEM CA certificates (instead of the system's trust store). Any --tls-*
    /// option turns TLS on for a plain host:port.
    #[arg(long, global = true, env = "EVADRIVE_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// TLS: the name the server's certificate must carry (and SNI), when it is not the
    /// address's host (e.g. dialling an IP address).
    #[arg(long, global = true, env = "EVADRIVE_TLS_DOMAIN")]
    tls_domain: Option<String>,
    /// TLS: client certificate (PEM), for a server with --tls-client-ca; needs --tls-key.
    #[arg(
        long,
        global = true,
        env = "EVADRIVE_CLIENT_TLS_CERT",
        requires = "tls_key"
    )]
    tls_cert: Option<PathBuf>,
    /// TLS: the client certificate's private key (PEM); needs --tls-cert.
    #[arg(
        long,
        global = true,
        env = "EVADRIVE_CLIENT_TLS_KEY",
        requires = "tls_cert"
    )]
    tls_key: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Plan one scene and print the answer.
    Plan(PlanArgs),
    /// The loaded model: sizes, objectives, presets, limits.
    Info {
        #[arg(long)]
        json: bool,
    },
    /// gRPC health (exit status 0 only when SERVING).
    Health {
        /// Service name; empty: the whole server.
        #[arg(long, default_value = "")]
        service: String,
    },
    /// Re-send a recording's requests and check the answers match the recorded ones bit for
    /// bit (timing and request id aside). Exit status 0 only when every one matches.
    Replay {
        /// An .mcap file, or a folder of them (--record DIR).
        file: PathBuf,
        /// Requests in flight at once.
        #[arg(long, default_value_t = 4)]
        concurrency: usize,
        /// At most this many requests (0: all).
        #[arg(long, default_value_t = 0)]
        limit: usize,
        #[arg(long)]
        json: bool,
        /// Compare answers recorded with another model version too (they are reported as a
        /// version mismatch and not compared otherwise).
        #[arg(long)]
        across_versions: bool,
    },
}

#[tokio::main]
async fn main() {
    let cli = Cli::parse();
    let code = match run(cli).await {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            2
        }
    };
    std::process::exit(code);
}

async fn run(cli: Cli) -> Result<i32> {
    let timeout = Duration::from_secs_f64(cli.timeout);
    let tls = ec::Tls {
        ca: cli.tls_ca.clone(),
        domain: cli.tls_domain.clone(),
        cert: cli.tls_cert.clone(),
        key: cli.tls_key.clone(),
    };
    let ch = ec::connect_with(&cli.addr, &tls).await?;
    let token = cli.token.as_deref();
    match cli.cmd {
        Cmd::Plan(a) => cli::plan::plan(ch, token, timeout, a).await,
        Cmd::Info { json } => cli::info::info(ch, token, timeout, json).await,
        Cmd::Health { service } => {
            let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
            let mut req = tonic::Request::new(tonic_health::pb::HealthCheckRequest {
                service: service.clone(),
            });
            req.set_timeout(timeout);
            let r = h
                .check(req)
                .await
                .map_err(|s| anyhow!(ec::describe_status(&s)))?
                .into_inner();
            let status = tonic_health::pb::health_check_response::ServingStatus::try_from(r.status)
                .map(|s| s.as_str_name().to_string())
                .unwrap_or_else(|_| r.status.to_string());
            let name = if service.is_empty() {
                "server"
            } else {
                &service
            };
            println!("{name}: {status}");
            Ok(if status == "SERVING" { 0 } else { 1 })
        }
        Cmd::Replay {
            file,
            concurrency,
            limit,
            json,
            across_versions,
        } => {
            let opts = ReplayOptions {
                concurrency,
                limit,
                as_json: json,
                across_versions,
            };
            cli::replay::replay(ch, token, timeout, file, opts).await
        }
    }
}
