//! Model reload without downtime. A reload loads the model folder again, verifies it, builds
//! its engine and runs a warm-up batch on it, all beside the serving engine; only then does
//! the queue advance a generation (see `queue`): scenes admitted before it finish on the old
//! model, scenes admitted after it run on the new one, and the engine thread switches between
//! two batches. A failed load changes nothing and is reported. Health stays SERVING.
//!
//! Triggers (each can be turned off): SIGHUP, KServe's RepositoryModelLoad for the served
//! model, and `--watch-interval-s` polling the folder's files.
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use crate::config::BackendChoice;
use crate::engine_adapter;
use crate::engine_runner::ReloadedEngines;
use crate::model::ServedModel;
use crate::service::Admission;

pub struct Reloader {
    pub core: Arc<Admission>,
    /// The model folder (`None`: the embedded model, reloaded from the binary).
    pub source: Option<PathBuf>,
    pub choice: BackendChoice,
    pub allow_software: bool,
    pub precision: crate::config::PrecisionChoice,
    pub device_timeout: Option<Duration>,
    /// Shared with the engine runner, which takes the new engine at its switch.
    pub pending: ReloadedEngines,
    /// One reload at a time.
    pub busy: tokio::sync::Mutex<()>,
}

impl Reloader {
    /// Loads, verifies and warms the model, then swaps it in; returns the model now served.
    pub async fn reload(&self, trigger: &'static str) -> Result<Arc<ServedModel>, String> {
        let _one = self.busy.lock().await;
        let old = self.core.dims();
        let (source, choice, timeout) = (self.source.clone(), self.choice, self.device_timeout);
        let (software, precision) = (self.allow_software, self.precision);
        let limits = old.limits.clone();
        let prepared = tokio::task::spawn_blocking(move || {
            prepare(
                source.as_deref(),
                choice,
                software,
                precision,
                timeout,
                limits,
            )
        })
        .await
        .map_err(|e| format!("the reload task failed: {e}"))
        .and_then(|r| r);
        let m = &self.core.metrics;
        let (engine, dims) = match prepared {
            Ok(p) => p,
            Err(e) => {
                m.reloads.with_label_values(&["failed"]).inc();
                tracing::error!(trigger, error = %e, model = %old.name, version = %old.version,
                                "reload failed; the old model keeps serving");
                return Err(e);
            }
        };
        let pending = self.pending.clone();
        let core = self.core.clone();
        let mut published = None;
        self.core.queue.advance_generation(|g| {
            pending.lock().unwrap().insert(g, engine);
            let mut d = dims;
            d.generation = g;
            let d = Arc::new(d);
            core.publish(d.clone());
            published = Some(d);
        });
        let new = published.expect("advance_generation runs its closure");
        m.reloads.with_label_values(&["ok"]).inc();
        m.model_info.reset();
        m.model_info
            .with_label_values(&[
                &new.name,
                &new.format_version.to_string(),
                &self.core.backend,
                &self.core.adapter,
                &new.version,
            ])
            .set(1);
        tracing::info!(trigger, model = %new.name, version = %new.version, previous = %old.version,
                       generation = new.generation, "model reloaded");
        Ok(new)
    }
}

/// Off the async threads: load and verify the folder, build the engine, and plan one warm-up
/// batch (the largest the queue forms, at the most rounds) so the swap meets no first-use cost.
fn prepare(
    source: Option<&Path>,
    choice: BackendChoice,
    allow_software: bool,
    precision: crate::config::PrecisionChoice,
    timeout: Option<Duration>,
    limits: crate::model::RequestLimits,
) -> Result<(evadrive_engine::Engine, ServedModel), String> {
    let (mut engine, _, _) = engine_adapter::load(source, choice, allow_software, precision)
        .map_err(|e| format!("{e:#}"))?;
    if let Some(t) = timeout {
        engine.set_device_timeout(t);
    }
    // The gRPC message limits were fixed at start from the first model's sizes.
    let need = crate::model::scene_request_bytes(engine.manifest());
    if need > limits.max_message_bytes {
        return Err(format!(
            "the new model's requests ({need} bytes) exceed this server's message limit ({} bytes, \
             fixed at start): restart it, or start it with a larger --max-message-bytes",
            limits.max_message_bytes
        ));
    }
    let dims = engine_adapter::dims(&engine, limits);
    let warm = (0..dims.limits.max_batch.min(dims.limits.max_queue) as u64)
        .map(|seed| engine_adapter::warmup_scene(&dims, seed))
        .collect();
    let answers = engine_adapter::plan(&engine, warm).map_err(|f| format!("warm-up: {f}"))?;
    if let Some(Err(e)) = answers.into_iter().find(|a| a.is_err()) {
        return Err(format!("warm-up: {e}"));
    }
    Ok((engine, dims))
}

/// SIGHUP reloads, until the server stops; with reload on SIGHUP off it is logged and ignored
/// (its default action would end the server).
pub async fn on_sighup(reloader: Arc<Reloader>, enabled: bool) {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let Ok(mut hup) = signal(SignalKind::hangup()) else {
            tracing::error!("cannot listen for SIGHUP");
            return;
        };
        while hup.recv().await.is_some() {
            if enabled {
                let _ = reloader.reload("sighup").await;
            } else {
                tracing::warn!(
                    "SIGHUP ignored: reload on SIGHUP is off (--reload-on-sighup false)"
                );
            }
        }
    }
    #[cfg(not(unix))]
    let _ = (reloader, enabled);
}

/// What identifies a folder's contents cheaply: each model file's size and modification time.
fn signature(folder: &Path) -> Option<Vec<(u64, SystemTime)>> {
    ["manifest.json", "actor.safetensors", "critic.safetensors"]
        .iter()
        .map(|f| {
            let m = std::fs::metadata(folder.join(f)).ok()?;
            Some((m.len(), m.modified().ok()?))
        })
        .collect()
}

/// Polls the folder every `every`; a change that has held still for one more poll (so a copy
/// in progress is not loaded half-written) reloads. Kubernetes' ConfigMap updates swap a
/// symlink, which changes the times too.
pub async fn watch(reloader: Arc<Reloader>, folder: PathBuf, every: Duration) {
    let mut served = signature(&folder);
    let mut seen = served.clone();
    let mut tick = tokio::time::interval(every);
    tick.tick().await;
    loop {
        tick.tick().await;
        let now = signature(&folder);
        if now != served && now == seen && now.is_some() {
            // Marked served either way: a folder that fails to load is not retried until it
            // changes again.
            served = now.clone();
            let _ = reloader.reload("watch").await;
        }
        seen = now;
    }
}
