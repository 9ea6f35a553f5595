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
}

/// One scene's vectors.
#[derive(Debug, Clone)]
pub struct ScenePref {
    /// `anchor_init.pref_embed(wbar) [d]`.
    pub anchor: Vec<f32>,
    /// The critic's `pref_embed(wbar) [d_critic]`.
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
        }
    }

    pub fn scene(&self, wbar: &[f32; O]) -> ScenePref {
        ScenePref {
            anchor: self.anchor.forward(wbar),
            critic: self.critic.forward(wbar),
        }
    }

    /// `c_t` of round `t`.
    pub fn round_term(&self, scene: &ScenePref, t: usize) -> Vec<f32> {
        preference::round_term(&scene.anchor, &self.round_embed, t)
    }
}
