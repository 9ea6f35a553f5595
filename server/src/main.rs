//! The server binary: flags, logs, then [`evadrive_server::run`].
use clap::Parser;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = evadrive_server::config::Args::parse();
    evadrive_server::init_logs(args.log_json);
    evadrive_server::run(args).await
}
