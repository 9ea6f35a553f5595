//! The server's cost over the engine alone, and its throughput under concurrent callers.
//!
//! `cargo run --release -p evadrive-server --bin server-bench -- --model models/paper`
//! Prints a Markdown report (machine, engine-alone latency and best batch throughput, the
//! server's unary latency at 1 caller and its throughput at 1, 8 and 32 callers), and where
//! the time outside the engine goes: the in-process steps, the request path without the
//! engine (a request read whole and then refused), and the transport's floor on this machine
//! (the same bytes over plain HTTP/2), each back to back and after idling for the engine's time.
mod floor;
mod split;

use split::{as_f16, split};

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use clap::Parser;
use evadrive_engine::{BackendKind, Engine, SceneRequest, ValidScene};
use evadrive_server::proto::planner::planner_client::PlannerClient;
use tonic_health::pb::{
    health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest,
};

#[derive(Parser)]
struct Args {
    #[arg(long, default_value = "models/paper")]
    model: PathBuf,
    #[arg(long, default_value_t = 2)]
    iterations: usize,
    /// Sequential calls for the latency comparison.
    #[arg(long, default_value_t = 40)]
    reps: usize,
    /// Requests per concurrency level.
    #[arg(long, default_value_t = 96)]
    requests: usize,
    /// More arguments for the server (e.g. `--server-arg=--http2-max-frame-bytes=16384`).
    #[arg(long)]
    server_arg: Vec<String>,
    /// Send the image features as f16 (`DTYPE_F16`), half the bytes.
    #[arg(long)]
    f16: bool,
    /// The floor's largest HTTP/2 frame (set it to the server's `--http2-max-frame-bytes`).
    #[arg(long, default_value_t = evadrive_server::config::DEFAULT_HTTP2_MAX_FRAME_BYTES)]
    floor_frame_bytes: u32,
}

fn scene(engine: &Engine, k: usize, seed: u64) -> ValidScene {
    let m = engine.manifest();
    let mut ego = vec![0.0; m.d_ego];
    ego[1] = 1.0;
    ego[4] = 8.0;
    let request = SceneRequest {
        ego_status: ego,
        history: (0..m.n_history)
            .flat_map(|i| [4.0 * (i as f32 + 1.0 - m.n_history as f32), 0.0, 0.0])
            .collect(),
        // Values an f16 holds exactly, so `--f16` plans the same scene.
        image_features: (0..m.n_image_tokens * m.d_image)
            .map(|i| half::f16::from_f32(((i * 7919) % 23) as f32 / 23.0).to_f32())
            .collect(),
        preference: [0.2; 5],
        iterations: k,
        guidance: m.default_guidance,
        seed,
    };
    engine.validate(request).expect("a valid scene")
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    format!(
        "{cpu}, {} cores",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    )
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let engine = Engine::load(&a.model, BackendKind::Cpu)?;
    let m = engine.manifest().clone();
    let k = a.iterations;

    // Engine alone: batch-1 latency, and the best per-batch throughput.
    let one = vec![scene(&engine, k, 1)];
    engine.plan(&one)?;
    let mut engine_best = (0usize, 0.0f64);
    for b in [1usize, 8, 32] {
        let batch: Vec<_> = (0..b).map(|i| scene(&engine, k, i as u64)).collect();
        let t = Instant::now();
        let reps = (64 / b).max(2);
        for _ in 0..reps {
            engine.plan(&batch)?;
        }
        let rate = (b * reps) as f64 / t.elapsed().as_secs_f64();
        if rate > engine_best.1 {
            engine_best = (b, rate);
        }
    }

    // The real server binary, next to this one.
    let exe = std::env::current_exe()?.with_file_name("evadrive-server");
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let mport = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let mut child = Command::new(exe)
        .args([
            "--addr",
            &format!("127.0.0.1:{port}"),
            "--metrics-addr",
            &format!("127.0.0.1:{mport}"),
        ])
        .arg("--model")
        .arg(&a.model)
        .args(["--max-batch", "32"])
        .args(&a.server_arg)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()?;
    let url = format!("http://127.0.0.1:{port}");
    let channel = loop {
        let endpoint = tonic::transport::Channel::from_shared(url.clone())?
            .initial_stream_window_size(4u32 << 20)
            .initial_connection_window_size(16u32 << 20)
            .tcp_nodelay(true);
        if let Ok(ch) = endpoint.connect().await {
            let st = HealthClient::new(ch.clone())
                .check(HealthCheckRequest {
                    service: String::new(),
                })
                .await;
            if st.is_ok_and(|r| r.into_inner().status == ServingStatus::Serving as i32) {
                break ch;
            }
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let client = PlannerClient::new(channel).max_decoding_message_size(64 << 20);
    let mut req = evadrive_server::wire::plan_request(
        &one[0],
        m.n_image_tokens,
        m.d_image,
        String::new(),
        false,
    );
    if a.f16 {
        as_f16(&mut req);
    }
    let first = client.clone().plan(req.clone()).await?.into_inner();
    // Read whole, then refused: K out of range is checked after the features are decoded.
    let mut refused = req.clone();
    refused.iterations = 1000;
    // Engine alone and through the server, interleaved, so the machine's drift hits both alike.
    let (mut alone, mut lat, mut queue, mut compute, mut beside) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..a.reps {
        let t = Instant::now();
        engine.plan(&one)?;
        alone.push(t.elapsed().as_secs_f64() * 1e3);
        let (mut caller, request) = (client.clone(), req.clone());
        let t = Instant::now();
        let r = caller.plan(request).await?.into_inner();
        lat.push(t.elapsed().as_secs_f64() * 1e3);
        let timing = r.timing.unwrap_or_default();
        queue.push(timing.queue_ms);
        compute.push(timing.compute_ms);
        beside.push(lat.last().unwrap() - timing.queue_ms - timing.compute_ms);
    }
    let (engine_ms, server_ms, queue_ms, compute_ms) =
        (median(alone), median(lat), median(queue), median(compute));
    // Per call, so the engine's own jitter (a few % between calls) cancels.
    let outside = median(beside);

    // The request path without the engine, and the transport's floor, in pairs: back to back,
    // and after idling for the engine's median (as a serial caller's next request meets it).
    let body = {
        use prost::Message;
        let msg = refused.encode_to_vec();
        let mut framed = vec![0u8; 5];
        framed[1..5].copy_from_slice(&(msg.len() as u32).to_be_bytes());
        framed.extend_from_slice(&msg);
        axum::body::Bytes::from(framed)
    };
    let frame = a.floor_frame_bytes;
    let mut plain = floor::Floor::start(body, frame).await?;
    let idle = Duration::from_secs_f64(engine_ms / 1e3);
    let mut path = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    // The pause sleeps this thread, as a caller that waited for the engine would: every thread
    // of both processes goes idle, which on a VM costs wake-ups and cold caches.
    for rep in 0..=a.reps {
        for (cold, pause) in [(0, Duration::ZERO), (2, idle)] {
            let (mut caller, request) = (client.clone(), refused.clone());
            std::thread::sleep(pause);
            let t = Instant::now();
            let r = caller.plan(request).await;
            let refused_ms = t.elapsed().as_secs_f64() * 1e3;
            anyhow::ensure!(
                r.as_ref()
                    .is_err_and(|s| s.code() == tonic::Code::InvalidArgument),
                "K = 1000 was not refused: {r:?}"
            );
            std::thread::sleep(pause);
            let floor_ms = plain.round_trip().await?;
            if rep > 0 {
                path[cold].push(refused_ms);
                path[cold + 1].push(floor_ms);
            }
        }
    }
    let [warm_refused, warm_floor, cold_refused, cold_floor] = path.map(median);

    let mut rows = Vec::new();
    for callers in [1usize, 8, 32] {
        let per = a.requests.div_ceil(callers);
        let t = Instant::now();
        let tasks: Vec<_> = (0..callers)
            .map(|c| {
                let mut cl = client.clone();
                let mut r = req.clone();
                tokio::spawn(async move {
                    for i in 0..per {
                        r.seed = (c * per + i) as u64;
                        cl.plan(r.clone()).await.expect("plan");
                    }
                })
            })
            .collect();
        for t in tasks {
            t.await?;
        }
        let rate = (per * callers) as f64 / t.elapsed().as_secs_f64();
        rows.push((callers, rate));
    }
    let _ = child.kill();
    let _ = child.wait();
    let parts = split(&engine, &one[0], &first, a.f16);

    let dtype = if a.f16 { "f16" } else { "f32" };
    println!(
        "# evadrive-server benchmark ({}, K = {k}, features sent as {dtype})\n",
        m.name
    );
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let load: Vec<&str> = load.split_whitespace().take(3).collect();
    println!(
        "Machine: {}. Client and server share it (the client's cost is in the server numbers). \
         Load average at the end (1, 5, 15 min): {}.\n",
        machine(),
        load.join(" ")
    );
    println!(
        "Reproduce: `cargo run --release -p evadrive-server --bin server-bench -- --model {}{}`\n",
        a.model.display(),
        if a.f16 { " --f16" } else { "" }
    );
    println!("| measure | value | ratio |");
    println!("|---|---|---|");
    println!("| engine alone, batch 1, median ms | {engine_ms:.2} | 1.00 |");
    println!(
        "| server unary Plan, 1 caller, median ms | {server_ms:.2} | {:.3} (added {:+.1}%) |",
        server_ms / engine_ms,
        100.0 * (server_ms / engine_ms - 1.0)
    );
    println!("| of which: queue wait / engine batch (server-reported), median ms | {queue_ms:.2} / {compute_ms:.2} | |");
    println!(
        "| of which outside the engine batch and queue (client included), median over calls, ms | {outside:.2} | {:.2}% of engine alone |",
        100.0 * outside / engine_ms
    );
    let mut counted = 0.0;
    for (what, us) in &parts {
        counted += us / 1e3;
        println!(
            "| split, in process: {what}, median us | {us:.1} | {:.3}% |",
            100.0 * us / 1e3 / engine_ms
        );
    }
    println!(
        "| split: the rest (transport, hand-offs, response build), ms | {:.2} | {:.2}% |",
        outside - counted,
        100.0 * (outside - counted) / engine_ms
    );
    let pct = |ms: f64| format!("{:.2}%", 100.0 * ms / engine_ms);
    for (what, ms) in [
        (
            "the request path without the engine (read whole, then refused), back to back",
            warm_refused,
        ),
        (
            "its floor: the same bytes over plain HTTP/2 (hyper, no gRPC), back to back",
            warm_floor,
        ),
        (
            "the request path without the engine, after idling the engine's time",
            cold_refused,
        ),
        ("its floor, after idling the engine's time", cold_floor),
    ] {
        println!("| {what}, median ms | {ms:.2} | {} |", pct(ms));
    }
    println!(
        "| of which the server's gRPC stack adds (back to back / after idling), ms | {:.2} / {:.2} | {} / {} |",
        warm_refused - warm_floor,
        cold_refused - cold_floor,
        pct(warm_refused - warm_floor),
        pct(cold_refused - cold_floor)
    );
    println!(
        "| engine best batch throughput (batch {}), scenes/s | {:.1} | 1.00 |",
        engine_best.0, engine_best.1
    );
    for (c, r) in rows {
        println!(
            "| server, {c} concurrent callers, scenes/s | {r:.1} | {:.3} |",
            r / engine_best.1
        );
    }
    Ok(())
}
