//! Sizes and constants the CPU backend reads from the manifest.

use crate::manifest::Manifest;

#[derive(Debug, Clone)]
pub struct Config {
    /// `d`.
    pub d: usize,
    /// `h`.
    pub heads: usize,
    /// `d_h = d / h`.
    pub dh: usize,
    /// `F`.
    pub ffn: usize,
    /// `N`.
    pub n: usize,
    /// `P`.
    pub p: usize,
    /// `M_h`.
    pub mh: usize,
    /// `L`.
    pub l: usize,
    /// `D_f`.
    pub df: usize,
    /// `E`.
    pub e: usize,
    pub eps: f32,
    pub pose_offset: [f64; 3],
    pub pose_scale: [f64; 3],
    pub c_a: f32,
    pub c_s: f32,
    /// Candidates per block: the unit of parallel work, fixed by the model alone.
    pub block: usize,
}

/// Query rows per block a GEMM should see: large enough for faer to run near its peak,
/// small enough that a scene splits over the cores (paper: 4 blocks of 16 candidates; 64 and
/// 256 rows measured slower at batch 8 on the 2-core machine).
const BLOCK_ROWS: usize = 128;

impl Config {
    pub fn new(m: &Manifest) -> Config {
        let block = (BLOCK_ROWS / m.n_poses).clamp(1, m.n_candidates);
        Config {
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
            eps: m.layer_norm_eps as f32,
            pose_offset: m.pose_offset,
            pose_scale: m.pose_scale,
            c_a: m.diffusion.c_a as f32,
            c_s: m.diffusion.c_s as f32,
            block,
        }
    }

    /// `norm(v)_c = 2 (v_c + offset_c) / scale_c - 1`, in float64, rounded once.
    pub fn norm_pose(&self, v: &[f32]) -> [f32; 3] {
        std::array::from_fn(|c| {
            (2.0 * (v[c] as f64 + self.pose_offset[c]) / self.pose_scale[c] - 1.0) as f32
        })
    }

    /// `denorm(u)_c = (u_c + 1) scale_c / 2 - offset_c`.
    pub fn denorm(&self, u: f32, c: usize) -> f32 {
        ((u as f64 + 1.0) * self.pose_scale[c] / 2.0 - self.pose_offset[c]) as f32
    }

    /// Blocks of candidates `[start, end)` of one scene.
    pub fn blocks(&self) -> Vec<(usize, usize)> {
        (0..self.n)
            .step_by(self.block)
            .map(|s| (s, (s + self.block).min(self.n)))
            .collect()
    }
}
