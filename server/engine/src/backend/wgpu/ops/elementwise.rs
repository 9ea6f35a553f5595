//! Row and element-wise dispatches: layer norm (`kernels/layernorm.wgsl`) and the point-wise
//! kernels (`kernels/pointwise.wgsl`).

use super::super::pipelines::{Kernel, Recorder};
use super::super::weights::Ln;
use wgpu::Buffer;

/// `y[y_off..] = LN(x[x_off..])` over `rows` rows of width `d`.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm(
    rec: &mut Recorder,
    weights: &Buffer,
    ln: Ln,
    rows: usize,
    d: usize,
    eps: f32,
    (x, x_off): (&Buffer, usize),
    (y, y_off): (&Buffer, usize),
) {
    let params = vec![
        rows as u32,
        d as u32,
        x_off as u32,
        y_off as u32,
        ln.g,
        ln.b,
        eps.to_bits(),
        0,
    ];
    rec.dispatch(Kernel::LayerNorm, params, &[x, weights, y], rows as u32);
}

/// An element-wise kernel over `n` outputs: `y[y_off + i] = f(a[a_off + ..], b[b_off + ..])`.
#[allow(clippy::too_many_arguments)]
pub fn pointwise(
    rec: &mut Recorder,
    kernel: Kernel,
    n: usize,
    (a, a_off): (&Buffer, usize),
    (b, b_off): (&Buffer, usize),
    (y, y_off): (&Buffer, usize),
    ints: [u32; 2],
    f0: [f32; 4],
    f1: [f32; 4],
) {
    let mut params = vec![
        n as u32,
        a_off as u32,
        b_off as u32,
        y_off as u32,
        ints[0],
        ints[1],
        0,
        0,
    ];
    params.extend(f0.iter().chain(&f1).map(|v| v.to_bits()));
    rec.dispatch(kernel, params, &[a, b, y], (n as u32).div_ceil(256));
}
