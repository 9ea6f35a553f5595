//! The CPU backend: faer products, rayon over (scene, candidate block) pairs.
//!
//! Every candidate is independent of the others inside the network, so a round splits into
//! blocks of `Config::block` candidates, each run start to finish on one core with
//! sequential products. A block's shapes are fixed by the model, never by the batch, which
//! makes every result bit-identical whatever the batch and the thread schedule.

mod anchor_init;
mod attention;
mod attention_layer;
pub mod config;
mod critic;
pub mod kernels;
mod scene;
pub mod simd;
mod stage1;
mod stage2;

use crate::backend::{Backend, EncodedScene, RoundJob, SceneInput};
use crate::error::DeviceFault;
use crate::manifest::O;
use crate::weights::Model;
use anchor_init::AnchorInit;
use config::Config;
use critic::Critic;
use kernels::{actor_getter, critic_getter};
use rayon::prelude::*;
use scene::{CpuScene, SceneTokens};
use stage1::Stage1;
use stage2::Stage2;

pub struct CpuBackend {
    c: Config,
    tokens: SceneTokens,
    anchor_init: AnchorInit,
    stage1: Stage1,
    stage2: Stage2,
    critic: Critic,
}

/// One block's outputs: stage-I poses, candidates, rewards.
struct BlockOut {
    y1: Vec<f32>,
    t_pred: Vec<f32>,
    rewards: Vec<f32>,
}

impl CpuBackend {
    pub fn new(model: &Model) -> CpuBackend {
        let m = &model.manifest;
        let c = Config::new(m);
        let a = actor_getter(model);
        CpuBackend {
            tokens: SceneTokens::load(&a, &c),
            anchor_init: AnchorInit::load(&a, &c),
            stage1: Stage1::load(&a, &c, m.n_stage1_layers),
            stage2: Stage2::load(&a, &c, m.n_decoder_layers, m.diffusion.step as f64),
            critic: Critic::load(&critic_getter(model), &c, m.d_critic),
            c,
        }
    }

    pub fn config(&self) -> &Config {
        &self.c
    }

    /// Actor and critic for candidates `[n0, n1)` of one scene's job.
    fn block(&self, job: &RoundJob<'_>, (n0, n1): (usize, usize)) -> BlockOut {
        let (c, scene) = (&self.c, cpu_scene(job.scene));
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
        let rewards = self.critic.forward(c, &a_hat, &scene.critic_pref);
        BlockOut {
            y1,
            t_pred,
            rewards,
        }
    }
}

fn cpu_scene(s: &EncodedScene) -> &CpuScene {
    s.downcast_ref::<CpuScene>()
        .expect("a scene encoded by another backend")
}

impl Backend for CpuBackend {
    fn name(&self) -> &'static str {
        "cpu-faer"
    }

    fn encode_scenes(&self, scenes: &[SceneInput<'_>]) -> Result<Vec<EncodedScene>, DeviceFault> {
        Ok(scenes
            .par_iter()
            .map(|s| {
                let e = scene::encode(
                    &self.c,
                    &self.tokens,
                    &self.anchor_init,
                    &self.stage1,
                    &self.stage2,
                    &self.critic,
                    s,
                );
                Box::new(e) as EncodedScene
            })
            .collect())
    }

    fn round(&self, jobs: &mut [RoundJob<'_>]) -> Result<(), DeviceFault> {
        let blocks = self.c.blocks();
        let work: Vec<(usize, (usize, usize))> = (0..jobs.len())
            .flat_map(|j| blocks.iter().map(move |&b| (j, b)))
            .collect();
        let outs: Vec<BlockOut> = {
            let jobs: &[RoundJob<'_>] = jobs;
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
        for (&(j, _), out) in work.iter().zip(outs) {
            let job = &mut jobs[j];
            job.stage1_poses.extend(out.y1);
            job.candidates.extend(out.t_pred);
            job.rewards.extend(out.rewards);
        }
        Ok(())
    }
}
