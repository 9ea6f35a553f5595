//! The model's sizes and constants, in the paper's notation, read once from the manifest: the
//! one struct the loop and both backends read. Each adds only what is its own (the CPU its
//! block of candidates, the loop the anchor vocabulary).

use crate::manifest::{Gather, Loop, Manifest};

#[derive(Debug, Clone)]
pub struct Shape {
    /// `d`.
    pub d: usize,
    /// `h`.
    pub heads: usize,
    /// `d_h = d / h`.
    pub dh: usize,
    /// `F`, the FFN's hidden width.
    pub ffn: usize,
    /// `N` candidates.
    pub n: usize,
    /// `P` poses.
    pub p: usize,
    /// `M_h` history poses.
    pub mh: usize,
    /// `L` image tokens.
    pub l: usize,
    /// `D_f` image channels.
    pub df: usize,
    /// `E`, the ego status's width.
    pub e: usize,
    /// Stage-I layers.
    pub n1: usize,
    /// The critic's hidden width.
    pub dc: usize,
    /// `K` at most.
    pub k_max: usize,
    /// Layer norm's epsilon.
    pub eps: f32,
    /// Stage II's noise mix `x_t = c_a Y1 + c_s eps`.
    pub c_a: f32,
    pub c_s: f32,
    /// The guidance draw's crowding temperature.
    pub tau: f64,
    pub loop_kind: Loop,
    /// Elites carried per round (0 in the paper loop).
    pub n_elite: usize,
    /// `tau_w`, the temperature of the elitist guidance's preference term.
    pub tau_preference: f64,
    /// Step 2's fractions for the elite slots and the guidance-refined slots (§6).
    pub elite_step: f32,
    pub offspring_step: f32,
    /// Pose normalisation (models/README.md §2), metric.
    pub pose_offset: [f64; 3],
    pub pose_scale: [f64; 3],
    /// The gather critic's declaration (format 4, models/README.md §5b); `None`: pooled only.
    pub gather: Option<Gather>,
}

impl Shape {
    pub fn new(m: &Manifest) -> Shape {
        Shape {
            d: m.d_model,
            heads: m.n_heads,
            dh: m.d_head(),
            ffn: m.d_ffn,
            n: m.n_candidates,
            p: m.n_poses,
            mh: m.n_history,
            l: m.n_image_tokens,
            df: m.d_image,
            e: m.d_ego,
            n1: m.n_stage1_layers,
            dc: m.d_critic,
            k_max: m.max_iterations,
            eps: m.layer_norm_eps as f32,
            c_a: m.diffusion.c_a as f32,
            c_s: m.diffusion.c_s as f32,
            tau: m.tau,
            loop_kind: m.loop_kind,
            n_elite: m.n_elite,
            tau_preference: m.tau_preference,
            elite_step: m.elite_step as f32,
            offspring_step: m.offspring_step as f32,
            pose_offset: m.pose_offset,
            pose_scale: m.pose_scale,
            gather: m.gather.clone(),
        }
    }

    /// The width of a gather-read row on the device: `Q C` reads, the pose's 3 normalised
    /// coordinates, zeros to a whole number of vec4s (0 without the gather critic).
    pub fn gather_row(&self) -> usize {
        self.gather
            .as_ref()
            .map_or(0, |g| (g.width() + 3).next_multiple_of(4))
    }

    pub fn elitist(&self) -> bool {
        self.loop_kind == Loop::Elitist
    }

    /// The pose offset as a WGSL `vec4<f32>` (last lane 0).
    pub fn pose_offset_v4(&self) -> [f32; 4] {
        v4(self.pose_offset)
    }

    /// The pose scale as a WGSL `vec4<f32>` (last lane 0).
    pub fn pose_scale_v4(&self) -> [f32; 4] {
        v4(self.pose_scale)
    }
}

fn v4(v: [f64; 3]) -> [f32; 4] {
    [v[0] as f32, v[1] as f32, v[2] as f32, 0.0]
}
