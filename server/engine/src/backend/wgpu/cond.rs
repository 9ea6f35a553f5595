//! The per-scene conditioning of models/README.md §4-§5 on the host: `pref_embed(wbar)` of the
//! actor and the critic (float64, rounded once) and `c_t`. They are a few hundred floats per
//! scene, so computing them here costs nothing and saves the device two tiny products.

use crate::manifest::O;
use crate::preference::{self, PrefEmbed};
use crate::weights::Model;

pub struct Conditioning {
    anchor: PrefEmbed,
    /// `anchor_init.round_embed [max_iterations, d]`.
    round_embed: Vec<f32>,
    critic: PrefEmbed,
    /// The gather critic's per-scene part of `gather.traj` (§5b): its history and ego columns.
    gather: Option<GatherScene>,
}

struct GatherScene {
    /// `gather.traj.weight [d_critic, 3 P + 3 M_h + E]`.
    weight: Vec<f32>,
    /// `3 P`: the first history column.
    first: usize,
    pose_offset: [f64; 3],
    pose_scale: [f64; 3],
}

/// One scene's vectors.
#[derive(Debug, Clone)]
pub struct ScenePref {
    /// `anchor_init.pref_embed(wbar) [d]`.
    pub anchor: Vec<f32>,
    /// The critic's `pref_embed(wbar) [d_critic]`; with the gather critic, plus
    /// `gather.traj`'s history and ego columns times `[norm(history) ; ego]` (float64, rounded
    /// once): what the critic's hidden layer adds per scene.
    pub critic: Vec<f32>,
}

impl Conditioning {
    pub fn new(model: &Model) -> Conditioning {
        let a = |n: &str| model.actor(n).to_vec();
        let c = |n: &str| model.critic(n).to_vec();
        Conditioning {
            anchor: PrefEmbed {
                weight: a("anchor_init.pref_embed.weight"),
                bias: a("anchor_init.pref_embed.bias"),
            },
            round_embed: a("anchor_init.round_embed"),
            critic: PrefEmbed {
                weight: c("pref_embed.weight"),
                bias: c("pref_embed.bias"),
            },
            gather: model.manifest.gather.as_ref().map(|_| GatherScene {
                weight: c("gather.traj.weight"),
                first: 3 * model.manifest.n_poses,
                pose_offset: model.manifest.pose_offset,
                pose_scale: model.manifest.pose_scale,
            }),
        }
    }

    /// The scene's vectors from its normalised preference, history `[M_h, 3]` (metric) and
    /// ego status.
    pub fn scene(&self, wbar: &[f32; O], history: &[f32], ego: &[f32]) -> ScenePref {
        let mut critic = self.critic.forward(wbar);
        if let Some(g) = &self.gather {
            // norm(history) as the CPU backend rounds it (float64, once), then the ego status.
            let tail: Vec<f64> = history
                .chunks_exact(3)
                .flat_map(|h| {
                    (0..3).map(|c| {
                        (2.0 * (h[c] as f64 + g.pose_offset[c]) / g.pose_scale[c] - 1.0) as f32
                            as f64
                    })
                })
                .chain(ego.iter().map(|&e| e as f64))
                .collect();
            let width = g.first + tail.len();
            for (j, v) in critic.iter_mut().enumerate() {
                let row = &g.weight[j * width + g.first..(j + 1) * width];
                let dot: f64 = row.iter().zip(&tail).map(|(&w, &x)| w as f64 * x).sum();
                *v = (*v as f64 + dot) as f32;
            }
        }
        ScenePref {
            anchor: self.anchor.forward(wbar),
            critic,
        }
    }

    /// `c_t` of round `t`.
    pub fn round_term(&self, scene: &ScenePref, t: usize) -> Vec<f32> {
        preference::round_term(&scene.anchor, &self.round_embed, t)
    }
}
