//! `info`: the loaded model (sizes, objectives, presets, limits), as text or JSON.
use std::time::Duration;

use anyhow::{anyhow, Result};
use serde_json::{json, Value};

use evadrive_client::{self as ec, pb};

pub async fn model_info(
    ch: tonic::transport::Channel,
    token: Option<&str>,
    timeout: Duration,
) -> Result<pb::ModelInfoResponse> {
    let mut req = ec::request(pb::ModelInfoRequest {}, token)?;
    req.set_timeout(timeout);
    Ok(ec::planner(ch)
        .model_info(req)
        .await
        .map_err(|s| anyhow!(ec::describe_status(&s)))?
        .into_inner())
}

pub async fn info(
    ch: tonic::transport::Channel,
    token: Option<&str>,
    timeout: Duration,
    as_json: bool,
) -> Result<i32> {
    let m = model_info(ch, token, timeout).await?;
    let presets: serde_json::Map<String, Value> = m
        .presets
        .iter()
        .map(|p| (p.name.clone(), json!(p.weights)))
        .collect();
    let v = json!({
        "name": m.name, "format_version": m.format_version, "backend": m.backend,
        "d_model": m.d_model, "n_heads": m.n_heads, "d_ffn": m.d_ffn,
        "n_candidates": m.n_candidates, "n_poses": m.n_poses, "n_history": m.n_history,
        "n_image_tokens": m.n_image_tokens, "d_image": m.d_image, "d_ego": m.d_ego,
        "n_stage1_layers": m.n_stage1_layers, "n_decoder_layers": m.n_decoder_layers,
        "objectives": m.objectives, "presets": presets,
        "default_iterations": m.default_iterations, "max_iterations": m.max_iterations,
        "default_guidance": m.default_guidance, "tau": m.tau,
        "max_batch": m.max_batch, "max_queue": m.max_queue, "max_message_bytes": m.max_message_bytes,
    });
    if as_json {
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(0);
    }
    println!(
        "model {} (format {}) on {}",
        m.name, m.format_version, m.backend
    );
    println!(
        "  scene: ego [{}], history [{}, 3], image features [{}, {}]",
        m.d_ego, m.n_history, m.n_image_tokens, m.d_image
    );
    println!(
        "  head: d_model {}, {} heads, d_ffn {}, {} stage-1 + {} decoder layers, {} candidates of {} poses",
        m.d_model, m.n_heads, m.d_ffn, m.n_stage1_layers, m.n_decoder_layers, m.n_candidates, m.n_poses
    );
    println!(
        "  K default {} (max {}), M default {}, tau {}",
        m.default_iterations, m.max_iterations, m.default_guidance, m.tau
    );
    println!("  objectives {}", m.objectives.join(", "));
    for p in &m.presets {
        println!("  preset {:<13} {:?}", p.name, p.weights);
    }
    println!(
        "  limits: batch {}, queue {}, message {} bytes",
        m.max_batch, m.max_queue, m.max_message_bytes
    );
    Ok(0)
}
