//! Scene tokens, once per request (models/README.md §4): `F' = image_proj(F) + image_pos`,
//! `H' = history_embed(norm(history)) + history_pos`, and from them every attention layer's
//! keys and values, reused by all candidates in every round.

use super::anchor_init::AnchorInit;
use super::attention::transpose_keys;
use super::config::Config;
use super::critic::{Critic, GatherScene};
use super::kernels::Linear;
use super::stage1::Stage1;
use super::stage2::Stage2;
use crate::backend::SceneInput;
use rayon::prelude::*;

/// What a scene reuses in every round.
#[derive(Debug, Clone)]
pub struct CpuScene {
    /// Per stage-I layer: `[k; v]` of `[H'; F']`, `[M_h + L, 2d]`, and its `K^T [d, M_h + L]`.
    pub stage1_kv: Vec<(Vec<f32>, Vec<f32>)>,
    /// MHCA_S: `[k; v]` of `F'`, `[L, 2d]`, and its `K^T [d, L]`.
    pub cross_kv: (Vec<f32>, Vec<f32>),
    /// The ego half of `anchor_init.mlp.0`, `[d]`.
    pub anchor_bias: Vec<f32>,
    /// `anchor_init.pref_embed(wbar)`, `[d]`.
    pub anchor_pref: Vec<f32>,
    /// The critic's `pref_embed(wbar)`, `[d_critic]`.
    pub critic_pref: Vec<f32>,
    /// The gather critic's raster and `f_n` tail (§5b); `None` for the pooled critic.
    pub critic_gather: Option<GatherScene>,
}

#[derive(Debug, Clone)]
pub struct SceneTokens {
    image_proj: Linear,
    image_pos: Vec<f32>,
    history_embed: Linear,
    history_pos: Vec<f32>,
}

impl SceneTokens {
    pub fn load(get: &dyn Fn(&str) -> Vec<f32>, c: &Config) -> SceneTokens {
        SceneTokens {
            image_proj: Linear::load(get, "image_proj", c.df, c.d),
            image_pos: get("image_pos"),
            history_embed: Linear::load(get, "history_embed", 3, c.d),
            history_pos: get("history_pos"),
        }
    }

    /// `[H'; F'] [M_h + L, d]`, the image rows projected in fixed row blocks in parallel.
    fn memory(&self, c: &Config, s: &SceneInput<'_>) -> Vec<f32> {
        let hist: Vec<f32> = s
            .history
            .chunks_exact(3)
            .flat_map(|h| c.norm_pose(h))
            .collect();
        let mut mem = self.history_embed.forward(&hist, c.mh);
        for (v, p) in mem.iter_mut().zip(&self.history_pos) {
            *v += p;
        }
        let block = 128;
        let image: Vec<Vec<f32>> = (0..c.l)
            .step_by(block)
            .collect::<Vec<_>>()
            .par_iter()
            .map(|&r0| {
                let r1 = (r0 + block).min(c.l);
                let x = &s.image_features[r0 * c.df..r1 * c.df];
                let mut f = self.image_proj.forward(x, r1 - r0);
                for (v, p) in f.iter_mut().zip(&self.image_pos[r0 * c.d..r1 * c.d]) {
                    *v += p;
                }
                f
            })
            .collect();
        mem.extend(image.into_iter().flatten());
        mem
    }
}

/// Encodes one scene: tokens, then the stage-I layers' and MHCA_S's keys and values.
pub fn encode(
    c: &Config,
    tokens: &SceneTokens,
    anchor_init: &AnchorInit,
    stage1: &Stage1,
    stage2: &Stage2,
    critic: &Critic,
    s: &SceneInput<'_>,
) -> CpuScene {
    let mem = tokens.memory(c, s);
    let image = &mem[c.mh * c.d..];
    // One task per attention layer; each product's shape is fixed by the model.
    let n1 = stage1.layers.len();
    let mut kv: Vec<(Vec<f32>, Vec<f32>)> = (0..=n1)
        .into_par_iter()
        .map(|i| {
            let (kv, len) = match stage1.layers.get(i) {
                Some(layer) => (layer.attn.kv.forward(&mem, c.mh + c.l), c.mh + c.l),
                None => (stage2.cross.kv.forward(image, c.l), c.l),
            };
            let kt = transpose_keys(&kv, len, c.d);
            (kv, kt)
        })
        .collect();
    let cross_kv = kv.pop().expect("cross layer");
    CpuScene {
        stage1_kv: kv,
        cross_kv,
        anchor_bias: anchor_init.scene_bias(s.ego_status),
        anchor_pref: anchor_init.scene_pref(&s.wbar),
        critic_pref: critic.scene_pref(&s.wbar),
        critic_gather: critic.scene_gather(c, s.image_features, s.history, s.ego_status),
    }
}
