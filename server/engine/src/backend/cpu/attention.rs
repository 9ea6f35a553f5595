//! Multi-head attention over a candidate block without materialising per-candidate memories.
//!
//! A query row `(n, p)` attends to two parts joined in one softmax:
//! - *shared* keys (image, or history + image): the same for all `N` candidates of a scene,
//!   so per head the scores are one product `Q_j [rows, d_h] K_j^T [d_h, len]`;
//! - *local* keys: candidate `n`'s own `P` rows (its anchor tokens, causal, in stage I; its
//!   own tokens in the decoder's self-attention), a few dot products per row.

use super::kernels::{gemm, View};
use super::simd;

/// A row-major matrix seen through a row stride (e.g. the K or V columns of a fused buffer).
#[derive(Debug, Clone, Copy)]
pub struct Strided<'a> {
    pub data: &'a [f32],
    pub stride: usize,
}

impl<'a> Strided<'a> {
    /// Columns `[j d_h, (j+1) d_h)` of row `i`.
    #[inline]
    fn head(&self, i: usize, j: usize, dh: usize) -> &'a [f32] {
        let s = i * self.stride + j * dh;
        &self.data[s..s + dh]
    }
    /// Head `j` of the first `rows` rows as a view `[rows, d_h]`.
    fn head_view(&self, rows: usize, j: usize, dh: usize) -> View<'a> {
        View::row_major(&self.data[j * dh..], rows, dh, self.stride)
    }
}

/// Keys and values shared by every candidate of the scene.
#[derive(Debug, Clone, Copy)]
pub struct Shared<'a> {
    /// `K^T [d, len]`: transposed once per request, so head `j`'s score product reads its
    /// keys in the layout faer's kernels take without packing.
    pub kt: &'a [f32],
    pub v: Strided<'a>,
    pub len: usize,
}

/// `K^T [d, len]` of the key columns of a fused `[k; v]` buffer `[len, 2d]`.
pub fn transpose_keys(kv: &[f32], len: usize, d: usize) -> Vec<f32> {
    let mut kt = vec![0.0f32; d * len];
    for (key, row) in kv.chunks_exact(2 * d).take(len).enumerate() {
        for (c, &k) in row[..d].iter().enumerate() {
            kt[c * len + key] = k;
        }
    }
    kt
}

/// Per-candidate keys and values: rows `[n P, (n+1) P)` belong to candidate `n`.
#[derive(Debug, Clone, Copy)]
pub struct Local<'a> {
    pub k: Strided<'a>,
    pub v: Strided<'a>,
    /// Query `p` sees local rows `p' <= p` only (the rectangular causal mask).
    pub causal: bool,
}

/// `concat_j softmax(Q_j K_j^T / sqrt(d_h)) V_j` for `rows = c P` query rows; `[rows, d]`.
pub fn attend(
    q: Strided<'_>,
    rows: usize,
    poses: usize,
    heads: usize,
    dh: usize,
    shared: Option<Shared<'_>>,
    local: Option<Local<'_>>,
) -> Vec<f32> {
    let d = heads * dh;
    let scale = 1.0 / (dh as f32).sqrt();
    let lp = if local.is_some() { poses } else { 0 };
    let ls = shared.map_or(0, |s| s.len);
    let width = lp + ls;
    let mut out = vec![0.0f32; rows * d];
    let mut s = vec![0.0f32; rows * width];
    for j in 0..heads {
        if let Some(sh) = shared {
            // Scores against the shared keys land after the local columns of each row.
            gemm(
                &mut s[lp..],
                width,
                q.head_view(rows, j, dh),
                View::row_major(&sh.kt[j * dh * sh.len..], dh, sh.len, sh.len),
                scale,
                false,
            );
        }
        if let Some(lo) = local {
            for r in 0..rows {
                let (base, p) = (r - r % poses, r % poses);
                let qr = q.head(r, j, dh);
                for pp in 0..poses {
                    s[r * width + pp] = if lo.causal && pp > p {
                        f32::NEG_INFINITY
                    } else {
                        scale * simd::dot(qr, lo.k.head(base + pp, j, dh))
                    };
                }
            }
        }
        simd::softmax_rows(&mut s, width);
        let o = &mut out[j * dh..];
        if let Some(sh) = shared {
            let p = View::row_major(&s[lp..], rows, ls, width);
            gemm(o, d, p, sh.v.head_view(sh.len, j, dh), 1.0, false);
        }
        if let Some(lo) = local {
            for r in 0..rows {
                let base = r - r % poses;
                let orow = &mut o[r * d..r * d + dh];
                for pp in 0..poses {
                    let a = s[r * width + pp];
                    if a != 0.0 {
                        simd::axpy(orow, a, lo.v.head(base + pp, j, dh));
                    }
                }
            }
        }
    }
    out
}
