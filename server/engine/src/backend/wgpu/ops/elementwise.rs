//! Row and element-wise dispatches: layer norm (`kernels/layernorm.wgsl`) and the point-wise
//! kernels (`kernels/pointwise.wgsl`).

use super::super::kernel_params::{KernelParams, LayerNormParams, PointwiseParams};
use super::super::pipelines::{Kernel, OpRecorder};
use super::super::weights::Ln;
use wgpu::Buffer;

/// `y[y_off..] = LN(x[x_off..])` over `rows` rows of width `d`.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm(
    rec: &mut OpRecorder,
    weights: &Buffer,
    ln: Ln,
    rows: usize,
    d: usize,
    eps: f32,
    (x, x_off): (&Buffer, usize),
    (y, y_off): (&Buffer, usize),
) {
    let params = LayerNormParams {
        rows: rows as u32,
        d: d as u32,
        x_off: x_off as u32,
        y_off: y_off as u32,
        g_off: ln.g,
        b_off: ln.b,
        eps,
        _p0: 0,
    };
    rec.dispatch(
        Kernel::LayerNorm,
        params.words(),
        &[x, weights, y],
        rows as u32,
    );
}

/// An element-wise kernel over `n` outputs: `y[y_off + i] = f(a[a_off + ..], b[b_off + ..])`.
#[allow(clippy::too_many_arguments)]
pub fn pointwise(
    rec: &mut OpRecorder,
    kernel: Kernel,
    n: usize,
    (a, a_off): (&Buffer, usize),
    (b, b_off): (&Buffer, usize),
    (y, y_off): (&Buffer, usize),
    ints: [u32; 2],
    f0: [f32; 4],
    f1: [f32; 4],
) {
    let params = PointwiseParams {
        n: n as u32,
        a_off: a_off as u32,
        b_off: b_off as u32,
        y_off: y_off as u32,
        i0: ints[0],
        i1: ints[1],
        _p0: 0,
        _p1: 0,
        f0,
        f1,
    };
    rec.dispatch(kernel, params.words(), &[a, b, y], (n as u32).div_ceil(256));
}
