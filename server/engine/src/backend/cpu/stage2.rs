//! Stage II, one-step diffusion refinement (models/README.md §4): noise `Y1` once, embed,
//! cross-attend to the image tokens (MHCA_S), run the decoder `D_theta` (self-attention over
//! each candidate's `P` tokens, FFN), `A_hat = norm(Z)`, and decode `T_pred`.

use super::attention::{attend, Local, Shared, Strided};
use super::attention_layer::AttnWeights;
use super::config::Config;
use super::kernels::{Ffn, LayerNorm, Linear};

#[derive(Debug, Clone)]
pub struct DecoderLayer {
    norm1: LayerNorm,
    attn: AttnWeights,
    norm2: LayerNorm,
    ffn: Ffn,
}

#[derive(Debug, Clone)]
pub struct Stage2 {
    /// `stage2.pose_embed` without its bias (that lives in `pose_const`).
    pose_embed: Linear,
    /// `tvec + pose_pos[p] + pose_embed.bias`, `[P, d]`: constant per model.
    pose_const: Vec<f32>,
    cross_norm: LayerNorm,
    pub cross: AttnWeights,
    decoder: Vec<DecoderLayer>,
    norm: LayerNorm,
    head0: Linear,
    head2: Linear,
}

/// `tvec = time_mlp.2(relu(time_mlp.0(temb)))`, `temb = [sin(t f_i), cos(t f_i)]`,
/// `f_i = exp(-ln(10000) i / (d/2))`, in float64.
fn timestep_vector(get: &dyn Fn(&str) -> Vec<f32>, d: usize, step: f64) -> Vec<f64> {
    let half = d / 2;
    let f = |i: usize| (-(10000f64.ln()) * i as f64 / half as f64).exp();
    let temb: Vec<f64> = (0..half)
        .map(|i| (step * f(i)).sin())
        .chain((0..half).map(|i| (step * f(i)).cos()))
        .collect();
    let mlp0 = Linear::load(get, "stage2.time_mlp.0", d, d);
    let mlp2 = Linear::load(get, "stage2.time_mlp.2", d, d);
    let h: Vec<f64> = mlp0
        .forward_f64(&temb)
        .into_iter()
        .map(|v| v.max(0.0))
        .collect();
    mlp2.forward_f64(&h)
}

impl Stage2 {
    pub fn load(get: &dyn Fn(&str) -> Vec<f32>, c: &Config, n_layers: usize, step: f64) -> Stage2 {
        let d = c.d;
        let tvec = timestep_vector(get, d, step);
        let pe = Linear::load(get, "stage2.pose_embed", 3, d);
        let pos = get("stage2.pose_pos");
        let pose_const = (0..c.p * d)
            .map(|i| (tvec[i % d] + pos[i] as f64 + pe.bias[i % d] as f64) as f32)
            .collect();
        let decoder = (0..n_layers)
            .map(|i| {
                let pre = format!("stage2.decoder.{i}");
                DecoderLayer {
                    norm1: LayerNorm::load(get, &format!("{pre}.norm1"), c.eps),
                    attn: AttnWeights::load(get, &pre, d),
                    norm2: LayerNorm::load(get, &format!("{pre}.norm2"), c.eps),
                    ffn: Ffn::load(get, &pre, d, c.ffn),
                }
            })
            .collect();
        Stage2 {
            pose_embed: Linear::new(pe.weight, vec![0.0; d], 3, d),
            pose_const,
            cross_norm: LayerNorm::load(get, "stage2.cross.norm", c.eps),
            cross: AttnWeights::load(get, "stage2.cross", d),
            decoder,
            norm: LayerNorm::load(get, "stage2.norm", c.eps),
            head0: Linear::load(get, "stage2.head.0", d, d),
            head2: Linear::load(get, "stage2.head.2", d, 3),
        }
    }

    /// `(A_hat [rows, d], T_pred [rows, 3])` of a block; `image_kv` is the cross-attention's
    /// `[k; v]` of the scene's image tokens `[L, 2d]`.
    pub fn forward(
        &self,
        c: &Config,
        a_ar: &[f32],
        y1: &[f32],
        eps: &[f32],
        (image_kv, image_kt): (&[f32], &[f32]),
    ) -> (Vec<f32>, Vec<f32>) {
        let (d, rows) = (c.d, a_ar.len() / c.d);
        // x_t = c_a Y1 + c_s eps: one noising step.
        let x_t: Vec<f32> = y1
            .iter()
            .zip(eps)
            .map(|(&y, &e)| c.c_a * y + c.c_s * e)
            .collect();
        let mut z = self.pose_embed.forward(&x_t, rows);
        for (r, zr) in z.chunks_exact_mut(d).enumerate() {
            let k = &self.pose_const[(r % c.p) * d..(r % c.p + 1) * d];
            for ((v, &k), &a) in zr.iter_mut().zip(k).zip(&a_ar[r * d..(r + 1) * d]) {
                *v += k + a;
            }
        }

        // MHCA_S: every candidate reads the same image keys.
        let u = self.cross_norm.forward(&z);
        let q = self.cross.q.forward(&u, rows);
        let shared = Shared {
            kt: image_kt,
            v: Strided {
                data: &image_kv[d..],
                stride: 2 * d,
            },
            len: c.l,
        };
        let o = attend(
            Strided {
                data: &q,
                stride: d,
            },
            rows,
            c.p,
            c.heads,
            c.dh,
            Some(shared),
            None,
        );
        self.cross.o.forward_add(&o, rows, &mut z);

        for layer in &self.decoder {
            let u = layer.norm1.forward(&z);
            let qkv = layer.attn.qkv.forward(&u, rows);
            let local = Local {
                k: Strided {
                    data: &qkv[d..],
                    stride: 3 * d,
                },
                v: Strided {
                    data: &qkv[2 * d..],
                    stride: 3 * d,
                },
                causal: false,
            };
            let q = Strided {
                data: &qkv,
                stride: 3 * d,
            };
            let o = attend(q, rows, c.p, c.heads, c.dh, None, Some(local));
            layer.attn.o.forward_add(&o, rows, &mut z);
            let u = layer.norm2.forward(&z);
            layer.ffn.forward_add(&u, rows, &mut z);
        }
        let a_hat = self.norm.forward(&z);

        let mut h = self.head0.forward(&a_hat, rows);
        super::simd::relu(&mut h);
        let o = self.head2.forward(&h, rows);
        let t_pred = o
            .chunks_exact(3)
            .flat_map(|o| {
                [
                    c.denorm(o[0], 0),
                    c.denorm(o[1], 1),
                    (std::f64::consts::PI * (o[2] as f64).tanh()) as f32,
                ]
            })
            .collect();
        (a_hat, t_pred)
    }
}
