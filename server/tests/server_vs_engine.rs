//! The real server binary over loopback, called by the Rust tonic client: its answers equal
//! the engine's own, bit for bit, alone and under concurrent callers.
use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use evadrive_engine::{BackendKind, Engine, SceneRequest};
use evadrive_server::proto::planner::{self as pb, planner_client::PlannerClient};
use tonic_health::pb::{
    health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest,
};

fn model() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/tiny")
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

struct Server(Child, String);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

async fn start() -> Server {
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let server = Command::new(env!("CARGO_BIN_EXE_evadrive-server"))
        .args([
            "--addr",
            &addr,
            "--metrics-addr",
            &format!("127.0.0.1:{}", free_port()),
        ])
        .arg("--model")
        .arg(model())
        .args(["--max-queue-delay-us", "20000"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start the server");
    // Owned from here on, so a failed start still kills and reaps it.
    let server = Server(server, format!("http://{addr}"));
    let url = server.1.clone();
    let end = Instant::now() + Duration::from_secs(60);
    while Instant::now() < end {
        if let Ok(ch) = tonic::transport::Channel::from_shared(url.clone())
            .unwrap()
            .connect()
            .await
        {
            let mut h = HealthClient::new(ch);
            if let Ok(r) = h
                .check(HealthCheckRequest {
                    service: String::new(),
                })
                .await
            {
                if r.into_inner().status == ServingStatus::Serving as i32 {
                    return server;
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("server never became SERVING");
}

/// A deterministic scene in realistic ranges (xorshift, no RNG crate needed).
fn scene(engine: &Engine, i: u64) -> SceneRequest {
    let m = engine.manifest();
    let mut s = 0x9E37_79B9_7F4A_7C15u64 ^ (i + 1).wrapping_mul(0xD1B5_4A32_D192_ED03);
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let mut ego = vec![0.0; m.d_ego];
    ego[(i % 4) as usize] = 1.0;
    ego[4] = 15.0 * next();
    ego[5] = next() - 0.5;
    let v = ego[4];
    let history = (0..m.n_history)
        .flat_map(|t| [v * 0.5 * (t as f32 + 1.0 - m.n_history as f32), 0.0, 0.0])
        .collect();
    let image_features = (0..m.n_image_tokens * m.d_image)
        .map(|_| (2.0 * next() - 1.0).max(0.0))
        .collect();
    let w = [next() + 0.01, next(), next(), next(), next()];
    let sum: f32 = w.iter().sum();
    SceneRequest {
        ego_status: ego,
        history,
        image_features,
        preference: w.map(|x| x / sum),
        iterations: 1 + (i as usize % m.max_iterations),
        guidance: 1 + (i as usize * 3) % m.n_candidates,
        seed: i.wrapping_mul(0x2545_F491_4F6C_DD1D),
    }
}

fn request(s: &SceneRequest, m: &evadrive_engine::Manifest, id: u64) -> pb::PlanRequest {
    evadrive_server::wire::plan_request(s, m.n_image_tokens, m.d_image, id.to_string(), true)
}

fn assert_same(resp: &pb::PlanResponse, want: &evadrive_engine::SceneResult) {
    let traj: Vec<f32> = resp
        .trajectory
        .as_ref()
        .unwrap()
        .poses
        .iter()
        .flat_map(|p| [p.x, p.y, p.heading])
        .collect();
    assert_eq!(traj, want.trajectory, "trajectory");
    assert_eq!(resp.final_index as usize, want.final_index);
    assert_eq!(resp.rounds.len(), want.rounds.len());
    for (r, w) in resp.rounds.iter().zip(&want.rounds) {
        let front: Vec<usize> = r.front.iter().map(|c| c.index as usize).collect();
        assert_eq!(front, w.front);
        let crowding: Vec<f64> = r.front.iter().map(|c| c.crowding_distance).collect();
        assert_eq!(crowding, w.crowding);
        let guidance: Vec<usize> = r.guidance.iter().map(|&g| g as usize).collect();
        assert_eq!(guidance, w.guidance);
        let rewards: Vec<f32> = r
            .candidates
            .iter()
            .flat_map(|c| c.rewards.clone())
            .collect();
        assert_eq!(rewards, w.rewards);
        let ranks: Vec<u32> = r.candidates.iter().map(|c| c.rank).collect();
        assert_eq!(ranks, w.ranks);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_answers_equal_the_engine_alone_and_concurrently() {
    let engine = Engine::load(model(), BackendKind::Cpu).unwrap();
    let scenes: Vec<SceneRequest> = (0..12).map(|i| scene(&engine, i)).collect();
    let want: Vec<_> = scenes
        .iter()
        .map(|s| {
            engine
                .plan_requests(std::slice::from_ref(s))
                .unwrap()
                .remove(0)
        })
        .collect();
    let server = start().await;
    let mut client = PlannerClient::connect(server.1.clone()).await.unwrap();
    let m = engine.manifest().clone();
    for (i, (s, w)) in scenes.iter().zip(&want).enumerate() {
        let resp = client
            .plan(request(s, &m, i as u64))
            .await
            .unwrap()
            .into_inner();
        assert_same(&resp, w);
    }
    let calls = scenes.iter().enumerate().map(|(i, s)| {
        let mut c = client.clone();
        let req = request(s, &m, i as u64);
        tokio::spawn(async move { c.plan(req).await.unwrap().into_inner() })
    });
    let together: Vec<pb::PlanResponse> = futures::future::join_all(calls)
        .await
        .into_iter()
        .map(Result::unwrap)
        .collect();
    for (resp, w) in together.iter().zip(&want) {
        assert_same(resp, w);
    }
    assert!(
        together
            .iter()
            .any(|r| r.timing.as_ref().unwrap().batch_size > 1),
        "no batch held two scenes"
    );
}
