//! The CPU backend: faer products, rayon over (scene, candidate block) pairs.
//!
//! Every candidate is independent of the others inside the network, so a round splits into
//! blocks of `Config::block` candidates, each run start to finish on one core with
//! sequential products. A block's shapes are fixed by the model, never by the batch, which
//! makes every result bit-identical whatever the batch and the thread schedule.

mod anchor_init;
mod attention;
mod attention_layer;
pub mod bf16;
pub mod config;
mod critic;
pub mod kernels;
mod scene;
pub mod simd;
mod stage1;
mod stage2;

use crate::backend::{Backend, Precision, RoundJob, SceneInput};
use crate::error::DeviceFault;
use crate::manifest::O;
use crate::weights::Model;
use anchor_init::AnchorInit;
use bf16::Isa;
use config::Config;
use critic::Critic;
use kernels::{actor_getter, critic_getter, PackScope};
use rayon::prelude::*;
pub use scene::CpuScene;
use scene::SceneTokens;
use stage1::Stage1;
use stage2::Stage2;
use std::sync::atomic::{AtomicU64, Ordering};

pub struct CpuBackend {
    c: Config,
    tokens: SceneTokens,
    anchor_init: AnchorInit,
    stage1: Stage1,
    stage2: Stage2,
    critic: Critic,
    /// The bf16 kernel of the layer products; `None`: the float32 mode.
    isa: Option<Isa>,
    adapter: String,
    /// [`Backend::candidates_run`].
    run: AtomicU64,
}

/// One block's outputs: stage-I poses, candidates, rewards.
struct BlockOut {
    y1: Vec<f32>,
    t_pred: Vec<f32>,
    rewards: Vec<f32>,
}

impl CpuBackend {
    /// The float32 mode.
    pub fn new(model: &Model) -> CpuBackend {
        CpuBackend::with_precision(model, Precision::F32)
    }

    /// `bf16` takes the best kernel the machine has, or the one `EVADRIVE_CPU_ISA` forces
    /// (`amx`, `avx512bf16`, `emulated`, `f32`; where the machine lacks it, the next one down).
    pub fn with_precision(model: &Model, precision: Precision) -> CpuBackend {
        match precision {
            Precision::F32 => CpuBackend::build(model, None),
            Precision::Bf16 => CpuBackend::with_isa(model, bf16::select()),
        }
    }

    /// The bf16 mode on kernel `isa` (falling back where the machine lacks it).
    pub fn with_isa(model: &Model, isa: Isa) -> CpuBackend {
        CpuBackend::build(model, Some(isa.or_fallback()))
    }

    /// The bf16 kernel the layer products run on (`Some(Isa::F32)`: bf16 asked for, none
    /// there); `None` in the float32 mode.
    pub fn isa(&self) -> Option<Isa> {
        self.isa
    }

    fn build(model: &Model, isa: Option<Isa>) -> CpuBackend {
        let m = &model.manifest;
        let c = Config::new(m);
        let a = actor_getter(model);
        let adapter = match isa {
            None => "cpu".to_string(),
            Some(i) => format!("cpu bf16 {}", i.label()),
        };
        // Layers built while the scope lives keep bfloat16 weights for `isa`.
        let _scope = PackScope::new(isa);
        CpuBackend {
            isa,
            adapter,
            tokens: SceneTokens::load(&a, &c),
            anchor_init: AnchorInit::load(&a, &c),
            stage1: Stage1::load(&a, &c, m.n_stage1_layers),
            stage2: Stage2::load(&a, &c, m.n_decoder_layers, m.diffusion.step as f64),
            critic: Critic::load(&critic_getter(model), &c, m.d_critic, m.gather.as_ref()),
            c,
            run: AtomicU64::new(0),
        }
    }

    pub fn config(&self) -> &Config {
        &self.c
    }

    /// Actor and critic for candidates `[n0, n1)` of one scene's job.
    fn block(&self, job: &RoundJob<'_, CpuScene>, (n0, n1): (usize, usize)) -> BlockOut {
        let (c, scene) = (&self.c, job.scene);
        let (anchors, noise) = (job.anchors, job.noise);
        let span = n0 * c.p * 3..n1 * c.p * 3;
        let c_t = self.anchor_init.round_term(&scene.anchor_pref, job.round);
        let a0 = self
            .anchor_init
            .forward(c, &anchors[span.clone()], &scene.anchor_bias, &c_t);
        let (a_ar, y1) = self.stage1.forward(c, &a0, &scene.stage1_kv);
        let (a_hat, t_pred) = self.stage2.forward(
            c,
            &a_ar,
            &y1,
            &noise[span],
            (&scene.cross_kv.0, &scene.cross_kv.1),
        );
        // The critic scores the network's own rows, before the loop's step-2 splice (§5b).
        let rewards = self.critic.forward(
            c,
            &a_hat,
            &scene.critic_pref,
            &t_pred,
            scene.critic_gather.as_ref(),
        );
        BlockOut {
            y1,
            t_pred,
            rewards,
        }
    }
}

impl Backend for CpuBackend {
    type Scene = CpuScene;

    /// `cpu-faer` in the float32 mode; in the bf16 mode `cpu-bf16-<kernel>` (ModelInfo's
    /// `backend`, the log and the `evadrive_model_info` metric show it).
    fn name(&self) -> &'static str {
        match self.isa {
            None => "cpu-faer",
            Some(Isa::Amx) => "cpu-bf16-amx",
            Some(Isa::Avx512Bf16) => "cpu-bf16-avx512",
            Some(Isa::Emulated) => "cpu-bf16-emulated",
            Some(Isa::F32) => "cpu-bf16-f32-fallback",
        }
    }

    /// `cpu` in the float32 mode, `cpu bf16 <kernel>` in the bf16 mode (`amx-bf16`,
    /// `avx512-bf16`, `bf16-emulated`, or `f32-fallback` where the CPU has no bf16 unit).
    fn adapter(&self) -> String {
        self.adapter.clone()
    }

    fn encode_scenes(&self, scenes: &[SceneInput<'_>]) -> Result<Vec<CpuScene>, DeviceFault> {
        Ok(scenes
            .par_iter()
            .map(|s| {
                scene::encode(
                    &self.c,
                    &self.tokens,
                    &self.anchor_init,
                    &self.stage1,
                    &self.stage2,
                    &self.critic,
                    s,
                )
            })
            .collect())
    }

    fn round(&self, jobs: &mut [RoundJob<'_, CpuScene>]) -> Result<(), DeviceFault> {
        // A job's blocks start at its reused slots (whose rows the loop overwrites), or one
        // before them (`Config::blocks`).
        let work: Vec<(usize, (usize, usize))> = (0..jobs.len())
            .flat_map(|j| {
                self.c
                    .blocks(jobs[j].reused)
                    .into_iter()
                    .map(move |b| (j, b))
            })
            .collect();
        let outs: Vec<BlockOut> = {
            let jobs: &[RoundJob<'_, CpuScene>] = jobs;
            work.par_iter()
                .map(|&(j, b)| self.block(&jobs[j], b))
                .collect()
        };
        let (n, p) = (self.c.n, self.c.p);
        for job in jobs.iter_mut() {
            job.stage1_poses = Vec::with_capacity(n * p * 3);
            job.candidates = Vec::with_capacity(n * p * 3);
            job.rewards = Vec::with_capacity(n * O);
        }
        let mut run = 0;
        for (&(j, (n0, n1)), out) in work.iter().zip(outs) {
            let job = &mut jobs[j];
            if job.candidates.is_empty() {
                job.stage1_poses.resize(n0 * p * 3, 0.0);
                job.candidates.resize(n0 * p * 3, 0.0);
                job.rewards.resize(n0 * O, 0.0);
            }
            run += n1 - n0;
            job.stage1_poses.extend(out.y1);
            job.candidates.extend(out.t_pred);
            job.rewards.extend(out.rewards);
        }
        // The reused slots are zeros, also where a block started before them.
        for job in jobs.iter_mut() {
            let r = job.reused.min(n);
            job.stage1_poses.resize(n * p * 3, 0.0);
            job.candidates.resize(n * p * 3, 0.0);
            job.rewards.resize(n * O, 0.0);
            job.stage1_poses[..r * p * 3].fill(0.0);
            job.candidates[..r * p * 3].fill(0.0);
            job.rewards[..r * O].fill(0.0);
        }
        self.run.fetch_add(run as u64, Ordering::Relaxed);
        Ok(())
    }

    fn candidates_run(&self) -> u64 {
        self.run.load(Ordering::Relaxed)
    }
}
