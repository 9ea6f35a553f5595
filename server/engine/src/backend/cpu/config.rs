//! The model's shape as the CPU backend reads it, and its block of candidates.

use crate::manifest::Manifest;
use crate::shape::Shape;

/// The CPU backend's view of the model: its [`Shape`] (through `Deref`) and the block of
/// candidates that is its unit of parallel work.
#[derive(Debug, Clone)]
pub struct Config {
    pub shape: Shape,
    /// Candidates per block: the unit of parallel work, fixed by the model alone.
    pub block: usize,
}

impl std::ops::Deref for Config {
    type Target = Shape;
    fn deref(&self) -> &Shape {
        &self.shape
    }
}

/// Query rows per block a GEMM should see: large enough for faer to run near its peak,
/// small enough that a scene splits over the cores (paper: 4 blocks of 16 candidates; 64 and
/// 256 rows measured slower at batch 8 on the 2-core machine).
const BLOCK_ROWS: usize = 128;

impl Config {
    pub fn new(m: &Manifest) -> Config {
        let block = (BLOCK_ROWS / m.n_poses).clamp(1, m.n_candidates);
        Config {
            shape: Shape::new(m),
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
