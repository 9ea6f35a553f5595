//! The critic (models/README.md §5): temporal max-pool of `A_hat`, a
//! two-layer MLP whose hidden layer adds `pref_embed(wbar)` before the ReLU, sigmoid; with a
//! format-4 model, the gather branch of §5b adds what the scene holds at each candidate pose.

use super::config::Config;
use super::kernels::{gemm, Linear, PackScope, View};
use crate::gather::{self, GatherConsts};
use crate::manifest::{Gather, O};
use crate::preference::PrefEmbed;

#[derive(Debug, Clone)]
pub struct Critic {
    mlp0: Linear,
    mlp2: Linear,
    pref_embed: PrefEmbed,
    gather: Option<GatherBranch>,
}

/// The gather branch (§5b). It always runs in float32, the bf16 mode included: its layers are
/// built outside the bf16 packing, and the per-pose products are plain faer products.
#[derive(Debug, Clone)]
struct GatherBranch {
    decl: Gather,
    consts: GatherConsts,
    /// `gather.weight[p]^T`, `[P][Q C, d_critic]` row-major.
    weight_t: Vec<Vec<f32>>,
    pose_embed: Linear,
    time_embed: Vec<f32>,
    mlp: Linear,
    out: Linear,
    traj: Linear,
}

/// What the gather branch reuses for one scene in every round.
#[derive(Debug, Clone)]
pub struct GatherScene {
    /// `raster [C, H, W]`.
    raster: Vec<f32>,
    /// `[norm(history) (M_h x 3) ; ego_status (E)]`, the tail of every `f_n`.
    tail: Vec<f32>,
}

impl Critic {
    pub fn load(
        get: &dyn Fn(&str) -> Vec<f32>,
        c: &Config,
        d_critic: usize,
        gather: Option<&Gather>,
    ) -> Critic {
        Critic {
            mlp0: Linear::load(get, "mlp.0", c.d, d_critic),
            mlp2: Linear::load(get, "mlp.2", d_critic, O),
            pref_embed: PrefEmbed {
                weight: get("pref_embed.weight"),
                bias: get("pref_embed.bias"),
            },
            gather: gather.map(|g| GatherBranch::load(get, c, d_critic, g)),
        }
    }

    /// `pref_embed(wbar) [d_critic]`, once per scene.
    pub fn scene_pref(&self, wbar: &[f32; O]) -> Vec<f32> {
        self.pref_embed.forward(wbar)
    }

    /// The gather branch's per-scene state (`None` for the pooled critic).
    pub fn scene_gather(
        &self,
        c: &Config,
        image_features: &[f32],
        history: &[f32],
        ego: &[f32],
    ) -> Option<GatherScene> {
        let g = self.gather.as_ref()?;
        let mut tail: Vec<f32> = history
            .chunks_exact(3)
            .flat_map(|h| c.norm_pose(h))
            .collect();
        tail.extend_from_slice(ego);
        Some(GatherScene {
            raster: gather::raster(&g.decl, c.df, image_features),
            tail,
        })
    }

    /// Rewards `r [cands, 5]` in `[0, 1]` from `A_hat [cands P, d]`, the scene's
    /// `pref_embed(wbar)` and, for the gather critic, the candidates' network rows
    /// `T_pred [cands, P, 3]` (metric) and the scene's [`GatherScene`].
    pub fn forward(
        &self,
        c: &Config,
        a_hat: &[f32],
        scene_pref: &[f32],
        t_pred: &[f32],
        scene: Option<&GatherScene>,
    ) -> Vec<f32> {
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
        if let Some(g) = &self.gather {
            let scene = scene.expect("a gather critic's scene");
            let add = g.forward(c, t_pred, scene, cands);
            for (x, a) in h.iter_mut().zip(&add) {
                *x += a;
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

impl GatherBranch {
    fn load(get: &dyn Fn(&str) -> Vec<f32>, c: &Config, dc: usize, g: &Gather) -> GatherBranch {
        // float32 whatever the backend's mode (see the type's comment).
        let _f32 = PackScope::new(None);
        let k = g.width();
        let w = get("gather.weight");
        let weight_t = (0..c.p)
            .map(|p| {
                let wp = &w[p * dc * k..(p + 1) * dc * k];
                (0..k * dc).map(|x| wp[(x % dc) * k + x / dc]).collect()
            })
            .collect();
        GatherBranch {
            decl: g.clone(),
            consts: GatherConsts::new(g),
            weight_t,
            pose_embed: Linear::load(get, "gather.pose_embed", 3, dc),
            time_embed: get("gather.time_embed"),
            mlp: Linear::load(get, "gather.mlp", dc, dc),
            out: Linear::load(get, "gather.out", dc, dc),
            traj: Linear::load(get, "gather.traj", 3 * c.p + 3 * c.mh + c.e, dc),
        }
    }

    /// `gather.out(v^g) + gather.traj(f)`, `[cands, d_critic]`, for `T_pred [cands, P, 3]`.
    fn forward(&self, c: &Config, t_pred: &[f32], scene: &GatherScene, cands: usize) -> Vec<f32> {
        let (p, k, dc) = (c.p, self.consts.width(), self.out.n_out);
        let rows = cands * p;
        // g [cands P, Q C]
        let mut g = vec![0.0f32; rows * k];
        for (pose, gr) in t_pred.chunks_exact(3).zip(g.chunks_exact_mut(k)) {
            gather::reads(&self.consts, &scene.raster, pose, gr);
        }
        let norm: Vec<f32> = t_pred
            .chunks_exact(3)
            .flat_map(|x| c.norm_pose(x))
            .collect();
        // e = (gather.weight[p] g + pose_embed(norm T)) + time_embed[p]
        let mut e = self.pose_embed.forward(&norm, rows);
        for (pi, wt) in self.weight_t.iter().enumerate() {
            gemm(
                &mut e[pi * dc..],
                p * dc,
                View::row_major(&g[pi * k..], cands, k, p * k),
                View::row_major(wt, k, dc, dc),
                1.0,
                true,
            );
        }
        for (r, er) in e.chunks_exact_mut(dc).enumerate() {
            let te = &self.time_embed[(r % p) * dc..(r % p + 1) * dc];
            for (x, t) in er.iter_mut().zip(te) {
                *x += t;
            }
        }
        super::simd::relu(&mut e);
        let mut m = self.mlp.forward(&e, rows);
        super::simd::relu(&mut m);
        let mut vg = vec![f32::NEG_INFINITY; cands * dc];
        for (r, row) in m.chunks_exact(dc).enumerate() {
            let vn = &mut vg[(r / p) * dc..(r / p + 1) * dc];
            for (x, &y) in vn.iter_mut().zip(row) {
                *x = x.max(y);
            }
        }
        let width = 3 * p + scene.tail.len();
        let mut f = Vec::with_capacity(cands * width);
        for nr in norm.chunks_exact(3 * p) {
            f.extend_from_slice(nr);
            f.extend_from_slice(&scene.tail);
        }
        let mut out = self.out.forward(&vg, cands);
        let traj = self.traj.forward(&f, cands);
        for (o, t) in out.iter_mut().zip(&traj) {
            *o += t;
        }
        out
    }
}
