//! The `attn.{q,k,v,o}` weights of one MHA, fused where the inputs coincide.

use super::kernels::Linear;

#[derive(Debug, Clone)]
pub struct AttnWeights {
    pub q: Linear,
    /// `[k; v]`: one product gives both from the same memory rows.
    pub kv: Linear,
    /// `[q; k; v]` for self-attention, where queries and memory are the same rows.
    pub qkv: Linear,
    pub o: Linear,
}

impl AttnWeights {
    pub fn load(get: &dyn Fn(&str) -> Vec<f32>, prefix: &str, d: usize) -> AttnWeights {
        let l = |x: &str| Linear::load(get, &format!("{prefix}.attn.{x}"), d, d);
        let (q, k, v, o) = (l("q"), l("k"), l("v"), l("o"));
        AttnWeights {
            kv: Linear::stack(&[&k, &v]),
            qkv: Linear::stack(&[&q, &k, &v]),
            q,
            o,
        }
    }
}
