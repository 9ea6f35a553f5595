//! `replay`: a recording's requests sent again, each answer compared bit for bit with the
//! recorded one (timing and request id aside).
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Result};
use futures::StreamExt;
use serde_json::{json, Value};

use evadrive_client as ec;

use super::info::model_info;

enum Verdict {
    Match,
    Differ(String),
    Failed(String),
    Skipped(String),
    /// Recorded with another model version than the server serves: not compared.
    OtherVersion(String),
}

pub struct ReplayOptions {
    pub concurrency: usize,
    pub limit: usize,
    pub as_json: bool,
    pub across_versions: bool,
}

pub async fn replay(
    ch: tonic::transport::Channel,
    token: Option<&str>,
    timeout: Duration,
    file: PathBuf,
    opts: ReplayOptions,
) -> Result<i32> {
    let ReplayOptions {
        concurrency,
        limit,
        as_json,
        across_versions,
    } = opts;
    let rec = ec::read_recording(&file)?;
    let mut scenes = rec.scenes;
    if limit > 0 {
        scenes.truncate(limit);
    }
    if scenes.is_empty() {
        bail!("{} holds no recorded requests", file.display());
    }
    let m = model_info(ch.clone(), token, timeout).await?;
    let recorded_model = rec.metadata.get("model").cloned();
    if let Some(rm) = &recorded_model {
        if *rm != m.name && !as_json {
            eprintln!(
                "warning: the recording was made with model {rm:?}, the server has {:?}; answers will differ",
                m.name
            );
        }
    }
    // Each recorded answer names the model version that planned it (recordings from before
    // versions existed name none: compared as before).
    let served = m.model_version.clone();
    let recorded_versions: std::collections::BTreeSet<String> = scenes
        .iter()
        .filter_map(|r| r.response.as_ref().map(|a| a.model_version.clone()))
        .filter(|v| !v.is_empty())
        .collect();
    let others: Vec<&String> = recorded_versions.iter().filter(|v| **v != served).collect();
    if !others.is_empty() && !as_json {
        eprintln!(
            "version mismatch: the recording holds answers of model version(s) {others:?}, the server \
             serves {served:?}; {}",
            if across_versions {
                "comparing them anyway (--across-versions)"
            } else {
                "those answers are not compared (--across-versions compares them anyway)"
            }
        );
    }
    let client = ec::planner(ch);
    let token = token.map(str::to_string);
    let verdicts: Vec<(ec::Recorded, Verdict)> = futures::stream::iter(scenes)
        .map(|r| {
            let mut c = client.clone();
            let token = token.clone();
            let served = served.clone();
            async move {
                if let Some(v) = r.response.as_ref().map(|a| &a.model_version) {
                    if !v.is_empty() && *v != served && !across_versions {
                        let why =
                            format!("recorded with model version {v}, the server serves {served}");
                        return (r, Verdict::OtherVersion(why));
                    }
                }
                if r.response.is_none() {
                    let why = match &r.error {
                        Some(e) => format!("recorded as refused (code {}: {})", e.code, e.message),
                        None => "no recorded answer".into(),
                    };
                    return (r, Verdict::Skipped(why));
                }
                let req = match ec::request(r.request.clone(), token.as_deref()) {
                    Ok(mut q) => {
                        q.set_timeout(timeout);
                        q
                    }
                    Err(e) => return (r, Verdict::Failed(e.to_string())),
                };
                let v = match c.plan(req).await {
                    Ok(got) => match ec::difference(r.response.as_ref().unwrap(), got.get_ref()) {
                        None => Verdict::Match,
                        Some(d) => Verdict::Differ(d),
                    },
                    Err(s) => Verdict::Failed(ec::describe_status(&s)),
                };
                (r, v)
            }
        })
        .buffered(concurrency.max(1))
        .collect()
        .await;
    let count = |f: fn(&Verdict) -> bool| verdicts.iter().filter(|(_, v)| f(v)).count();
    let matched = count(|v| matches!(v, Verdict::Match));
    let differ = count(|v| matches!(v, Verdict::Differ(_)));
    let failed = count(|v| matches!(v, Verdict::Failed(_)));
    let skipped = count(|v| matches!(v, Verdict::Skipped(_)));
    let other_version = count(|v| matches!(v, Verdict::OtherVersion(_)));
    let ok = differ == 0 && failed == 0 && other_version == 0 && matched > 0;
    if as_json {
        let items: Vec<Value> = verdicts
            .iter()
            .map(|(r, v)| {
                let (verdict, detail) = match v {
                    Verdict::Match => ("match", String::new()),
                    Verdict::Differ(d) => ("differ", d.clone()),
                    Verdict::Failed(d) => ("failed", d.clone()),
                    Verdict::Skipped(d) => ("skipped", d.clone()),
                    Verdict::OtherVersion(d) => ("version_mismatch", d.clone()),
                };
                json!({"file": r.file.display().to_string(), "sequence": r.sequence,
                       "request_id": r.request.request_id, "verdict": verdict, "detail": detail})
            })
            .collect();
        let v = json!({
            "recording": file.display().to_string(), "recorded_model": recorded_model,
            "server_model": m.name, "server_model_version": served,
            "recorded_model_versions": recorded_versions, "requests": verdicts.len(),
            "match": matched, "differ": differ, "failed": failed, "skipped": skipped,
            "version_mismatch": other_version, "ok": ok, "items": items,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for (r, v) in &verdicts {
            let (tag, d) = match v {
                Verdict::Match => continue,
                Verdict::Differ(d) => ("DIFFER", d),
                Verdict::Failed(d) => ("FAILED", d),
                Verdict::Skipped(d) => ("skipped", d),
                Verdict::OtherVersion(d) => ("VERSION", d),
            };
            println!(
                "  {tag} #{} {:?} ({}): {d}",
                r.sequence,
                r.request.request_id,
                r.file.file_name().and_then(|f| f.to_str()).unwrap_or("?")
            );
        }
        println!(
            "replayed {} requests against model {} version {served}: {matched} match, {differ} differ, \
             {failed} failed, {skipped} skipped, {other_version} of another model version -> {}",
            verdicts.len(),
            m.name,
            if ok { "MATCH" } else { "MISMATCH" }
        );
    }
    Ok(if ok { 0 } else { 1 })
}
