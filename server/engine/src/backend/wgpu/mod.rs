//! The wgpu backend: every network operation of the head as WGSL compute kernels (see
//! `kernels/`), weights uploaded once, pipelines built once, buffers pooled per batch size.
//!
//! Two ways in: `WgpuBackend::plan` (what `Engine::plan` uses) runs the whole K-round loop,
//! Pareto step and elitist splice included, in one submission with one readback
//! (`device_loop`); the trait's `encode_scenes` + `round` let the host loop (`multi_round`,
//! `Engine::plan_stepwise`) drive the same kernels round by round (the reference the tests
//! hold the device loop to). The preference/round conditioning vectors
//! (models/README.md §4-§5) are computed on the host (`cond`) and uploaded with the inputs.
//!
//! A scene's rows never interact with another scene's inside a kernel, and every reduction
//! runs in a fixed order, so a scene's bits do not depend on its batch. The device Pareto step
//! works in float32 (WGSL has no portable float64): ranks and fronts compare the same float32
//! rewards as the host, so they are identical; crowding distances, guidance scores and the `w . r`
//! that orders the elites and the final pick are float32 roundings of the contract's float64
//! values, far inside the near-tie margins of models/README.md §9 (flags 4, 8 and 16). Noise and Gumbel values are drawn on the host (Philox,
//! float64, §7) and uploaded once per batch.

mod anchor_init;
mod cond;
pub mod context;
mod critic;
mod device_loop;
pub mod kernel_params;
pub mod lab;
pub mod ops;
mod pareto;
pub mod pipelines;
mod pool;
mod reuse;
mod scene;
mod stage1;
mod stage2;
mod submit;
mod weights;

use crate::backend::{Backend, RoundJob, SceneInput};
use crate::error::DeviceFault;
use crate::loop_params::LoopParams;
use crate::manifest::O;
use crate::types::SceneResult;
use crate::validation::ValidScene;
use crate::weights::Model;
use context::{AdapterPolicy, Gpu, GpuError};
use pipelines::{f32s, submit_and_read, OpRecorder, Pipelines};
use pool::{Lease, Pool};
use std::sync::Arc;
use std::time::Duration;
use weights::DevWeights;

/// Sizes and constants the kernels read: the model's [`Shape`].
pub type Dims = crate::shape::Shape;

/// The device, its pipelines and the model's weights on it.
pub struct Net {
    pub gpu: Gpu,
    pub pipes: Pipelines,
    pub w: DevWeights,
    pub dims: Dims,
    /// The conditioning vectors' weights, on the host.
    cond: cond::Conditioning,
    pool: Arc<Pool>,
    /// Most scenes per buffer set (the adapter's storage-binding limit decides).
    chunk: usize,
}

pub struct WgpuBackend {
    net: Net,
    adapter: String,
    /// [`Backend::candidates_run`] (the host loop's and the device loop's).
    run: std::sync::atomic::AtomicU64,
}

/// A scene encoded on the device: its index in a pooled set that holds its tokens, and its
/// conditioning vectors (`c_t` is uploaded per round).
pub struct WgpuScene {
    set: Arc<Lease>,
    index: usize,
    pref: cond::ScenePref,
}

/// How the device loop runs a call (the benchmark's knobs; `PlanOptions::default()` in service).
#[derive(Debug, Clone, Copy, Default)]
pub struct PlanOptions {
    /// Extra copies of every Pareto dispatch (the benchmark's Pareto share).
    pub pareto_repeat: usize,
    /// Every dispatch encoded with zero workgroups: the call's host work without the device's
    /// arithmetic (host time on a software adapter, where the compute would take minutes).
    /// The results are meaningless.
    pub skip_compute: bool,
}

/// What one device-loop call spent on the host and sent to the device.
#[derive(Debug, Clone, Default)]
pub struct CallStats {
    /// From the call's start to its (one) wait for the device: sorting, noise, packing and
    /// uploading the inputs, recording and encoding, the submits.
    pub host_before_wait: Duration,
    /// The wait for the device (and, on a software adapter, its compute).
    pub wait: Duration,
    /// From the end of the wait to the answers: the readback and unpacking.
    pub host_after_wait: Duration,
    /// Bytes sent host to device: inputs, noise, per-scene settings, kernel parameters.
    pub bytes_uploaded: u64,
    /// Bytes read back.
    pub bytes_read: u64,
    /// Buffer sets (chunks) and queue submissions.
    pub chunks: usize,
    pub submits: usize,
    /// The first chunk's scene encoding, and each of its rounds (Pareto repeats included).
    pub encode_ops: pipelines::OpCounts,
    pub round_ops: Vec<pipelines::OpCounts>,
    /// Candidates the network ran for ([`Backend::candidates_run`]; `reuse`).
    pub candidates: u64,
}

impl CallStats {
    /// Host time of the call: all but the wait.
    pub fn host(&self) -> Duration {
        self.host_before_wait + self.host_after_wait
    }
}

/// Workgroup memory the largest kernel (`kernels/attention.wgsl`) declares, in bytes.
const WORKGROUP_BYTES: u32 = 15_488;

impl WgpuBackend {
    pub fn new(model: &Model, policy: AdapterPolicy) -> Result<WgpuBackend, GpuError> {
        WgpuBackend::with_chunk(model, policy, None)
    }

    /// As `new`, with at most `chunk` scenes per buffer set (tests split batches with it).
    pub fn with_chunk(
        model: &Model,
        policy: AdapterPolicy,
        chunk: Option<usize>,
    ) -> Result<WgpuBackend, GpuError> {
        let gpu = Gpu::new(policy)?;
        let dims = Dims::new(&model.manifest);
        let adapter = context::describe(&gpu.info);
        let lim = &gpu.limits;
        let need = |ok: bool, what: String| {
            if ok {
                Ok(())
            } else {
                Err(GpuError(format!("{adapter}: {what}")))
            }
        };
        need(
            lim.max_compute_workgroup_storage_size >= WORKGROUP_BYTES,
            format!(
                "{} bytes of workgroup memory, the kernels need {}",
                lim.max_compute_workgroup_storage_size, WORKGROUP_BYTES
            ),
        )?;
        need(
            lim.max_compute_invocations_per_workgroup >= 256
                && lim.max_storage_buffers_per_shader_stage >= 6,
            "fewer than 256 invocations or 6 storage buffers per workgroup".into(),
        )?;
        let keys = dims.p + dims.mh + dims.l;
        let (max_keys, max_dh) = (ops::ATTN_SCORES, ops::ATTN_MAX_DH);
        need(
            keys <= max_keys && dims.dh <= max_dh && dims.n <= 256,
            format!(
                "the model does not fit: {keys} attention keys (at most {max_keys}), head width \
                 {} (at most {max_dh}), {} candidates (at most 256)",
                dims.dh, dims.n
            ),
        )?;
        let limit = pool::max_chunk(&gpu, &dims)?;
        let chunk = chunk.map_or(limit, |c| c.clamp(1, limit));
        let w = DevWeights::upload(&gpu, model)?;
        let pipes = Pipelines::new(&gpu, Some(dims.dh as u32));
        Ok(WgpuBackend {
            net: Net {
                gpu,
                pipes,
                w,
                dims,
                cond: cond::Conditioning::new(model),
                pool: Arc::default(),
                chunk,
            },
            adapter,
            run: Default::default(),
        })
    }

    /// The adapter in use, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Cpu, Vulkan)`.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    pub fn net(&self) -> &Net {
        &self.net
    }

    /// The device loop with `extra` more copies of every Pareto dispatch (benchmark only).
    pub fn plan_profiled(
        &self,
        params: &LoopParams,
        requests: &[ValidScene],
        extra: usize,
    ) -> Result<Vec<SceneResult>, DeviceFault> {
        let opts = PlanOptions {
            pareto_repeat: extra,
            skip_compute: false,
        };
        device_loop::plan(&self.net, params, requests, opts, &mut CallStats::default())
    }

    /// The whole multi-round loop of validated requests on the device: K rounds, the Pareto
    /// step and the elitist splice in one submission with one readback (`device_loop`); what
    /// `Engine::plan` runs on this backend.
    pub fn plan(
        &self,
        params: &LoopParams,
        requests: &[ValidScene],
    ) -> Result<Vec<SceneResult>, DeviceFault> {
        let mut stats = CallStats::default();
        let out = device_loop::plan(
            &self.net,
            params,
            requests,
            PlanOptions::default(),
            &mut stats,
        );
        self.count_device_loop(&out, &stats);
        out
    }

    /// What a device-loop call ran (its `stats`), once it has answers.
    fn count_device_loop(&self, out: &Result<Vec<SceneResult>, DeviceFault>, stats: &CallStats) {
        if out.is_ok() {
            self.run
                .fetch_add(stats.candidates, std::sync::atomic::Ordering::Relaxed);
        }
    }

    /// The device loop (as `plan`) under `opts`, with what the call spent and sent.
    pub fn plan_with_stats(
        &self,
        params: &LoopParams,
        requests: &[ValidScene],
        opts: PlanOptions,
    ) -> (Result<Vec<SceneResult>, DeviceFault>, CallStats) {
        let mut stats = CallStats::default();
        let out = device_loop::plan(&self.net, params, requests, opts, &mut stats);
        self.count_device_loop(&out, &stats);
        (out, stats)
    }
}

/// Uploads `data` to the start of `buf`; returns the bytes.
fn write<T: bytemuck::Pod>(gpu: &Gpu, buf: &wgpu::Buffer, data: &[T]) -> u64 {
    if !data.is_empty() {
        gpu.queue.write_buffer(buf, 0, bytemuck::cast_slice(data));
    }
    std::mem::size_of_val(data) as u64
}

impl Backend for WgpuBackend {
    type Scene = WgpuScene;

    fn name(&self) -> &'static str {
        "wgpu"
    }

    fn adapter(&self) -> String {
        self.adapter.clone()
    }

    fn fault(&self) -> Option<DeviceFault> {
        self.net.gpu.fault()
    }

    fn set_device_timeout(&mut self, timeout: Duration) {
        self.net.gpu.timeout = timeout;
    }

    /// Destroys the device, as a driver reset or an unplugged GPU would lose it; the poll
    /// (nothing is in flight between batches) runs the device-lost callback at once, so the
    /// next batch reports "device lost".
    fn inject_device_fault(&self) -> bool {
        self.net.gpu.device.destroy();
        let _ = self.net.gpu.device.poll(wgpu::PollType::Poll);
        true
    }

    fn encode_scenes(&self, scenes: &[SceneInput<'_>]) -> Result<Vec<WgpuScene>, DeviceFault> {
        let net = &self.net;
        net.gpu.check()?;
        let mut out: Vec<WgpuScene> = Vec::with_capacity(scenes.len());
        for chunk in scenes.chunks(net.chunk) {
            let set = Arc::new(Pool::take(
                &net.pool,
                &net.gpu,
                &net.dims,
                chunk.len(),
                net.chunk,
            ));
            let ego: Vec<f32> = chunk
                .iter()
                .flat_map(|s| s.ego_status.iter().copied())
                .collect();
            let hist: Vec<f32> = chunk
                .iter()
                .flat_map(|s| s.history.iter().copied())
                .collect();
            let image: Vec<f32> = chunk
                .iter()
                .flat_map(|s| s.image_features.iter().copied())
                .collect();
            let prefs: Vec<cond::ScenePref> = chunk
                .iter()
                .map(|s| net.cond.scene(&s.wbar, s.history, s.ego_status))
                .collect();
            let cpref: Vec<f32> = prefs
                .iter()
                .flat_map(|p| p.critic.iter().copied())
                .collect();
            write(&net.gpu, &set.ego, &ego);
            write(&net.gpu, &set.hist, &hist);
            write(&net.gpu, &set.image, &image);
            write(&net.gpu, &set.cpref, &cpref);
            let mut rec = OpRecorder::default();
            scene::encode(&mut rec, net, &set, chunk.len());
            let mut encoder = net
                .gpu
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            rec.encode(&net.gpu, &net.pipes, &mut encoder);
            net.gpu.queue.submit([encoder.finish()]);
            for (index, pref) in prefs.into_iter().enumerate() {
                out.push(WgpuScene {
                    set: set.clone(),
                    index,
                    pref,
                });
            }
        }
        // The encodings are waited for by the first round's readback.
        net.gpu.check()?;
        Ok(out)
    }

    /// A group's jobs run their candidates from the fewest reused slots among them on (their
    /// rows do not depend on which others run); the skipped slots' outputs are zeros.
    fn round(&self, jobs: &mut [RoundJob<'_, WgpuScene>]) -> Result<(), DeviceFault> {
        let net = &self.net;
        let d = &net.dims;
        let (span, pose) = (d.n * d.p * 3, d.p * 3);
        // Jobs of one set run together; a set holds at most `chunk` scenes, so they fit.
        let mut start = 0;
        while start < jobs.len() {
            let set = jobs[start].scene.set.clone();
            let mut end = start + 1;
            while end < jobs.len() && Arc::ptr_eq(&jobs[end].scene.set, &set) {
                end += 1;
            }
            let group = &mut jobs[start..end];
            let n = group.len();
            let skip = group.iter().map(|j| j.reused).min().unwrap_or(0).min(d.n);
            let run = d.n - skip;
            let map: Vec<u32> = group.iter().map(|j| j.scene.index as u32).collect();
            let anchors: Vec<f32> = group
                .iter()
                .flat_map(|j| j.anchors[skip * pose..].iter().copied())
                .collect();
            let noise: Vec<f32> = group
                .iter()
                .flat_map(|j| j.noise[skip * pose..].iter().copied())
                .collect();
            // c_t of each job at its scene's row (the first `cap` rows of `ctab`).
            let mut ctab = vec![0.0f32; set.cap * d.d];
            for j in group.iter() {
                let s = j.scene;
                let c_t = net.cond.round_term(&s.pref, j.round);
                ctab[s.index * d.d..(s.index + 1) * d.d].copy_from_slice(&c_t);
            }
            write(&net.gpu, &set.rowmap, &map);
            write(&net.gpu, &set.anchors, &anchors);
            write(&net.gpu, &set.eps, &noise);
            write(&net.gpu, &set.ctab, &ctab);
            let mut rec = OpRecorder::default();
            record_round(
                &mut rec,
                net,
                &set,
                (n, run),
                0,
                0,
                (&set.anchors, 0),
                RoundOut::scratch(&set),
            );
            let len = (n * run * pose * 4) as u64;
            let out = submit_and_read(
                &net.gpu,
                &net.pipes,
                rec,
                &[
                    (&set.y1, 0, len),
                    (&set.cand, 0, len),
                    (&set.rewards, 0, (n * run * O * 4) as u64),
                ],
            )?;
            let (y1, cand, rew) = (f32s(&out[0]), f32s(&out[1]), f32s(&out[2]));
            // Zeros in the job's own reused slots, as the trait says, the others as run.
            let padded = |v: &[f32], i: usize, w: usize, reused: usize| -> Vec<f32> {
                let mut o = vec![0.0; skip * w];
                o.extend_from_slice(&v[i * run * w..(i + 1) * run * w]);
                o[..reused.min(d.n) * w].fill(0.0);
                o
            };
            for (i, job) in group.iter_mut().enumerate() {
                let r = job.reused;
                job.stage1_poses = padded(&y1, i, pose, r);
                job.candidates = padded(&cand, i, pose, r);
                job.rewards = padded(&rew, i, O, r);
                debug_assert_eq!(job.candidates.len(), span);
            }
            self.run
                .fetch_add((n * run) as u64, std::sync::atomic::Ordering::Relaxed);
            start = end;
        }
        Ok(())
    }

    fn candidates_run(&self) -> u64 {
        self.run.load(std::sync::atomic::Ordering::Relaxed)
    }
}

/// Where a round writes `Y1`, `T_pred` (`P x 3` floats a candidate) and `r` (`O` a candidate):
/// a buffer and the float of its first job in each. The host loop reads a round's results from
/// the set's scratch buffers; the device loop has the network write round `t`'s rows of the
/// history buffers directly (the Pareto step and the next round's splice read them there), so
/// no copy ends a round's pass.
#[derive(Clone, Copy)]
pub struct RoundOut<'a> {
    pub y1: (&'a wgpu::Buffer, usize),
    pub cand: (&'a wgpu::Buffer, usize),
    pub rewards: (&'a wgpu::Buffer, usize),
}

impl<'a> RoundOut<'a> {
    /// The set's scratch buffers, from their start.
    pub fn scratch(set: &'a pool::Set) -> Self {
        RoundOut {
            y1: (&set.y1, 0),
            cand: (&set.cand, 0),
            rewards: (&set.rewards, 0),
        }
    }

    /// Round `t`'s rows of the histories, `stride` scenes per round.
    pub fn history(set: &'a pool::Set, dims: &Dims, t: usize, stride: usize) -> Self {
        let cands = t * stride * dims.n;
        RoundOut {
            y1: (&set.hist_y1, cands * dims.p * 3),
            cand: (&set.hist_cand, cands * dims.p * 3),
            rewards: (&set.hist_rewards, cands * O),
        }
    }
}

/// Actor and critic of one round for `jobs.0` jobs of `jobs.1` candidates each, whose anchors, noise, scene map and
/// conditioning are in `set` (noise from float `eps_off`, `c_t` from float `ct_off`), its
/// results to `out`.
#[allow(clippy::too_many_arguments)]
fn record_round(
    rec: &mut OpRecorder,
    net: &Net,
    set: &pool::Set,
    jobs: (usize, usize),
    eps_off: usize,
    ct_off: usize,
    anchors: (&wgpu::Buffer, usize),
    out: RoundOut<'_>,
) {
    let n = jobs.1;
    let jobs = jobs.0;
    anchor_init::record(rec, net, set, jobs, n, ct_off, anchors);
    stage1::record(rec, net, set, jobs, n, eps_off, out.y1);
    stage2::record(rec, net, set, jobs, n, out.cand);
    critic::record(rec, net, set, jobs, n, out.cand, out.rewards);
}
