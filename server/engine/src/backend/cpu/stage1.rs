//! Stage I, autoregressive intent (models/README.md §4, MHCA_T): pre-norm cross-attention
//! from each candidate's tokens to `[its anchors (causal); history; image]`, then an FFN;
//! `A_AR = norm(X)`, poses `Y1 = pose_head(A_AR)`.

use super::attention::{attend, Local, Shared, Strided};
use super::attention_layer::AttnWeights;
use super::config::Config;
use super::kernels::{Ffn, LayerNorm, Linear};

#[derive(Debug, Clone)]
pub struct Stage1Layer {
    pub norm1: LayerNorm,
    pub attn: AttnWeights,
    pub norm2: LayerNorm,
    pub ffn: Ffn,
}

#[derive(Debug, Clone)]
pub struct Stage1 {
    pub layers: Vec<Stage1Layer>,
    norm: LayerNorm,
    pose_head: Linear,
}

impl Stage1 {
    pub fn load(get: &dyn Fn(&str) -> Vec<f32>, c: &Config, n_layers: usize) -> Stage1 {
        let layers = (0..n_layers)
            .map(|i| {
                let pre = format!("stage1.layers.{i}");
                Stage1Layer {
                    norm1: LayerNorm::load(get, &format!("{pre}.norm1"), c.eps),
                    attn: AttnWeights::load(get, &pre, c.d),
                    norm2: LayerNorm::load(get, &format!("{pre}.norm2"), c.eps),
                    ffn: Ffn::load(get, &pre, c.d, c.ffn),
                }
            })
            .collect();
        Stage1 {
            layers,
            norm: LayerNorm::load(get, "stage1.norm", c.eps),
            pose_head: Linear::load(get, "stage1.pose_head", c.d, 3),
        }
    }

    /// `(A_AR [rows, d], Y1 [rows, 3])` of a block from its `A0`; `memory_kv[i]` is layer
    /// `i`'s `[k; v]` of the scene's history and image tokens `[M_h + L, 2d]` with its `K^T`.
    pub fn forward(
        &self,
        c: &Config,
        a0: &[f32],
        memory_kv: &[(Vec<f32>, Vec<f32>)],
    ) -> (Vec<f32>, Vec<f32>) {
        let (d, rows) = (c.d, a0.len() / c.d);
        let mut x = a0.to_vec();
        for (layer, (kv_mem, kt_mem)) in self.layers.iter().zip(memory_kv) {
            let u = layer.norm1.forward(&x);
            let q = layer.attn.q.forward(&u, rows);
            // The anchor part of the memory is A0 itself (not normalised).
            let kv_anchor = layer.attn.kv.forward(a0, rows);
            let shared = Shared {
                kt: kt_mem,
                v: Strided {
                    data: &kv_mem[d..],
                    stride: 2 * d,
                },
                len: c.mh + c.l,
            };
            let local = Local {
                k: Strided {
                    data: &kv_anchor,
                    stride: 2 * d,
                },
                v: Strided {
                    data: &kv_anchor[d..],
                    stride: 2 * d,
                },
                causal: true,
            };
            let q = Strided {
                data: &q,
                stride: d,
            };
            let o = attend(q, rows, c.p, c.heads, c.dh, Some(shared), Some(local));
            layer.attn.o.forward_add(&o, rows, &mut x);
            let u = layer.norm2.forward(&x);
            layer.ffn.forward_add(&u, rows, &mut x);
        }
        let a_ar = self.norm.forward(&x);
        let y1 = self.pose_head.forward(&a_ar, rows);
        (a_ar, y1)
    }
}
