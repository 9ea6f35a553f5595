//! `plan`: one scene (from a JSON file, a recording or the default set) planned and printed.
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Result};
use serde_json::{json, Value};

use evadrive_client::{self as ec, pb};
use evadrive_proto::wire;

use super::info::model_info;

#[derive(clap::Args)]
pub struct PlanArgs {
    /// Scene from a JSON file ({"ego_status", "history", "image_features"}).
    #[arg(long, conflicts_with_all = ["recording"])]
    scene_file: Option<PathBuf>,
    /// Scene from an MCAP recording (a file or a folder); --index picks which.
    #[arg(long)]
    recording: Option<PathBuf>,
    /// Which scene of the recording or of the default set.
    #[arg(long, default_value_t = 0)]
    index: usize,
    /// Folder of the default scene set (`<model>.safetensors`); default: models/scenes for the
    /// demo model (its held-out scenes), models/golden for tiny and paper.
    #[arg(long, env = "EVADRIVE_SCENES")]
    scenes: Option<PathBuf>,
    /// conservative, balanced, aggressive or comfort.
    #[arg(long, conflicts_with = "weights")]
    preset: Option<String>,
    /// Five weights NC,DAC,EP,TTC,C.
    #[arg(long, value_delimiter = ',')]
    weights: Option<Vec<f32>>,
    /// Rounds K (0: the model's default).
    #[arg(short = 'k', long, default_value_t = 0)]
    iterations: u32,
    /// Guidance trajectories M per round (0: the model's default).
    #[arg(short = 'm', long, default_value_t = 0)]
    guidance: u32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also return every candidate of every round.
    #[arg(long)]
    candidates: bool,
    #[arg(long, default_value = "evadrive-client")]
    request_id: String,
    /// Print the answer as JSON.
    #[arg(long)]
    json: bool,
}

fn preference(a: &PlanArgs) -> Result<Option<pb::Preference>> {
    let kind = match (&a.preset, &a.weights) {
        (Some(p), _) => {
            let name = p.to_ascii_lowercase();
            let Some(preset) = wire::preset_named(&name) else {
                bail!("unknown preset {name:?}: conservative, balanced, aggressive or comfort")
            };
            pb::preference::Kind::Preset(preset as i32)
        }
        (None, Some(w)) if w.len() != 5 => {
            bail!(
                "--weights takes five numbers NC,DAC,EP,TTC,C; got {}",
                w.len()
            )
        }
        (None, Some(w)) => pb::preference::Kind::Weights(pb::Weights {
            nc: w[0],
            dac: w[1],
            ep: w[2],
            ttc: w[3],
            c: w[4],
        }),
        (None, None) => return Ok(None),
    };
    Ok(Some(pb::Preference { kind: Some(kind) }))
}

pub async fn plan(
    ch: tonic::transport::Channel,
    token: Option<&str>,
    timeout: Duration,
    a: PlanArgs,
) -> Result<i32> {
    let scene = if let Some(f) = &a.scene_file {
        ec::json_scene(f)?
    } else if let Some(r) = &a.recording {
        let v = ec::recorded_scenes(r)?;
        let n = v.len();
        v.into_iter()
            .nth(a.index)
            .ok_or_else(|| anyhow!("--index {} but the recording holds {n} scenes", a.index))?
    } else {
        let m = model_info(ch.clone(), token, timeout).await?;
        let dir = a
            .scenes
            .clone()
            .unwrap_or_else(|| ec::default_scene_dir(&m.name));
        let v = ec::default_scenes(&dir, &m.name)?;
        let n = v.len();
        v.into_iter()
            .nth(a.index)
            .ok_or_else(|| anyhow!("--index {} but the default set holds {n} scenes", a.index))?
    };
    let msg = pb::PlanRequest {
        request_id: a.request_id.clone(),
        scene: Some(scene.scene.clone()),
        preference: preference(&a)?,
        iterations: a.iterations,
        guidance: a.guidance,
        seed: a.seed,
        return_candidates: a.candidates,
    };
    let mut req = ec::request(msg, token)?;
    req.set_timeout(timeout);
    let t0 = Instant::now();
    let r = ec::planner(ch)
        .plan(req)
        .await
        .map_err(|s| anyhow!(ec::describe_status(&s)))?
        .into_inner();
    let rtt = t0.elapsed().as_secs_f64() * 1e3;
    if a.json {
        let mut v = response_json(&r);
        v["scene"] = json!(scene.name);
        v["round_trip_ms"] = json!(rtt);
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(0);
    }
    println!(
        "scene {}: K={} M={} seed {} preference {:?}",
        scene.name, r.iterations, r.guidance, a.seed, r.preference
    );
    println!(
        "final: candidate #{}, rewards NC {:.4} DAC {:.4} EP {:.4} TTC {:.4} C {:.4}",
        r.final_index,
        r.final_rewards.first().unwrap_or(&f32::NAN),
        r.final_rewards.get(1).unwrap_or(&f32::NAN),
        r.final_rewards.get(2).unwrap_or(&f32::NAN),
        r.final_rewards.get(3).unwrap_or(&f32::NAN),
        r.final_rewards.get(4).unwrap_or(&f32::NAN),
    );
    println!("trajectory (x m, y m, heading rad):");
    for (i, p) in r.trajectory.iter().flat_map(|t| &t.poses).enumerate() {
        println!(
            "  {:>2}  {:>8.3} {:>8.3} {:>7.4}",
            i + 1,
            p.x,
            p.y,
            p.heading
        );
    }
    for round in &r.rounds {
        let idx: Vec<u32> = round.front.iter().map(|c| c.index).collect();
        println!(
            "round {}: front {} {:?}{}",
            round.round,
            round.front.len(),
            idx,
            if round.guidance.is_empty() {
                String::new()
            } else {
                format!(", guidance {:?}", round.guidance)
            }
        );
    }
    if let Some(t) = &r.timing {
        println!(
            "timing: queue {:.2} ms, compute {:.2} ms, batch {}; round trip {rtt:.2} ms",
            t.queue_ms, t.compute_ms, t.batch_size
        );
    }
    Ok(0)
}

fn candidate_json(c: &pb::Candidate) -> Value {
    json!({
        "index": c.index, "rank": c.rank,
        "crowding_distance": if c.crowding_distance.is_finite() { json!(c.crowding_distance) } else { json!("inf") },
        "rewards": c.rewards, "trajectory": traj_json(&c.trajectory),
    })
}

fn traj_json(t: &Option<pb::Trajectory>) -> Value {
    json!(t
        .iter()
        .flat_map(|t| &t.poses)
        .map(|p| [p.x, p.y, p.heading])
        .collect::<Vec<_>>())
}

fn response_json(r: &pb::PlanResponse) -> Value {
    json!({
        "request_id": r.request_id,
        "iterations": r.iterations, "guidance": r.guidance, "preference": r.preference,
        "final_index": r.final_index, "final_rewards": r.final_rewards,
        "trajectory": traj_json(&r.trajectory),
        "rounds": r.rounds.iter().map(|x| json!({
            "round": x.round, "guidance": x.guidance,
            "front": x.front.iter().map(candidate_json).collect::<Vec<_>>(),
            "candidates": x.candidates.iter().map(candidate_json).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
        "timing": r.timing.as_ref().map(|t| json!({
            "queue_ms": t.queue_ms, "compute_ms": t.compute_ms, "batch_size": t.batch_size })),
    })
}
