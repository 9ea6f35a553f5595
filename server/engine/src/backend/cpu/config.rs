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

    /// Blocks of candidates `[start, end)` of one scene covering candidates `first..N`. A
    /// candidate's rows do not depend on which block it is in, except that faer runs a
    /// one-row product (the critic's, on a block of one candidate) as a matrix-vector product
    /// with another summation order: so no block holds one candidate where two can be had
    /// (the range starts one earlier rather than hold one; a lone last block takes one from
    /// the block before it).
    pub fn blocks(&self, first: usize) -> Vec<(usize, usize)> {
        let n = self.n;
        let start = match first.min(n) {
            f if n - f == 1 && f > 0 => f - 1,
            f => f,
        };
        let mut out: Vec<(usize, usize)> = (start..n)
            .step_by(self.block)
            .map(|s| (s, (s + self.block).min(n)))
            .collect();
        if let [.., a, b] = out.as_mut_slice() {
            if b.1 - b.0 == 1 && self.block > 2 {
                a.1 -= 1;
                b.0 -= 1;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(n: usize, block: usize) -> Config {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/tiny");
        let m = crate::weights::Model::load(dir).unwrap().manifest;
        let mut c = Config::new(&m);
        c.shape.n = n;
        c.block = block;
        c
    }

    #[test]
    fn blocks_cover_the_range_and_never_hold_one_candidate_where_two_fit() {
        for (n, block) in [(20, 16), (16, 16), (17, 16), (64, 16), (33, 8), (7, 3)] {
            let c = config(n, block);
            for first in 0..n {
                let b = c.blocks(first);
                let start = if n - first == 1 { first - 1 } else { first };
                assert_eq!(
                    b.first().unwrap().0,
                    start,
                    "n {n} block {block} first {first}"
                );
                assert_eq!(b.last().unwrap().1, n);
                assert!(b.windows(2).all(|w| w[0].1 == w[1].0));
                assert!(b.iter().all(|&(s, e)| e - s >= 2 && e - s <= block));
            }
        }
    }
}
