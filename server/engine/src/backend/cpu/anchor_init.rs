//! Anchor initialisation (models/README.md §4): `A0 = (mlp.2(relu(mlp.0(
//! [pose_embed(norm(a)); ego_embed(ego)]))) + time_embed[p]) + c_t`, `c_t = pref_embed(wbar) +
//! round_embed[t]`.
//!
//! `mlp.0` is linear in each half of its input, so it is split: the ego half is one vector
//! per scene (`scene_bias`), and the pose half is folded with `pose_embed` into one
//! `Linear(3 -> d)` at load (in float64), which removes a `d x d` product per token.

use super::config::Config;
use super::kernels::Linear;
use crate::manifest::O;
use crate::preference::{self, PrefEmbed};

#[derive(Debug, Clone)]
pub struct AnchorInit {
    /// `mlp.0[:, :d] . pose_embed`, bias `mlp.0[:, :d] . pose_embed.bias + mlp.0.bias`.
    pose: Linear,
    ego_embed: Linear,
    /// `mlp.0[:, d:]`, `[d, d]` row-major.
    ego_half: Vec<f32>,
    mlp2: Linear,
    time_embed: Vec<f32>,
    pref_embed: PrefEmbed,
    /// `[max_iterations, d]`.
    round_embed: Vec<f32>,
}

impl AnchorInit {
    pub fn load(get: &dyn Fn(&str) -> Vec<f32>, c: &Config) -> AnchorInit {
        let d = c.d;
        let pose_embed = Linear::load(get, "anchor_init.pose_embed", 3, d);
        let mlp0 = Linear::load(get, "anchor_init.mlp.0", 2 * d, d);
        let row = |o: usize| &mlp0.weight[o * 2 * d..(o + 1) * 2 * d];
        let mut fold_w = vec![0.0f32; d * 3];
        let mut fold_b = vec![0.0f32; d];
        let mut ego_half = vec![0.0f32; d * d];
        for o in 0..d {
            let (pose_half, ego) = row(o).split_at(d);
            ego_half[o * d..(o + 1) * d].copy_from_slice(ego);
            for ci in 0..3 {
                fold_w[o * 3 + ci] = (0..d)
                    .map(|i| pose_half[i] as f64 * pose_embed.weight[i * 3 + ci] as f64)
                    .sum::<f64>() as f32;
            }
            fold_b[o] = (mlp0.bias[o] as f64
                + (0..d)
                    .map(|i| pose_half[i] as f64 * pose_embed.bias[i] as f64)
                    .sum::<f64>()) as f32;
        }
        AnchorInit {
            pose: Linear::new(fold_w, fold_b, 3, d),
            ego_embed: Linear::load(get, "anchor_init.ego_embed", c.e, d),
            ego_half,
            mlp2: Linear::load(get, "anchor_init.mlp.2", d, d),
            time_embed: get("anchor_init.time_embed"),
            pref_embed: PrefEmbed {
                weight: get("anchor_init.pref_embed.weight"),
                bias: get("anchor_init.pref_embed.bias"),
            },
            round_embed: get("anchor_init.round_embed"),
        }
    }

    /// `pref_embed(wbar)`, once per scene.
    pub fn scene_pref(&self, wbar: &[f32; O]) -> Vec<f32> {
        self.pref_embed.forward(wbar)
    }

    /// `c_t = pref_embed(wbar) + round_embed[t]` from the scene's `pref_embed(wbar)`.
    pub fn round_term(&self, scene_pref: &[f32], t: usize) -> Vec<f32> {
        preference::round_term(scene_pref, &self.round_embed, t)
    }

    /// The ego half of `mlp.0`'s pre-activation, once per scene: `mlp.0[:, d:] ego_embed(ego)`.
    pub fn scene_bias(&self, ego: &[f32]) -> Vec<f32> {
        let e: Vec<f64> = self
            .ego_embed
            .forward_f64(&ego.iter().map(|&v| v as f64).collect::<Vec<_>>());
        let d = e.len();
        (0..d)
            .map(|o| {
                let w = &self.ego_half[o * d..(o + 1) * d];
                w.iter().zip(&e).map(|(&w, &x)| w as f64 * x).sum::<f64>() as f32
            })
            .collect()
    }

    /// `A0 [rows, d]` for the anchor poses `a [rows, 3]` (metric) of a block in the round whose
    /// `c_t` is `round_term`.
    pub fn forward(
        &self,
        c: &Config,
        anchors: &[f32],
        scene_bias: &[f32],
        round_term: &[f32],
    ) -> Vec<f32> {
        let rows = anchors.len() / 3;
        let normed: Vec<f32> = anchors
            .chunks_exact(3)
            .flat_map(|a| c.norm_pose(a))
            .collect();
        let mut h = self.pose.forward(&normed, rows);
        for hr in h.chunks_exact_mut(c.d) {
            for (v, b) in hr.iter_mut().zip(scene_bias) {
                *v = (*v + b).max(0.0);
            }
        }
        let mut a0 = self.mlp2.forward(&h, rows);
        for (r, ar) in a0.chunks_exact_mut(c.d).enumerate() {
            let t = &self.time_embed[(r % c.p) * c.d..(r % c.p + 1) * c.d];
            for ((v, t), ct) in ar.iter_mut().zip(t).zip(round_term) {
                *v = (*v + t) + ct;
            }
        }
        a0
    }
}
