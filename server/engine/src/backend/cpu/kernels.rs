//! Dense layers on row-major activations. Products go through faer, always sequential
//! (`Par::Seq`) on a block whose size the scene alone fixes, so a row's bits never depend on
//! the batch or the thread split. Parallelism is one level up (rayon over blocks).

use super::bf16::{self, Isa, PackedB};
use super::simd;
use crate::weights::Model;
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use std::cell::Cell;

/// A strided matrix view: element `(i, j)` is `data[i rs + j cs]`.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a> View<'a> {
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> View<'a> {
        View {
            data,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }
    pub fn t(self) -> View<'a> {
        View {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }
    /// The largest index the view touches must lie in `data`: the products are unsafe code.
    fn check(&self) {
        if self.rows > 0 && self.cols > 0 {
            assert!((self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len());
        }
    }
}

/// `dst [m, n] (row stride ds) = alpha a b` (or `+=` when `accumulate`).
pub fn gemm(dst: &mut [f32], ds: usize, a: View<'_>, b: View<'_>, alpha: f32, accumulate: bool) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(b.rows, k);
    a.check();
    b.check();
    View::row_major(dst, m, n, ds).check();
    if m == 0 || n == 0 {
        return;
    }
    // Views are built from raw parts: faer 0.24.4's `MatMut::from_row_major_slice_with_stride_mut`
    // swaps the two strides (it builds a column-major view), which writes out of bounds.
    // SAFETY: the three views were bounds-checked above; dst does not alias a or b.
    let (a, b, dst) = unsafe {
        (
            MatRef::from_raw_parts(a.data.as_ptr(), m, k, a.rs as isize, a.cs as isize),
            MatRef::from_raw_parts(b.data.as_ptr(), k, n, b.rs as isize, b.cs as isize),
            MatMut::from_raw_parts_mut(dst.as_mut_ptr(), m, n, ds as isize, 1isize),
        )
    };
    let accum = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    matmul(dst, accum, a, b, alpha, Par::Seq);
}

thread_local! {
    /// The bf16 kernel the layers built on this thread pack their weights for (see
    /// [`PackScope`]); `None`: float32.
    static PACK_ISA: Cell<Option<Isa>> = const { Cell::new(None) };
}

/// While alive, every [`Linear`] built on this thread with both sizes at least
/// [`BF16_MIN_DIM`] also keeps its weights in bfloat16 for `isa` and runs its products there.
/// The CPU backend holds one while it loads a bf16 model; the previous setting comes back on drop.
pub struct PackScope(Option<Isa>);

impl PackScope {
    pub fn new(isa: Option<Isa>) -> PackScope {
        PackScope(PACK_ISA.with(|c| c.replace(isa)))
    }
}

impl Drop for PackScope {
    fn drop(&mut self) {
        PACK_ISA.with(|c| c.set(self.0));
    }
}

/// Layers with an input or output narrower than this (pose embeddings `3 -> d`, pose heads
/// `d -> 3`, the critic's `d_critic -> 5`) stay float32: too small for the matrix units to
/// matter, and the pose coordinates are where bfloat16's 8 bits would show most.
pub const BF16_MIN_DIM: usize = 16;

/// `Linear(n_in -> n_out)`: `y = x W^T + b`, `W [n_out, n_in]` as PyTorch stores it.
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Vec<f32>,
    /// `W^T [n_in, n_out]` row-major: the layout faer's kernels read without packing.
    wt: Vec<f32>,
    /// `W^T` in bfloat16 for the bf16 kernels, where this layer runs there.
    packed: Option<PackedB>,
    pub bias: Vec<f32>,
    pub n_in: usize,
    pub n_out: usize,
}

impl Linear {
    pub fn new(weight: Vec<f32>, bias: Vec<f32>, n_in: usize, n_out: usize) -> Linear {
        assert_eq!(weight.len(), n_in * n_out);
        assert_eq!(bias.len(), n_out);
        let wt = (0..n_in * n_out)
            .map(|x| weight[(x % n_out) * n_in + x / n_out])
            .collect();
        let packed = PACK_ISA
            .with(Cell::get)
            .filter(|_| n_in >= BF16_MIN_DIM && n_out >= BF16_MIN_DIM)
            .and_then(|isa| PackedB::from_weight(&weight, n_in, n_out, isa));
        Linear {
            weight,
            wt,
            packed,
            bias,
            n_in,
            n_out,
        }
    }

    /// Reads `{name}.weight`, `{name}.bias` from the actor (or critic) tensors.
    pub fn load(get: &dyn Fn(&str) -> Vec<f32>, name: &str, n_in: usize, n_out: usize) -> Linear {
        Linear::new(
            get(&format!("{name}.weight")),
            get(&format!("{name}.bias")),
            n_in,
            n_out,
        )
    }

    /// Stacks layers over the same input into one (`[q; k; v]`-style fusion).
    pub fn stack(parts: &[&Linear]) -> Linear {
        let n_in = parts[0].n_in;
        assert!(parts.iter().all(|p| p.n_in == n_in));
        Linear::new(
            parts
                .iter()
                .flat_map(|p| p.weight.iter().copied())
                .collect(),
            parts.iter().flat_map(|p| p.bias.iter().copied()).collect(),
            n_in,
            parts.iter().map(|p| p.n_out).sum(),
        )
    }

    /// `W^T [n_in, n_out]`.
    fn wt(&self) -> View<'_> {
        View::row_major(&self.wt, self.n_in, self.n_out, self.n_out)
    }

    /// The bf16 kernel this layer's products run on, if any.
    pub fn bf16_isa(&self) -> Option<Isa> {
        self.packed.as_ref().map(|p| p.isa)
    }

    /// `y [rows, n_out] += x W^T`, on the bf16 kernel where the layer has one.
    fn product_add(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        match &self.packed {
            Some(p) => bf16::gemm(y, self.n_out, x, rows, self.n_in, p),
            None => gemm(
                y,
                self.n_out,
                View::row_major(x, rows, self.n_in, self.n_in),
                self.wt(),
                1.0,
                true,
            ),
        }
    }

    /// `y [rows, n_out] = x W^T + b`.
    pub fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut y = Vec::with_capacity(rows * self.n_out);
        for _ in 0..rows {
            y.extend_from_slice(&self.bias);
        }
        self.product_add(x, rows, &mut y);
        y
    }

    /// `y += x W^T + b` (a residual connection).
    pub fn forward_add(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        for yr in y.chunks_exact_mut(self.n_out) {
            for (v, b) in yr.iter_mut().zip(&self.bias) {
                *v += b;
            }
        }
        self.product_add(x, rows, y);
    }

    /// `y = x W^T + b` for one row, in float64 (load-time constants).
    pub fn forward_f64(&self, x: &[f64]) -> Vec<f64> {
        (0..self.n_out)
            .map(|o| {
                let w = &self.weight[o * self.n_in..(o + 1) * self.n_in];
                self.bias[o] as f64 + w.iter().zip(x).map(|(&w, &x)| w as f64 * x).sum::<f64>()
            })
            .collect()
    }
}

/// Layer norm over the last axis.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub eps: f32,
}

impl LayerNorm {
    pub fn load(get: &dyn Fn(&str) -> Vec<f32>, name: &str, eps: f32) -> LayerNorm {
        LayerNorm {
            weight: get(&format!("{name}.weight")),
            bias: get(&format!("{name}.bias")),
            eps,
        }
    }

    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut y = vec![0.0; x.len()];
        simd::layer_norm(
            x,
            self.weight.len(),
            &self.weight,
            &self.bias,
            self.eps,
            &mut y,
        );
        y
    }
}

/// `FFN(z) = ffn.2(relu(ffn.0(z)))`.
#[derive(Debug, Clone)]
pub struct Ffn {
    pub up: Linear,
    pub down: Linear,
}

impl Ffn {
    pub fn load(get: &dyn Fn(&str) -> Vec<f32>, prefix: &str, d: usize, f: usize) -> Ffn {
        Ffn {
            up: Linear::load(get, &format!("{prefix}.ffn.0"), d, f),
            down: Linear::load(get, &format!("{prefix}.ffn.2"), f, d),
        }
    }

    /// `z += FFN(u)`.
    pub fn forward_add(&self, u: &[f32], rows: usize, z: &mut [f32]) {
        let mut h = self.up.forward(u, rows);
        simd::relu(&mut h);
        self.down.forward_add(&h, rows, z);
    }
}

/// A tensor getter over the actor's tensors.
pub fn actor_getter(model: &Model) -> impl Fn(&str) -> Vec<f32> + '_ {
    move |name| model.actor(name).to_vec()
}

/// A tensor getter over the critic's tensors.
pub fn critic_getter(model: &Model) -> impl Fn(&str) -> Vec<f32> + '_ {
    move |name| model.critic(name).to_vec()
}
