//! The critic (models/README.md §5): temporal max-pool of `A_hat`, a
//! two-layer MLP whose hidden layer adds `pref_embed(wbar)` before the ReLU, sigmoid.

use super::config::Config;
use super::kernels::Linear;
use crate::manifest::O;
use crate::preference::PrefEmbed;

#[derive(Debug, Clone)]
pub struct Critic {
    mlp0: Linear,
    mlp2: Linear,
    pref_embed: PrefEmbed,
}

impl Critic {
    pub fn load(get: &dyn Fn(&str) -> Vec<f32>, c: &Config, d_critic: usize) -> Critic {
        Critic {
            mlp0: Linear::load(get, "mlp.0", c.d, d_critic),
            mlp2: Linear::load(get, "mlp.2", d_critic, O),
            pref_embed: PrefEmbed {
                weight: get("pref_embed.weight"),
                bias: get("pref_embed.bias"),
            },
        }
    }

    /// `pref_embed(wbar) [d_critic]`, once per scene.
    pub fn scene_pref(&self, wbar: &[f32; O]) -> Vec<f32> {
        self.pref_embed.forward(wbar)
    }

    /// Rewards `r [cands, 5]` in `[0, 1]` from `A_hat [cands P, d]` and the scene's
    /// `pref_embed(wbar)`.
    pub fn forward(&self, c: &Config, a_hat: &[f32], scene_pref: &[f32]) -> Vec<f32> {
        let d = c.d;
        let cands = a_hat.len() / (c.p * d);
        // v_n = max_p A_hat[n, p, :]
        let mut v = vec![f32::NEG_INFINITY; cands * d];
        for (r, row) in a_hat.chunks_exact(d).enumerate() {
            let vn = &mut v[(r / c.p) * d..(r / c.p + 1) * d];
            for (m, &x) in vn.iter_mut().zip(row) {
                *m = m.max(x);
            }
        }
        let mut h = self.mlp0.forward(&v, cands);
        for hr in h.chunks_exact_mut(scene_pref.len()) {
            for (x, p) in hr.iter_mut().zip(scene_pref) {
                *x += p;
            }
        }
        super::simd::relu(&mut h);
        let logits = self.mlp2.forward(&h, cands);
        logits
            .iter()
            .map(|&l| (1.0 / (1.0 + (-(l as f64)).exp())) as f32)
            .collect()
    }
}
